"""Shadow-aware reconstruction: the independent benchmark (Mitsuba targets) or the same-renderer Table 2.

    python scripts/reconstruction.py experiment=benchmark_ict [benchmark.split=test] [key=value ...]
    python scripts/reconstruction.py experiment=same_renderer_ict [momo_prt.checkpoint=...]

Artefacts go to the Hydra run dir under ``outputs/reconstruction/`` (see ``configs/reconstruction.yaml``);
rerun with ``hydra.run.dir=<that dir>`` to resume a crashed benchmark without refitting finished targets.
"""

from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.checks import name_list
from momoprt_torch.config_store import register_configs
from momoprt_torch.experiments.reconstruction import run_benchmark, run_reconstruction
from momoprt_torch.fitting import Schedule
from momoprt_torch.timing import torch_threads

log = logging.getLogger("reconstruction")
PROTOCOLS = ("independent", "same_renderer")


def run(cfg: DictConfig) -> dict:
    """The script's work on a composed config (tests call this with Hydra's compose API)."""
    if cfg.protocol not in PROTOCOLS:
        raise ValueError(f"protocol: expected one of {PROTOCOLS}, got {cfg.protocol!r}")
    model = hydra.utils.instantiate(cfg.model)
    with torch_threads(cfg.threads):
        return _independent(cfg, model) if cfg.protocol == "independent" else _same_renderer(cfg, model)


def _container(node) -> dict:
    return OmegaConf.to_container(node, resolve=True)


def _independent(cfg: DictConfig, model) -> dict:
    if cfg.get("mitsuba_threads") is not None:
        from momoprt_torch.rendering.mitsuba import MitsubaUnavailableError, import_mitsuba

        try:
            import_mitsuba(threads=int(cfg.mitsuba_threads))
        # cached targets need no renderer; make_targets says when it does
        except MitsubaUnavailableError as exc:
            log.warning("mitsuba unavailable (%s); only cached targets can be used", exc)
    metrics = run_benchmark(
        model,
        cfg.paths.output_dir,
        cfg.paths.cache_dir,
        targets=hydra.utils.instantiate(cfg.targets, _convert_="all"),
        benchmark=hydra.utils.instantiate(cfg.benchmark, _convert_="all"),
        schedule=Schedule.from_dict(_container(cfg.fit)),
        loss=hydra.utils.instantiate(cfg.loss),
        fitter=_container(cfg.fitter),
        checkpoint=cfg.momo_prt.checkpoint,
        train=_container(cfg.momo_prt.train),
        reference_errors=cfg.reference_errors,
    )
    log.info("\n%s", metrics["table"])
    log.info("goals: %s", metrics["goals"])
    return {k: metrics[k] for k in ("means", "goals", "tests", "by_hardness", "noise", "transfer_at_truth")}


def _same_renderer(cfg: DictConfig, model) -> dict:
    sr = cfg.same_renderer
    metrics = run_reconstruction(
        model,
        cfg.paths.output_dir,
        cfg.paths.cache_dir,
        num_faces=int(sr.num_faces),
        seed=int(sr.seed),
        sigma=float(sr.sigma),
        width=int(sr.width),
        light=str(sr.light),
        target_bake=_container(sr.target_bake),
        checkpoint=cfg.momo_prt.checkpoint,
        train=_container(cfg.momo_prt.train),
        schedule=Schedule.from_dict(_container(cfg.fit)),
        loss=hydra.utils.instantiate(cfg.loss),
        fitter={k: v for k, v in _container(cfg.fitter).items() if k != "full_prt"},
        use_landmarks=bool(sr.use_landmarks),
        camera=_container(sr.camera),
        face_regions=name_list(sr.face_regions, "same_renderer.face_regions", allow_none=False),
        alpha=float(sr.alpha),
        save_images=bool(sr.save_images),
        progress=bool(cfg.progress),
    )
    log.info("\n%s", metrics["table"])
    log.info("goals: %s", metrics["goals"])
    return {k: metrics[k] for k in ("means", "goals", "tests")}


register_configs()  # the typed settings its config composes (the fitter group, ...)


@hydra.main(config_path="../configs", config_name="reconstruction", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    return run(cfg)


if __name__ == "__main__":
    main()
