"""Which coefficients should drive MoMo-PRT on faces as they occur: greedy ranking, speed against error for P.

    python scripts/drivers.py [selection.max_params=60] [selection.table=[6,20,40]] [key=value ...]
"""

import logging

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.checks import name_list
from momoprt_torch.experiments.drivers import run_driver_study

log = logging.getLogger("drivers")


@hydra.main(config_path="../configs", config_name="drivers", version_base="1.3")
def main(cfg: DictConfig) -> None:
    model = hydra.utils.instantiate(cfg.model)
    metrics = run_driver_study(
        model,
        output_dir=cfg.paths.output_dir,
        cache_dir=cfg.paths.cache_dir,
        bake=OmegaConf.to_container(cfg.bake, resolve=True),
        dataset=OmegaConf.to_container(cfg.dataset, resolve=True),
        regions=name_list(cfg.regions, "regions"),
        evaluation=OmegaConf.to_container(cfg.evaluation, resolve=True),
        selection=OmegaConf.to_container(cfg.selection, resolve=True),
        workers=cfg.workers,
        progress=cfg.progress,
    )
    for row in metrics["rows"]:
        log.info("%s (P=%d): image error side %.3f %%, ambient %.3f %%; irradiance %.2f ms", row["set"],
                 row["P"],
                 row.get("momo_prt_image/side", float("nan")),
                 row.get("momo_prt_image/ambient", float("nan")), row["irradiance_ms"])
    log.info("ranking: %s", ",".join(metrics["ranking_params"][:20]))


if __name__ == "__main__":
    main()
