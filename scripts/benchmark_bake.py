"""Bake benchmark (configs/bake.yaml, section `benchmark`): throughput against the raw embree query on
the same rays, 1 -> N process scaling, irradiance error against ray count. Writes benchmark_bake.json and
benchmark_bake.md under the run directory. Thin Hydra wrapper over
:func:`momoprt_torch.prt.pipeline.benchmark_from_config`.

    python scripts/benchmark_bake.py                          # ICT-FaceKit (model=ict), every vertex
    python scripts/benchmark_bake.py vertex_regions=[face]    # ICT-FaceKit, the face region baked
    python scripts/benchmark_bake.py model=synthetic          # the synthetic head
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
from omegaconf import DictConfig


@hydra.main(config_path="../configs", config_name="bake", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    from momoprt_torch.prt.benchmark import markdown_tables
    from momoprt_torch.prt.pipeline import benchmark_from_config

    result = benchmark_from_config(cfg)
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "benchmark_bake.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "benchmark_bake.md").write_text(markdown_tables(result))
    print(markdown_tables(result))
    return result


if __name__ == "__main__":
    main()
