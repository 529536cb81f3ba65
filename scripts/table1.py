"""The paper's Table 1: time to draw and render a model sample with local shading, MoMo-PRT and full PRT.

    python scripts/table1.py experiment=table1_ict          # ICT-FaceKit, face region shadowed
    python scripts/table1.py experiment=table1_synthetic    # 50,248 vertices / 100,492 triangles
    python scripts/table1.py model=synthetic model.resolution=16 render.width=32 repeats=2 full_prt.repeats=1
    # smoke test

Artefacts (``table1.json``, ``table1.md``, ``table1.png``, ``renders/``, ``metrics.json``) go to the Hydra
run dir under ``outputs/table1/``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.checks import name_list
from momoprt_torch.config_store import register_configs
from momoprt_torch.experiments.table1 import run_table1
from momoprt_torch.timing import torch_threads

log = logging.getLogger("table1")
register_configs()
#: the keys of the render group run_table1 takes
RENDER_KEYS = ("width", "height", "per_pixel", "antialias", "cull_backfaces", "background")


def run(cfg: DictConfig) -> dict:
    """The script's work on a composed config; returns the metrics dict."""
    model = hydra.utils.instantiate(cfg.model)
    light = hydra.utils.instantiate(cfg.light)
    render = OmegaConf.to_container(cfg.render, resolve=True)
    options = {k: cfg[k] for k in ("bands", "sigma", "seed", "repeats", "warmup", "min_time", "cpu_clock",
                                   "save_images", "progress")}
    sections = {k: OmegaConf.to_container(cfg[k], resolve=True)
                for k in ("camera", "full_prt", "ray_selection", "momo_prt")}
    with torch_threads(cfg.threads):
        metrics = run_table1(model, cfg.paths.output_dir, cache_dir=cfg.paths.cache_dir,
                             regions=name_list(cfg.regions, "regions"), light=light, **options, **sections,
                             **{k: render[k] for k in RENDER_KEYS})
    path = Path(cfg.paths.output_dir) / "metrics.json"
    path.write_text(json.dumps(metrics, indent=2, default=str))
    log.info("\n%s", (Path(cfg.paths.output_dir) / "table1.md").read_text())
    return metrics


@hydra.main(config_path="../configs", config_name="table1", version_base="1.3")
def main(cfg: DictConfig) -> float:
    metrics = run(cfg)
    kind = "matrix" if "speedup/momo_prt_matrix" in metrics else "vector"
    return float(metrics[f"speedup/momo_prt_{kind}"])


if __name__ == "__main__":
    main()
