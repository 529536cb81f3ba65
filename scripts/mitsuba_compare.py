"""Time per frame against error: MoMo-PRT, full PRT and the local model beside Mitsuba 3 on one face.

    python scripts/mitsuba_compare.py [experiment=mitsuba_ict] [mitsuba.threads=2] [width=128] [key=value ...]

Needs the optional Mitsuba extra (``pip install "momoprt-torch[mitsuba]"``, ``apt install libllvm19``).
Artefacts (``pathtracer.csv/.md/.json/.png``, ``metrics.json``, images) go to the Hydra run dir under
``outputs/mitsuba_compare/``.
"""

from __future__ import annotations

import logging

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.checks import name_list
from momoprt_torch.config_store import register_configs
from momoprt_torch.experiments.mitsuba_compare import run_mitsuba_comparison
from momoprt_torch.timing import torch_threads

log = logging.getLogger("mitsuba_compare")
register_configs()


def run(cfg: DictConfig) -> dict:
    """The script's work on a composed config (tests may call this with Hydra's compose API)."""
    model = hydra.utils.instantiate(cfg.model)
    with torch_threads(cfg.threads):
        c = lambda node: OmegaConf.to_container(node, resolve=True)
        return run_mitsuba_comparison(
            model,
            cfg.paths.output_dir,
            light=hydra.utils.instantiate(cfg.light).to(torch.float64),
            light_name=str(cfg.light.get("name", "custom")),
            negative=str(cfg.negative),
            face=c(cfg.face),
            width=int(cfg.width),
            camera=c(cfg.camera),
            regions=name_list(cfg.regions, "regions"),
            checkpoint=cfg.momo_prt.checkpoint,
            train=c(cfg.momo_prt.train),
            cache_dir=cfg.paths.cache_dir,
            full_prt=c(cfg.full_prt),
            mitsuba=c(cfg.mitsuba),
            timing=c(cfg.timing),
            progress=bool(cfg.progress),
        )


@hydra.main(config_path="../configs", config_name="mitsuba_compare", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    metrics = run(cfg)
    log.info("MoMo-PRT error %.3f %% in %.1f ms per frame; Mitsuba at equal error: %s spp, %s s (%sx, %s)",
             100 * metrics["error_momo_prt"], 1e3 * metrics["time_momo_prt_s"],
             metrics["equal_error_mitsuba_spp"],
             metrics["equal_error_mitsuba_time_s"], metrics["equal_error_speedup"],
             metrics["equal_error_how"])
    return metrics


if __name__ == "__main__":
    main()
