"""Regenerate every published result: run each experiment, then write docs/results.md, docs/figures/ and the
README's results block from the runs' own outputs (momoprt_torch.experiments.reproduce).

    python scripts/reproduce.py                 # everything; a rerun resumes
    python scripts/reproduce.py --quick         # tiny settings, documents in the run dir (CI)
    python scripts/reproduce.py --quick jobs=2  # two experiments at a time (CI)
    python scripts/reproduce.py only=[train]
"""

import logging
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.experiments.reproduce import Experiment, run_reproduction

log = logging.getLogger("reproduce")
REPO = Path(__file__).resolve().parents[1]
OmegaConf.register_new_resolver("reproduce_mode", lambda quick: "quick" if quick else "full", replace=True)


@hydra.main(config_path="../configs", config_name="reproduce", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    experiments = [Experiment(name=name, **OmegaConf.to_container(spec, resolve=True))
                   for name, spec in cfg.experiments.items()]
    run_root = Path(cfg.paths.output_dir)
    docs = cfg.docs_dir or (run_root / "docs" if cfg.quick else REPO / "docs")
    timeout = None if cfg.timeout_minutes is None else 60.0 * float(cfg.timeout_minutes)
    summary = run_reproduction(experiments, run_root, quick=bool(cfg.quick), docs_dir=docs,
                               readme=None if cfg.quick else REPO / "README.md",
                               only=list(cfg.only) if cfg.only else None, force=list(cfg.force),
                               timeout_s=timeout, progress=cfg.progress, jobs=int(cfg.jobs))
    log.info("wrote %s (%d figures); failed: %s", summary["results"], len(summary["figures"]),
             summary["failed"])
    if summary["failed"]:
        raise SystemExit(f"reproduce: {len(summary['failed'])} experiment(s) failed: {summary['failed']}; "
                         f"see their reproduce.log under {run_root}")
    return summary


if __name__ == "__main__":
    sys.argv = ["quick=true" if a == "--quick" else a for a in sys.argv]
    main()
