"""The real fitting step, timed as :func:`momoprt_torch.fitting.fit` runs it (issue #16).

One photometric iteration of the default schedule (closed-form shadow-aware light, kornia image loss,
landmarks, priors, rasterization, MoMo-PRT or local shading, antialiasing as configured, backward, Adam
step) on a 256 x 256 ICT-FaceKit target, with the fitter options of ``configs/fit.yaml``:

* the iteration time: the median of the fit's own per-iteration wall times (``history["seconds"]``) and
  CPU time per iteration, in a run without profiler;
* stage by stage: a second run under ``torch.profiler``, whose ranges are the labels the fitter puts around
  its stages (:data:`momoprt_torch.fitting.fitter.STEP_STAGES`; free when no profiler runs). The profiler
  slows every op (its overhead, the ratio of its iteration time to the plain one, is reported), so the
  stages are reported as their shares of the labelled time scaled to the plain run's CPU time;
* the whole default fit (landmark stage, then the photometric stage with early stopping): wall and CPU.

Local and MoMo-PRT are measured side by side in one run, so their ratio holds up on a busy machine.
"""

from __future__ import annotations

import functools
import json
import logging
import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile

from ..fitting import Schedule, fit
from ..fitting.fitter import STEP_STAGES
from ..fitting.landmarks import landmark_face_mask
from ..morphable import faces_as_they_occur
from ..prt import bake_transfer
from ..rendering import face_camera, render
from ..sh import light_preset
from ..timing import machine_info, peak_memory, torch_threads
from ..transfer import TransferRegression, parse_coefficients

__all__ = [
    "batch_throughput",
    "benchmark_fit_step",
    "fit_speed_markdown",
    "stand_in_regression",
    "step_schedule",
    "synthetic_target",
]

log = logging.getLogger(__name__)


def stand_in_regression(
    model, params: Any, regions: Sequence[str] = ("face",), num_rays: int = 64, kind: str = "matrix"
) -> TransferRegression:
    """A regression of the right size for timing: the bake of the mean face with zero weights for ``params``
    (the cost of a regression depends on its sizes only, not on its weights)."""
    mask = model.region_mask(list(regions))
    with torch.no_grad():
        baked = bake_transfer(
            model()[0], model.faces, kind=kind, num_rays=num_rays, vertex_mask=mask, progress=False
        )
    return TransferRegression.from_constant(
        baked.transfer,
        coefficients=parse_coefficients(params, model.num_shape, model.num_expression),
        vertex_index=baked.vertex_index,
        model_hash=model.model_hash(),
    )


def synthetic_target(model, transfer: TransferRegression, width: int, seed: int = 0) -> dict:
    """A face as it occurs, rendered with MoMo-PRT under the side light from a known camera, and its 68
    projected landmarks: ``{"image": (H, W, 3), "landmarks": (68, 2), "camera": Camera}``."""
    face = faces_as_they_occur(model, 1, sigma=1.0, seed=seed)
    with torch.no_grad():
        vertices = model(face["shape"], face["expression"])
        albedo = torch.full((model.num_vertices, 3), 0.6, dtype=vertices.dtype)
        camera = face_camera(width, distance=600.0, field_of_view_mm=260.0, dtype=vertices.dtype)
        theta = transfer.theta_from_coefficients(face["shape"], face["expression"])
        out = render(
            vertices,
            model.faces,
            albedo,
            light_preset("side", bands=transfer.bands),
            camera,
            shading="momo_prt",
            transfer=transfer,
            theta=theta,
        )
        landmarks = camera.project_points(vertices[:, model.landmarks])[0]
    return {"image": out.image[0], "landmarks": landmarks, "camera": camera}


def step_schedule(iterations: int, schedule: Schedule | Mapping | str | None = None) -> Schedule:
    """The schedule's (default: ``Schedule.default()``) last, photometric stage alone, for exactly
    ``iterations`` iterations (no early stop)."""
    base = Schedule.coerce(schedule)
    photometric = replace(base.stages[-1], iterations=int(iterations))
    return replace(base, stages=[photometric], min_iterations=int(iterations) + 1)


def _profiled_stages(run, iterations: int) -> dict[str, float]:
    """CPU milliseconds per iteration of each labelled stage, from one profiled run."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run()
    totals = {e.key: e.cpu_time_total for e in prof.key_averages()}  # microseconds, children included
    return {name: totals.get(label, 0.0) / 1e3 / iterations for name, label in STEP_STAGES.items()}


def _fit_target(tgt: Mapping, model, transfer: TransferRegression, shading: str, schedule: Schedule,
                options: Mapping[str, Any]):
    """:func:`fit` of a :func:`synthetic_target` with this shading and schedule, quietly."""
    return fit(tgt["image"], model, tgt["camera"], tgt["landmarks"], shading=shading,
               transfer=transfer if shading == "momo_prt" else None, schedule=schedule, progress=False,
               **options)


def benchmark_fit_step(
    model,
    transfer: TransferRegression,
    output_dir: str | Path,
    *,
    width: int = 256,
    iterations: int = 20,
    warmup: int = 3,
    shadings: Sequence[str] = ("local", "momo_prt"),
    fitter: Mapping[str, Any] | None = None,
    whole_fit: bool = True,
    threads: int | None = 1,
    seed: int = 0,
    schedule: Schedule | Mapping | str | None = None,
    mask: str | None = "landmarks",
    batch: int = 8,
) -> dict:
    """Time the real fitting iteration (and the whole fit) per shading mode; write ``fit_speed.json`` /
    ``fit_speed.md`` / ``metrics.json`` to ``output_dir`` and return the metrics.

    ``fitter``, ``schedule`` and ``mask`` (the image-loss pixels: ``"landmarks"``, the target's landmark
    face mask, or ``None``) are those of the fit being timed (``scripts/benchmark_fit.py`` takes them from
    ``configs/fit.yaml``). The whole fit's memory is the resident size it added (:func:`peak_memory`).
    ``batch > 1`` also times ``batch`` targets fitted in one batch against one by one
    (:func:`batch_throughput`)."""
    if int(iterations) < 1 or int(warmup) < 0 or int(batch) < 0:
        raise ValueError(f"iterations >= 1, warmup >= 0 and batch >= 0 expected, got {iterations}, {warmup} "
                         f"and {batch}")
    bad = [s for s in shadings if s not in ("local", "momo_prt")]
    if bad:
        raise ValueError(f"shadings: expected local and / or momo_prt, got {bad}")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    if mask not in (None, "landmarks"):
        raise ValueError(f"mask: expected 'landmarks' or None, got {mask!r}")
    options = dict(fitter or {})
    schedule = Schedule.coerce(schedule)
    with torch_threads(threads):
        tgt = synthetic_target(model, transfer, int(width), seed)
        if mask == "landmarks":
            options["pixel_mask"] = landmark_face_mask(tgt["landmarks"], None, int(width), int(width))
        n = int(warmup) + int(iterations)
        rows: dict[str, dict] = {}
        for shading in shadings:
            rows[shading] = _time_iterations(tgt, model, transfer, shading, schedule, options, n, int(warmup))
            if whole_fit:
                rows[shading].update(_time_whole_fit(tgt, model, transfer, shading, schedule, options))
            if int(batch) > 1:
                rows[shading]["batch"] = batch_throughput(
                    model, transfer, shading, int(batch), int(width), n, int(warmup), schedule, options, seed
                )
            log.info(
                "%s: %.1f ms per iteration (%.1f ms CPU)",
                shading,
                rows[shading]["iteration_ms"],
                rows[shading]["iteration_cpu_ms"],
            )
    options.pop("pixel_mask", None)
    metrics: dict[str, Any] = {
        "model": model.summary(),
        "width": int(width),
        "iterations": int(iterations),
        "warmup": int(warmup),
        "fitter": options,
        "mask": mask,
        "threads": threads,
        "transfer": {
            "coefficients": len(transfer.coefficients),
            "kind": transfer.kind,
            "vertices": int(transfer.num_vertices),
        },
        "modes": rows,
        "machine": machine_info(),
    }
    for shading, r in rows.items():
        metrics[f"iteration_ms/{shading}"] = r["iteration_ms"]
        metrics[f"iteration_cpu_ms/{shading}"] = r["iteration_cpu_ms"]
        if "fit_seconds" in r:
            metrics[f"fit_seconds/{shading}"] = r["fit_seconds"]
            metrics[f"fit_memory_mb/{shading}"] = r["fit_memory_mb"]
        if "batch" in r:
            metrics[f"batch_throughput/{shading}"] = r["batch"]["throughput_ratio"]
            metrics[f"batch_max_shape_difference/{shading}"] = r["batch"]["max_shape_difference"]
    if {"local", "momo_prt"} <= set(rows):
        metrics["ratio/momo_prt_vs_local"] = rows["momo_prt"]["iteration_ms"] / rows["local"]["iteration_ms"]
        metrics["goal/momo_prt_iteration_25ms"] = bool(rows["momo_prt"]["iteration_ms"] <= 25.0)
        if whole_fit:
            metrics["goal/momo_prt_fit_6s"] = bool(rows["momo_prt"]["fit_seconds"] <= 6.0)
    if "batch" in rows.get("momo_prt", {}):
        metrics["goal/batch_throughput_2x"] = bool(rows["momo_prt"]["batch"]["throughput_ratio"] >= 2.0)
    (out / "fit_speed.json").write_text(json.dumps(metrics, indent=1, default=str))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=str))
    (out / "fit_speed.md").write_text(fit_speed_markdown(metrics))
    return metrics


def _time_iterations(tgt, model, transfer, shading: str, schedule, options, n: int, warmup: int) -> dict:
    """Per photometric iteration of ``n`` (the first ``warmup`` not counted): the median wall time, the CPU
    time, and the profiler's stage breakdown scaled to that CPU time. A short warm-up fit first, so that
    neither mode pays the first-call costs."""
    run = functools.partial(_fit_target, tgt, model, transfer, shading, step_schedule(n, schedule), options)
    # the timed runs' own warm-up iterations follow; no need for all n here
    _fit_target(tgt, model, transfer, shading, step_schedule(max(warmup, 1), schedule), options)
    c0 = time.process_time()
    res = run()
    cpu = (time.process_time() - c0) / n
    seconds = res.history["seconds"][warmup:]
    t0 = time.perf_counter()
    stages = _profiled_stages(run, n)
    profiled = (time.perf_counter() - t0) / n
    plain = statistics.median(seconds)
    # the profiler slows every op, so its stage times are turned into shares of the labelled total and
    # scaled to the plain run's CPU time per iteration
    labelled = sum(stages.values()) or 1.0
    return {
        "iteration_ms": 1e3 * plain,
        "iteration_cpu_ms": 1e3 * cpu,
        "stages_ms": {k: 1e3 * cpu * v / labelled for k, v in stages.items()},
        "iteration_ms_quartiles": ([1e3 * q for q in statistics.quantiles(seconds, n=4)]
                                   if len(seconds) > 1 else [1e3 * plain] * 3),
        "stages_cpu_ms": stages,
        "profiler_overhead": profiled / max(plain, 1e-12),
    }


def _time_whole_fit(tgt, model, transfer, shading: str, schedule, options) -> dict:
    """The whole default fit: wall and CPU seconds, iterations, and the memory it added."""
    t0, c0 = time.perf_counter(), time.process_time()
    with peak_memory() as mem:
        full = _fit_target(tgt, model, transfer, shading, schedule, options)
    return {"fit_seconds": time.perf_counter() - t0, "fit_cpu_seconds": time.process_time() - c0,
            "fit_iterations": len(full.history["seconds"]), "fit_memory_mb": mem.increase_mb}


def batch_throughput(model, transfer, shading: str, batch: int, width: int, iterations: int, warmup: int,
                     schedule, options: Mapping[str, Any], seed: int = 0) -> dict:
    """``batch`` different targets fitted in one batched :func:`fit` against one by one, for ``iterations``
    photometric iterations each (after a warm-up fit): CPU seconds of both, their ratio (the batch's
    throughput gain), and the largest difference of the fitted shape coefficients between the two (batch
    elements are independent fits, so it is rounding only)."""
    targets = [synthetic_target(model, transfer, width, seed + i) for i in range(batch)]
    masks = torch.stack([landmark_face_mask(t["landmarks"], None, width, width) for t in targets])
    kw = dict(options)
    kw.pop("pixel_mask", None)
    kw.update(shading=shading, transfer=transfer if shading == "momo_prt" else None,
              schedule=step_schedule(iterations, schedule), progress=False)
    fit(targets[0]["image"], model, targets[0]["camera"], targets[0]["landmarks"], pixel_mask=masks[0],
        **{**kw, "schedule": step_schedule(max(warmup, 1), schedule)})
    c0 = time.process_time()
    singles = [fit(t["image"], model, t["camera"], t["landmarks"], pixel_mask=masks[i], **kw)
               for i, t in enumerate(targets)]
    single_s = time.process_time() - c0
    c0 = time.process_time()
    with peak_memory() as mem:
        together = fit(torch.stack([t["image"] for t in targets]), model, targets[0]["camera"],
                       torch.stack([t["landmarks"] for t in targets]), pixel_mask=masks, **kw)
    batch_s = time.process_time() - c0
    diff = max(float((together.shape[i] - s.shape[0]).abs().max()) for i, s in enumerate(singles))
    return {"batch": batch, "iterations": iterations, "single_cpu_s": single_s, "batch_cpu_s": batch_s,
            "throughput_ratio": single_s / max(batch_s, 1e-12), "max_shape_difference": diff,
            "batch_memory_mb": mem.increase_mb}


def fit_speed_markdown(m: Mapping[str, Any]) -> str:
    """The report: iteration time per mode, stage by stage, and the whole fit."""
    modes = list(m["modes"])
    lines = [
        f"# The real fitting step: {m['model']['name']}, {m['width']} x {m['width']}",
        "",
        (
            f"Median of {m['iterations']} iterations after {m['warmup']} warm-up, the default schedule's "
            f"photometric stage, fitter options {json.dumps(m['fitter'])}; MoMo-PRT with "
            f"{m['transfer']['coefficients']} driving coefficients ({m['transfer']['kind']}, "
            f"{m['transfer']['vertices']} vertices); torch threads {m['threads']}."
        ),
        "",
        "| | " + " | ".join(modes) + " |",
        "|---|" + "---|" * len(modes),
        "| iteration, wall ms | " + " | ".join(f"{m['modes'][s]['iteration_ms']:.1f}" for s in modes) + " |",
        "| iteration, CPU ms | "
        + " | ".join(f"{m['modes'][s]['iteration_cpu_ms']:.1f}" for s in modes)
        + " |",
    ]
    for stage in STEP_STAGES:
        lines.append(
            f"| {stage}, CPU ms | "
            + " | ".join(f"{m['modes'][s]['stages_ms'][stage]:.2f}" for s in modes)
            + " |"
        )
    lines.append(
        "| profiler overhead (x) | "
        + " | ".join(f"{m['modes'][s]['profiler_overhead']:.2f}" for s in modes)
        + " |"
    )
    if all("fit_seconds" in m["modes"][s] for s in modes):
        lines.append(
            "| whole default fit, wall s | "
            + " | ".join(f"{m['modes'][s]['fit_seconds']:.1f}" for s in modes)
            + " |"
        )
        lines.append(
            "| whole default fit, iterations | "
            + " | ".join(str(m["modes"][s]["fit_iterations"]) for s in modes)
            + " |"
        )
    if all("fit_memory_mb" in m["modes"][s] for s in modes):
        lines.append("| whole default fit, memory added MB (lower bound) | "
                     + " | ".join(f"{m['modes'][s]['fit_memory_mb']:.0f}" for s in modes) + " |")
    if all("batch" in m["modes"][s] for s in modes):
        b = {s: m["modes"][s]["batch"] for s in modes}
        lines += [
            f"| {b[modes[0]]['batch']} targets one by one, CPU s | "
            + " | ".join(f"{b[s]['single_cpu_s']:.1f}" for s in modes) + " |",
            f"| {b[modes[0]]['batch']} targets in one batch, CPU s | "
            + " | ".join(f"{b[s]['batch_cpu_s']:.1f}" for s in modes) + " |",
            "| batch throughput gain (x) | "
            + " | ".join(f"{b[s]['throughput_ratio']:.2f}" for s in modes) + " |",
            "| batch vs one by one, max shape difference (sigma) | "
            + " | ".join(f"{b[s]['max_shape_difference']:.2g}" for s in modes) + " |",
            "| batch, memory added MB (lower bound) | "
            + " | ".join(f"{b[s]['batch_memory_mb']:.0f}" for s in modes) + " |",
        ]
    if any("fit_memory_mb" in m["modes"][s] or "batch" in m["modes"][s] for s in modes):
        lines += ["", ("Memory added: what a run added to this process's resident size "
                       "(`timing.peak_memory`), a lower bound here, since memory the earlier runs of the "
                       "same process freed is reused unseen.")]
    if "ratio/momo_prt_vs_local" in m:
        lines += [
            "",
            f"MoMo-PRT / local per iteration: {m['ratio/momo_prt_vs_local']:.2f}x. Goals: "
            f"iteration <= 25 ms: {m['goal/momo_prt_iteration_25ms']}"
            + (f"; whole fit <= 6 s: {m['goal/momo_prt_fit_6s']}" if "goal/momo_prt_fit_6s" in m else "")
            + (f"; batch throughput >= 2x: {m['goal/batch_throughput_2x']}" if "goal/batch_throughput_2x" in m
               else "")
            + ".",
        ]
    return "\n".join(lines) + "\n"
