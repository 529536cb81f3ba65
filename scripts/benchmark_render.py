"""Benchmark the CPU rasterizer and renderer against embree primary rays (same camera, same run).

    python scripts/benchmark_render.py [resolutions=[256]] [threads=[1]] [repeats=5]

Writes ``benchmark_render.json`` and ``benchmark_render.md`` to the Hydra run dir
(``outputs/benchmark_render/<time>/``); see :func:`momoprt_torch.rendering.benchmark.run_benchmark`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.rendering.benchmark import markdown_report, run_benchmark

log = logging.getLogger(__name__)


@hydra.main(config_path="../configs", config_name="benchmark_render", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    results = run_benchmark(
        meshes=list(cfg.meshes), ict_path=cfg.ict_path, resolutions=list(cfg.resolutions),
        threads=list(cfg.threads),
        repeats=int(cfg.repeats), transfer=OmegaConf.to_container(cfg.transfer),
        cull_backfaces=list(cfg.cull_backfaces),
    )
    out = Path(cfg.paths.output_dir)
    (out / "benchmark_render.json").write_text(json.dumps(results, indent=2))
    (out / "benchmark_render.md").write_text(markdown_report(results))
    log.info("wrote %s\n%s", out, markdown_report(results))
    return results


if __name__ == "__main__":
    main()
