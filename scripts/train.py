"""Train MoMo-PRT: bake the training set (cached), fit the transfer regression, evaluate against full PRT.

    python scripts/train.py [model=ict] [experiment=fig3_ict] [key=value ...]
"""

import logging

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.checks import name_list
from momoprt_torch.experiments.training import run_training

log = logging.getLogger("train")


@hydra.main(config_path="../configs", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float:
    model = hydra.utils.instantiate(cfg.model)
    metrics = run_training(
        model,
        output_dir=cfg.paths.output_dir,
        cache_dir=cfg.paths.cache_dir,
        fit=hydra.utils.instantiate(cfg.regression),
        bake=OmegaConf.to_container(cfg.bake, resolve=True),
        dataset=OmegaConf.to_container(cfg.dataset, resolve=True),
        regions=name_list(cfg.regions, "regions"),
        evaluation=OmegaConf.to_container(cfg.evaluation, resolve=True),
        compare_adam=cfg.compare_adam,
        adam=OmegaConf.to_container(cfg.adam, resolve=True),
        workers=cfg.workers,
        progress=cfg.progress,
    )
    for setting, ev in metrics["evaluations"].items():
        for key, value in sorted(ev["error_within_2sigma"].items()):
            log.info("%s: error within 2 sigma, %s: %.3f %% of white", setting, key, 100 * value)
    # The value Hydra sweepers optimise: MoMo-PRT's image error under the side light, main setting.
    within = metrics["error_within_2sigma"]
    return within.get("momo_prt_image/side", within.get("momo_prt/side", float("nan")))


if __name__ == "__main__":
    main()
