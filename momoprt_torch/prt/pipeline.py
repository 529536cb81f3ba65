"""Config-driven entry points behind ``scripts/bake.py`` and ``scripts/benchmark_bake.py``.

Each takes the composed Hydra config (an ``omegaconf`` node) and returns a metrics dict; the scripts only
write that dict under ``cfg.paths.output_dir``.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from pathlib import Path

import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import OmegaConf

from ..checks import name_list
from ..mesh import vertex_normals
from . import benchmark as bm
from .dataset import (
    bake_training_set,
    settings_hash,
    training_set_dir,
    training_set_settings,
)

logger = logging.getLogger(__name__)

__all__ = ["bake_from_config", "benchmark_from_config", "resolve_path"]

_SAMPLE_KEYS = ("k_shape", "k_expression", "corner_sigma", "expression_corners", "random_shape",
                "random_expression", "gaussian_sigma", "uniform_fraction", "active_expressions")


def resolve_path(path: str | os.PathLike) -> Path:
    """Relative paths are relative to the directory the run was launched from (Hydra's original cwd),
    so that every job of a multirun, local or on a cluster, writes to the same folder."""
    p = Path(str(path))
    if p.is_absolute():
        return p
    try:
        return Path(HydraConfig.get().runtime.cwd) / p
    except Exception:  # noqa: BLE001 - no Hydra context: plain cwd
        return Path.cwd() / p


def _model_and_mask(cfg):
    model = instantiate(cfg.model)
    mask = None
    vertex_regions = name_list(cfg.get("vertex_regions"), "vertex_regions")
    if vertex_regions:
        mask = model.region_mask(vertex_regions)
    return model, mask


def _bake_kwargs(cfg) -> dict:
    b, d = cfg.bake, cfg.dataset
    kw = {"bands": int(b.bands), "kind": str(b.kind), "num_rays": int(b.num_rays), "n": int(d.n),
          "k": int(d.k),
          "seed": int(d.seed), "shard_size": int(d.shard_size), "offset_scale": float(b.offset_scale),
          "robust": bool(b.robust), "chunk_size": None if b.chunk_size is None else int(b.chunk_size)}
    for key in _SAMPLE_KEYS:
        val = d.get(key)
        if val is not None:
            kw[key] = OmegaConf.to_object(val) if OmegaConf.is_config(val) else val
    return kw


def _record_shard(events: dict[str, list], event: str, **info) -> None:
    """The bake callback of :func:`bake_from_config`: which shards were baked and which skipped."""
    if event == "shard_done":
        events["baked"].append(info["shard"])
    elif event == "shard_skipped":
        events["skipped"].append(info["shard"])


def bake_from_config(cfg) -> dict:
    """Bake (this job's share of) a training set as configured; verify it when complete.

    Returns metrics: the folder, model hash, shards baked/skipped by this job, missing shards, whether
    the set is complete (and verified), seconds.
    """
    t0 = time.perf_counter()
    model, mask = _model_and_mask(cfg)
    kw = _bake_kwargs(cfg)
    settings = training_set_settings(model, vertex_mask=mask, **kw)
    out = (
        resolve_path(cfg.out_dir)
        if cfg.get("out_dir")
        else training_set_dir(resolve_path(cfg.paths.cache_dir), model, settings)
    )
    events: dict[str, list] = {"baked": [], "skipped": []}

    ts = bake_training_set(model, out, vertex_mask=mask, workers=int(cfg.workers),
                           worker_index=int(cfg.worker.index), worker_count=int(cfg.worker.count),
                           progress=bool(cfg.progress), callback=functools.partial(_record_shard, events),
                           **kw)
    metrics = {
        "out_dir": str(out), "model": model.name, "model_hash": model.model_hash(),
        "settings_hash": settings_hash(settings), "num_samples": ts.num_samples, "num_shards": ts.num_shards,
        "num_vertices": ts.num_vertices, "kind": ts.kind, "bands": ts.bands,
        "worker_index": int(cfg.worker.index), "worker_count": int(cfg.worker.count),
        "shards_baked": events["baked"], "shards_skipped": events["skipped"],
        "missing_shards": ts.missing_shards(), "complete": ts.complete, "verified": False,
    }
    if ts.complete and cfg.get("verify", True):
        # The last job to finish sees the whole set: check every shard once (settings, shapes, checksums).
        ts.verify()
        metrics["verified"] = True
    metrics["seconds"] = time.perf_counter() - t0
    logger.info("training set %s: %s", out,
                {k: metrics[k] for k in ("complete", "shards_baked", "missing_shards")})
    return metrics


def benchmark_from_config(cfg) -> dict:
    """Run the bake benchmark as configured by the ``benchmark`` section of ``configs/bake.yaml``."""
    model, mask = _model_and_mask(cfg)
    c = cfg.benchmark
    verts = model_vertices_mean(model)
    faces = model.faces.detach().cpu()
    normals = vertex_normals(verts, faces)
    index = torch.arange(model.num_vertices) if mask is None else torch.nonzero(mask.cpu()).squeeze(1)
    result = {"mesh": {"name": model.name, "hash": model.model_hash(), "vertices": int(index.numel()),
                       "faces": int(faces.shape[0]),
                       "vertex_regions": name_list(cfg.get("vertex_regions"), "vertex_regions")},
              "cpu_count": os.cpu_count(), "load_average_before": list(os.getloadavg()),
              "throughput": [], "scaling": [], "convergence": []}
    for kind in c.kinds:
        logger.info("throughput %s", kind)
        result["throughput"].append(bm.throughput(verts, faces, normals, index, bands=int(cfg.bake.bands),
                                                  kind=kind, num_rays=int(c.num_rays),
                                                  repeats=int(c.repeats)))
        logger.info("scaling %s", kind)
        result["scaling"].append(bm.scaling(verts, faces, normals, index, bands=int(cfg.bake.bands),
                                            kind=kind,
                                            num_rays=int(c.num_rays), workers=int(c.scaling_workers),
                                            repeats=int(c.repeats), wait_idle=float(c.get("wait_idle", 0))))
    for kind in c.kinds if c.get("convergence", True) else []:
        logger.info("convergence %s", kind)
        result["convergence"].append(bm.convergence(
            verts, faces, normals, index, bands=int(cfg.bake.bands), kind=kind, ray_counts=list(c.ray_counts),
            reference_rays=int(c.reference_rays), workers=int(c.scaling_workers)))
    # Other processes on the machine distort the timings (the scaling above all): recorded for honesty.
    result["load_average_after"] = list(os.getloadavg())
    return result


def model_vertices_mean(model) -> torch.Tensor:
    """The mean shape, float64 ``(V, 3)``."""
    return model.mean.detach().cpu().double()
