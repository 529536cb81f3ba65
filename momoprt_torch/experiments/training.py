"""The main job: build the model, bake (or reuse) the training set, fit MoMo-PRT, evaluate, report.

``scripts/train.py`` is a thin Hydra wrapper over :func:`run_training`, which takes plain arguments so it is
usable from notebooks and sweeps alike and returns its metrics.
"""

from __future__ import annotations

import json
import logging
import platform
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from ..morphable import MorphableModel
from ..sh import light_preset
from .approximation import (evaluate_approximation, evaluation_shapes, plot_error_vs_distance,
                            reference_transfers, summarise_by_distance)

log = logging.getLogger(__name__)

__all__ = ["run_training", "vertex_selection"]


def vertex_selection(model: MorphableModel, regions: Sequence[str] | None) -> torch.Tensor:
    """Indices of the vertices that are baked and regressed (all geometry still occludes)."""
    return model.region_indices(regions).cpu()


def _machine() -> dict:
    return {"python": platform.python_version(), "torch": torch.__version__, "threads": torch.get_num_threads(),
            "cpu": platform.processor() or platform.machine()}


def run_training(
    model: MorphableModel,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    fit: Callable[..., tuple[Any, dict]] | None = None,
    bake: dict | None = None,
    dataset: dict | None = None,
    regions: Sequence[str] | None = ("face",),
    evaluation: dict | None = None,
    compare_adam: bool = True,
    adam: dict | None = None,
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """Bake, fit and evaluate MoMo-PRT for one model; write checkpoint, metrics, report and plots.

    Args:
        model: the morphable model.
        output_dir: where artefacts go (Hydra's run dir).
        cache_dir: where baked training sets are cached across runs (keyed by model hash and settings).
        fit: ``fit(training_set, model=..., **overrides) -> (TransferRegression, report)``, by default
            :func:`momoprt_torch.regression.fit_from_training_set` (closed-form ridge, ridge weight chosen
            on held-out shards); ``configs/regression`` builds it with ``_partial_``.
        bake: ray-tracing settings of :func:`momoprt_torch.prt.bake_transfer` (``bands``, ``kind``,
            ``num_rays``, ...), shared by the training set and the reference bakes of the evaluation.
        dataset: training shapes of :func:`momoprt_torch.prt.bake_training_set` (``n``, ``k``, ``seed``,
            ``shard_size``, ...).
        regions: model regions whose vertices are baked and regressed (``None``: all vertices); all
            geometry still casts shadows.
        evaluation: ``distances``, ``per_distance``, ``seed``, ``num_rays`` (reference bakes), ``lights``,
            ``other_sigma``, ``image_size`` (frontal renders for image-space errors, 0 = off; see
            :mod:`momoprt_torch.experiments.approximation`).
        compare_adam: also train the same module with Adam and report both.
        adam: options of the Adam run (``epochs``, ``lr``, ...).
        workers: processes for ray casting.
        progress: show progress bars.

    Returns:
        The metrics dict (also written to ``metrics.json``).
    """
    from ..prt import bake_training_set, training_set_dir
    from ..regression import fit_from_training_set

    fit = fit or fit_from_training_set
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    bake = dict(bake or {})
    dataset = dict(dataset or {})
    evaluation = dict(evaluation or {})
    bands, kind = int(bake.get("bands", 3)), str(bake.get("kind", "matrix"))
    timings: dict[str, float] = {}
    vertex_index = vertex_selection(model, regions)
    mask = torch.zeros(model.num_vertices, dtype=torch.bool)
    mask[vertex_index] = True
    log.info("model %s: %d vertices, baking %d of them (regions %s)", model.name, model.num_vertices,
             vertex_index.numel(), list(regions) if regions else "all")

    set_options = dict(**bake, **dataset, vertex_mask=mask)
    set_dir = training_set_dir(cache_dir, model, set_options)
    t0 = time.perf_counter()
    ts = bake_training_set(model, set_dir, workers=workers, progress=progress, **set_options)
    timings["bake_training_set_s"] = time.perf_counter() - t0
    log.info("training set: %d samples in %s (%.1f s)", ts.num_samples, set_dir, timings["bake_training_set_s"])

    t0 = time.perf_counter()
    reg, fit_report = fit(ts, model=model)
    timings["fit_ridge_s"] = time.perf_counter() - t0
    reports = {"ridge": fit_report}
    adam_reg = None
    if compare_adam:
        t0 = time.perf_counter()
        adam_reg, adam_report = fit(ts, model=model, method="adam", adam=dict(adam or {}))
        timings["fit_adam_s"] = time.perf_counter() - t0
        reports["adam"] = adam_report
    ckpt = reg.save(output_dir / "momoprt.safetensors", metadata={"report": fit_report})

    lights = {name: light_preset(name, bands=bands, dtype=torch.float64)
              for name in evaluation.get("lights", ["ambient", "side"])}
    shapes = evaluation_shapes(
        model, reg.coefficients, distances=evaluation.get("distances", (0.5, 1, 1.5, 2, 2.5, 3, 3.5, 4)),
        per_distance=int(evaluation.get("per_distance", 3)), seed=int(evaluation.get("seed", 1000)),
        other_sigma=float(evaluation.get("other_sigma", 0.0)))
    ref_bake = {k: v for k, v in bake.items() if k not in ("bands", "kind")}
    ref_bake.update(num_rays=int(evaluation.get("num_rays", 4 * int(bake.get("num_rays", 1024)))), workers=workers)
    t0 = time.perf_counter()
    refs, bake_seconds = reference_transfers(model, shapes, bands, kind, reg.vertex_index, ref_bake, progress)
    result = evaluate_approximation(model, reg, shapes, lights, refs,
                                    image_size=int(evaluation.get("image_size", 0)))
    result.seconds["full_prt_bake"] = bake_seconds
    if adam_reg is not None:
        adam_result = evaluate_approximation(model, adam_reg, shapes, lights, refs)
        for (m, light), err in adam_result.errors.items():
            if m == "momo_prt":
                result.errors[("momo_prt_adam", light)] = err
    timings["evaluate_s"] = time.perf_counter() - t0
    summary = summarise_by_distance(result)
    plot = plot_error_vs_distance(result, output_dir / "error_vs_distance.png",
                                  title=f"MoMo-PRT vs full PRT ({model.name}, {kind}, {bands} bands)")
    within = {}
    for key, s in summary.items():
        vals = [m for d, m in zip(s["distance"], s["mean"]) if d <= 2.0]
        within[key] = sum(vals) / max(len(vals), 1)

    metrics = {
        "model": model.summary(),
        "baked_vertices": int(vertex_index.numel()),
        "bands": bands,
        "kind": kind,
        "coefficients": [f"{p}:{i}" for p, i in reg.coefficients],
        "training_set": {"dir": str(set_dir), "samples": ts.num_samples, "bake": bake, "dataset": dataset},
        "reference_bake": ref_bake,
        "fit": reports,
        "error_within_2sigma": within,
        "error_by_distance": summary,
        "seconds_per_shape": result.seconds,
        "timings": timings,
        "machine": _machine(),
        "checkpoint": str(ckpt),
        "plot": str(plot),
    }
    (output_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str))
    (output_dir / "per_shape_errors.json").write_text(json.dumps(result.rows(), indent=1))
    (output_dir / "report.md").write_text(_report(metrics))
    log.info("wrote %s", output_dir)
    return metrics


def _report(m: dict) -> str:
    lines = [
        f"# MoMo-PRT training report: {m['model']['name']}",
        "",
        f"Model `{m['model']['hash']}`: {m['model']['vertices']} vertices, {m['baked_vertices']} baked; "
        f"{m['kind']} transfer, {m['bands']} bands; driving coefficients {', '.join(m['coefficients'])}.",
        f"Training set: {m['training_set']['samples']} baked shapes.",
        "",
        "## Error against full PRT (RMS outgoing radiance, % of white)",
        "",
        "| model / light | mean within 2 sigma | " + " | ".join(
            f"d={d:g}" for d in next(iter(m["error_by_distance"].values()))["distance"]) + " |",
        "| --- | --- | " + " | ".join("---" for _ in next(iter(m["error_by_distance"].values()))["distance"]) + " |",
    ]
    for key, s in sorted(m["error_by_distance"].items()):
        lines.append(f"| {key} | {100 * m['error_within_2sigma'][key]:.3f} | "
                     + " | ".join(f"{100 * v:.3f}" for v in s["mean"]) + " |")
    lines += ["", "![error vs distance](error_vs_distance.png)", "", "## Fits", ""]
    for method, rep in m["fit"].items():
        flat = {k: v for k, v in rep.items() if isinstance(v, (int, float, str))}
        for part in ("train", "validation"):
            if isinstance(rep.get(part), dict):
                flat.update({f"{part}.{k}": v for k, v in rep[part].items() if isinstance(v, (int, float))})
        lines.append(f"- **{method}**: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
                                                     for k, v in flat.items()))
    lines += ["", "## Time per shape (s)", ""]
    lines += [f"- {k}: {v:.4g}" for k, v in m["seconds_per_shape"].items()]
    lines += ["", "## Timings (s)", ""] + [f"- {k}: {v:.1f}" for k, v in m["timings"].items()]
    return "\n".join(lines) + "\n"
