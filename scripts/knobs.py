"""Speed against error for the knobs of MoMo-PRT (table + Pareto plot under the Hydra run dir).

    python scripts/knobs.py [model=ict] [knobs.ray_counts=[64,256]] ...
"""

import json
import logging
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.checks import name_list
from momoprt_torch.experiments.knobs import knob_sweep

log = logging.getLogger("knobs")


@hydra.main(config_path="../configs", config_name="knobs", version_base="1.3")
def main(cfg: DictConfig) -> None:
    model = hydra.utils.instantiate(cfg.model)
    rows = knob_sweep(
        model,
        output_dir=cfg.paths.output_dir,
        cache_dir=cfg.paths.cache_dir,
        bake=OmegaConf.to_container(cfg.bake, resolve=True),
        dataset=OmegaConf.to_container(cfg.dataset, resolve=True),
        regions=name_list(cfg.regions, "regions"),
        evaluation=OmegaConf.to_container(cfg.evaluation, resolve=True),
        workers=cfg.workers,
        progress=cfg.progress,
        **OmegaConf.to_container(cfg.knobs, resolve=True),
    )
    # metrics.json like every script (scripts/collect.py reads it): one entry per knob setting
    metrics = {"knobs": {f"{r['knob']}={r['value']}": {k: v for k, v in r.items()
                                                       if k not in ("knob", "value")}
                         for r in rows}}
    (Path(cfg.paths.output_dir) / "metrics.json").write_text(json.dumps(metrics, indent=1,
                                                                        default=str) + "\n")
    for r in rows:
        log.info("%s = %s: %.4g s (%s), error side %.3f %%, ambient %.3f %%", r["knob"], r["value"],
                 r["time_s"],
                 r["time_of"], r.get("error_side", float("nan")), r.get("error_ambient", float("nan")))


if __name__ == "__main__":
    main()
