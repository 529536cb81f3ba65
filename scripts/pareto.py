"""Speed against error across the pipeline: every knob timed and scored against one ground truth.

    python scripts/pareto.py experiment=pareto_synthetic
    python scripts/pareto.py experiment=pareto_ict [model.path=...]

Writes pareto.csv, pareto.md, pareto.png, recommendations.md and metrics.json to the Hydra run dir.
"""

import logging

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.checks import name_list
from momoprt_torch.config_store import register_configs
from momoprt_torch.experiments.pareto import SECTIONS, run_pareto
from momoprt_torch.timing import torch_threads

log = logging.getLogger("pareto")
register_configs()


@hydra.main(config_path="../configs", config_name="pareto", version_base="1.3")
def main(cfg: DictConfig) -> float:
    model = hydra.utils.instantiate(cfg.model)
    with torch_threads(cfg.threads):
        settings = {k: OmegaConf.to_container(cfg[k], resolve=True) for k in SECTIONS}
        metrics = run_pareto(model, cfg.paths.output_dir, cfg.paths.cache_dir,
                             regions=name_list(cfg.regions, "regions"), settings=settings,
                             workers=cfg.workers, progress=cfg.progress)
    for use, pick in metrics["recommendations"].items():
        log.info("%s: %s", use, pick["message"])
    return float(metrics.get("baseline/error", float("nan")))


if __name__ == "__main__":
    main()
