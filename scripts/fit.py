"""Fit a morphable model to an image (or a synthetic target) with the local model and / or MoMo-PRT.

    python scripts/fit.py [target.image=face.jpg [target.landmarks=face.pts]] [experiment=astronaut]
    python scripts/fit.py target.images='photos/*.jpg' [folder.batch_size=4]     # a folder run
                          [shadings=[local,momo_prt]] [momo_prt.checkpoint=...] [fit=fast] [key=value ...]

Artefacts go to the Hydra run dir (``outputs/fit/<time>/``), see ``configs/fit.yaml``.
"""

from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.config_store import register_configs
from momoprt_torch.experiments.folder import run_folder
from momoprt_torch.experiments.photo import run_fit
from momoprt_torch.fitting import Schedule
from momoprt_torch.timing import torch_threads

log = logging.getLogger("fit")


def run(cfg: DictConfig) -> dict:
    """The script's work on a composed config (tests call this with Hydra's compose API)."""
    model = hydra.utils.instantiate(cfg.model)
    with torch_threads(cfg.threads):
        return _run(cfg, model)


def _run(cfg: DictConfig, model) -> dict:
    if cfg.target.images or (cfg.target.image and cfg.target.face == "all"):
        return _run_folder(cfg, model)
    metrics = run_fit(
        model,
        cfg.paths.output_dir,
        cfg.paths.cache_dir,
        target=OmegaConf.to_container(cfg.target, resolve=True),
        shadings=list(cfg.shadings),
        momo_prt=OmegaConf.to_container(cfg.momo_prt, resolve=True),
        schedule=Schedule.from_dict(OmegaConf.to_container(cfg.fit, resolve=True)),
        loss=hydra.utils.instantiate(cfg.loss),
        width=None if cfg.width is None else int(cfg.width),
        camera=OmegaConf.to_container(cfg.camera, resolve=True),
        fitter=OmegaConf.to_container(cfg.fitter, resolve=True),
        init_pose=str(cfg.init_pose),
        optimizer=cfg.optimizer,
        seed=int(cfg.seed),
        progress=bool(cfg.progress),
        figure=cfg.figure,
        layers=OmegaConf.to_container(cfg.layers, resolve=True),
        albedo=OmegaConf.to_container(cfg.albedo, resolve=True),
    )
    for shading, m in metrics["fits"].items():
        log.info("%s: %s", shading, {k: round(v, 5) for k, v in m.items() if isinstance(v, float)})
    return metrics


def _run_folder(cfg: DictConfig, model) -> dict:
    target = OmegaConf.to_container(cfg.target, resolve=True)
    target["images"] = target["images"] or target["image"]
    summary = run_folder(
        model,
        cfg.paths.output_dir,
        cfg.paths.cache_dir,
        target=target,
        shadings=list(cfg.shadings),
        momo_prt=OmegaConf.to_container(cfg.momo_prt, resolve=True),
        width=None if cfg.width is None else int(cfg.width),
        camera=OmegaConf.to_container(cfg.camera, resolve=True),
        fitter=OmegaConf.to_container(cfg.fitter, resolve=True),
        fit_options={"schedule": Schedule.from_dict(OmegaConf.to_container(cfg.fit, resolve=True)),
                     "loss": hydra.utils.instantiate(cfg.loss), "optimizer": cfg.optimizer,
                     "init_pose": str(cfg.init_pose), "seed": int(cfg.seed)},
        batch_size=int(cfg.folder.batch_size),
        skip_done=bool(cfg.folder.skip_done),
        layers=OmegaConf.to_container(cfg.layers, resolve=True),
        albedo=OmegaConf.to_container(cfg.albedo, resolve=True),
        progress=bool(cfg.progress),
    )
    if summary["failed"]:
        failed = [f"{r['name']}: {r['error']}" for r in summary["rows"] if r["status"] == "failed"]
        raise FolderRunFailed(f"{summary['failed']} of {summary['images']} images failed (summary.csv in "
                              f"{cfg.paths.output_dir}):\n  " + "\n  ".join(failed))
    return summary


class FolderRunFailed(RuntimeError):
    """Some images of a folder run failed; the others are fitted and the summary is written."""


register_configs()  # the typed settings its config composes (the fitter group, ...)


@hydra.main(config_path="../configs", config_name="fit", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    return run(cfg)


if __name__ == "__main__":
    main()
