"""The paper's Table 2: fit random full-PRT renderings with the local model and with MoMo-PRT.

    python scripts/reconstruction.py [num_faces=20] [momo_prt.checkpoint=...] [model=ict] [key=value ...]

Artefacts (``table2.md``, ``metrics.json``, ``per_face.json``, ``paired_errors.png``, ``faces/``) go to
the Hydra run dir under ``outputs/reconstruction/``.
"""

from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.experiments.reconstruction import run_reconstruction
from momoprt_torch.fitting import Schedule
from momoprt_torch.timing import torch_threads
from momoprt_torch.checks import name_list

log = logging.getLogger("reconstruction")


def run(cfg: DictConfig) -> dict:
    """The script's work on a composed config (tests call this with Hydra's compose API)."""
    model = hydra.utils.instantiate(cfg.model)
    with torch_threads(cfg.threads):
        return _run(cfg, model)


def _run(cfg: DictConfig, model) -> dict:
    fitter = OmegaConf.to_container(cfg.fitter, resolve=True)
    metrics = run_reconstruction(
        model,
        cfg.paths.output_dir,
        cfg.paths.cache_dir,
        num_faces=int(cfg.num_faces),
        seed=int(cfg.seed),
        sigma=float(cfg.sigma),
        width=int(cfg.width),
        light=str(cfg.light),
        target_bake=OmegaConf.to_container(cfg.target_bake, resolve=True),
        checkpoint=cfg.momo_prt.checkpoint,
        train=OmegaConf.to_container(cfg.momo_prt.train, resolve=True),
        schedule=Schedule.from_dict(OmegaConf.to_container(cfg.fit, resolve=True)),
        loss=hydra.utils.instantiate(cfg.loss),
        fitter=fitter,
        use_landmarks=bool(cfg.use_landmarks),
        camera=OmegaConf.to_container(cfg.camera, resolve=True),
        face_regions=name_list(cfg.face_regions, "face_regions", allow_none=False),
        alpha=float(cfg.alpha),
        save_images=bool(cfg.save_images),
        progress=bool(cfg.progress),
    )
    log.info("\n%s", metrics["table"])
    log.info("goals: %s", metrics["goals"])
    return {k: metrics[k] for k in ("means", "goals", "tests")}


@hydra.main(config_path="../configs", config_name="reconstruction", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    return run(cfg)


if __name__ == "__main__":
    main()
