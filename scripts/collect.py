"""Gather the runs of a sweep into one table (runs.csv, runs.md) and plots, in this job's Hydra run dir.

    python scripts/collect.py [root=outputs/multirun/train/<date>] [metrics=[...]] [x=dataset.n] [job=train]

Partial sweeps are a report, not an error: the exit status is 0 and a warning lists the runs that are
missing, failed or still running.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.experiments.collect import collect_runs, write_collection

log = logging.getLogger("collect")


def run(cfg: DictConfig) -> dict:
    """The script's work on a composed config (tests call this with Hydra's compose API)."""
    root = OmegaConf.to_container(cfg.root, resolve=True) if OmegaConf.is_config(cfg.root) else cfg.root
    out = Path(cfg.paths.output_dir)
    metrics = cfg.metrics
    if OmegaConf.is_config(metrics):
        metrics = [str(m) for m in OmegaConf.to_container(metrics, resolve=True)]
    collected = collect_runs(root, metrics_files=list(cfg.metrics_files), max_list=int(cfg.max_list),
                             job_name=cfg.job, exclude=[out])
    written = write_collection(collected, out, x=cfg.x, y=metrics)
    log.info("%s", collected.summary())
    for problem in collected.problems:
        log.warning("%s", problem)
    bad = collected.missing_report()
    if bad:
        log.warning("%d of %d runs are not ok:\n  %s", len(bad), len(collected.runs), "\n  ".join(bad))
    summary = {
        "runs": len(collected.runs), **{f"status.{k}": v for k, v in collected.counts().items()},
        "sweeps": [{"root": str(s.root), "expected": s.expected_count, "swept": s.swept, "note": s.note}
                   for s in collected.sweeps],
        "not_ok": bad, "parameters": collected.parameters, "metrics": written["metrics"], "x": written["x"],
        "files": [str(written["csv"]), str(written["markdown"])] + [str(p) for p in written["plots"]],
    }
    (out / "metrics.json").write_text(json.dumps(summary, indent=1) + "\n")
    log.info("wrote %s, %s and %d plots", written["csv"], written["markdown"], len(written["plots"]))
    return summary


@hydra.main(config_path="../configs", config_name="collect", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
