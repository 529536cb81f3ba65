"""Speed against error for the knobs of MoMo-PRT: training-set size, driving coefficients, ridge weight,
vector vs matrix transfer, and the ray count of the training bakes.

Every setting is fitted and evaluated against the same held-out shapes and the same reference (full PRT)
bakes, in one process, so that the rows of the table compare like with like. A knob's time is what it
costs where it is paid: the fit (training-set size, ridge), the per-frame transfer evaluation
(coefficients, kind) or the bake per training shape (ray count).
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import time
from collections.abc import Iterator, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from ..morphable import MorphableModel
from ..prt import bake_training_set, bake_transfer, training_set_dir
from ..regression import fit_ridge
from ..sh import light_preset
from ..timing import time_call
from ..transfer import parse_coefficients, theta_from_coefficients
from .approximation import EvaluationShapes, evaluate_approximation, evaluation_shapes, reference_transfers

log = logging.getLogger(__name__)

__all__ = ["cached_reference_transfers", "knob_sweep", "plot_pareto", "training_batches", "write_table"]


def cached_reference_transfers(
    model: MorphableModel,
    shapes: EvaluationShapes,
    bands: int,
    kind: str,
    vertex_index: torch.Tensor,
    bake_options: dict,
    cache_dir: str | Path | None,
    progress: bool = True,
) -> tuple[list[torch.Tensor], float]:
    """:func:`reference_transfers`, cached on disk under ``cache_dir/references`` (keyed by the model, the
    shapes and the bake settings), since reference bakes are the slowest part of every evaluation."""
    key = json.dumps({"model": model.model_hash(), "bands": bands, "kind": kind, "bake": bake_options,
                      "shape": shapes.shape.tolist(), "expression": shapes.expression.tolist(),
                      "vertices": vertex_index.tolist()}, sort_keys=True, default=str)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    path = (None if cache_dir is None
            else Path(cache_dir) / "references" / f"{model.name}-{kind}-{digest}.safetensors")
    if path is not None and path.exists():
        data = load_file(str(path))
        n = shapes.distance.numel()
        return [data[f"t{i}"].double() for i in range(n)], float(data["seconds"])
    refs, seconds = reference_transfers(model, shapes, bands, kind, vertex_index, bake_options, progress)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        save_file({**{f"t{i}": r.float().contiguous() for i, r in enumerate(refs)},
                   "seconds": torch.tensor(seconds)}, str(tmp))
        tmp.replace(path)
    return refs, seconds


def training_batches(training_set, coefficients: Sequence[tuple[str, int]], samples: range | None = None,
                     ) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """Stream ``(theta (N, P), targets (N, V*D))`` from a training set, one shard at a time, keeping only
    the samples whose index lies in ``samples``."""
    for shard in training_set.iter_shards():
        keep = torch.ones_like(shard["index"], dtype=torch.bool)
        if samples is not None:
            keep = (shard["index"] >= samples.start) & (shard["index"] < samples.stop)
        if not bool(keep.any()):
            continue
        theta = theta_from_coefficients(shard["shape"][keep], shard["expression"][keep], coefficients)
        yield theta.double(), shard["transfer"][keep].reshape(int(keep.sum()), -1)


def _fit(training_set, coefficients, n: int, ridge, holdout_fraction: float = 0.2):
    """Ridge fit on the first ``n`` samples; the last ``holdout_fraction`` of them choose the ridge."""
    n_val = max(1, int(round(holdout_fraction * n))) if not isinstance(ridge, (int, float)) else 0
    t0 = time.perf_counter()
    fit = fit_ridge(training_batches(training_set, coefficients, range(n - n_val)), ridge=ridge,
                    validation=training_batches(training_set, coefficients,
                                                range(n - n_val, n)) if n_val else None)
    seconds = time.perf_counter() - t0
    module = fit.to_module(training_set.bands, training_set.kind, coefficients,
                           vertex_index=training_set.vertex_index)
    return module, seconds, fit.ridge


def knob_sweep(
    model: MorphableModel,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    bake: dict,
    dataset: dict,
    regions: Sequence[str] | None = ("face",),
    evaluation: dict | None = None,
    sample_counts: Sequence[int] = (16, 32, 64, 128),
    coefficient_sets: dict[str, Any] | None = None,
    ridges: Sequence[float] = (0.0, 1e-4, 1e-2, 1.0, 100.0),
    ridge_grid: Sequence[float] = (0.0, 1e-6, 1e-4, 1e-2, 1.0),
    kinds: Sequence[str] = ("vector", "matrix"),
    ray_counts: Sequence[int] = (64, 128, 256, 512),
    workers: int = 1,
    progress: bool = True,
) -> list[dict]:
    """Fit and evaluate MoMo-PRT across its knobs; write ``knobs.csv``, ``knobs.md``, ``knobs.json`` and
    ``pareto.png`` to ``output_dir``.

    Args:
        model: the morphable model.
        output_dir: where the table and plot go.
        cache_dir: training sets and reference bakes are cached here.
        bake: base bake settings (``bands``, ``kind``, ``num_rays``, ...).
        dataset: base training-set settings (``n`` must cover the largest of ``sample_counts``).
        regions: baked and regressed vertices.
        evaluation: ``distances`` (only those up to 2 are averaged into the error), ``per_distance``,
            ``seed``, ``num_rays`` (references), ``lights``, ``other_sigma``, ``coefficients`` (which
            coefficients the held-out shapes vary; default: the largest of ``coefficient_sets``).
        sample_counts: training-set sizes (prefixes of the base set).
        coefficient_sets: name -> driving coefficients (see
            :func:`momoprt_torch.transfer.parse_coefficients`).
        ridges: fixed ridge weights.
        ridge_grid: grid searched on held-out samples for every other row.
        kinds: transfer kinds compared at the base settings (each against its own reference bakes).
        ray_counts: rays per vertex of the training bakes.
        workers: ray-casting processes.
        progress: progress bars.

    Returns:
        One row per setting: ``knob``, ``value``, ``time_s`` (and what it measures), ``error_ambient``,
        ``error_side`` (% of white, mean over held-out shapes within 2 sigma).
    """
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    evaluation = dict(evaluation or {})
    coefficient_sets = coefficient_sets or {"1+1": {"shape": 1, "expression": 1}, "3+3 (paper)": None,
                                            "6+6": {"shape": 6, "expression": 6}}
    coeffs = {name: parse_coefficients(spec, model.num_shape, model.num_expression)
              for name, spec in coefficient_sets.items()}
    eval_coeffs = parse_coefficients(evaluation.get("coefficients"), model.num_shape, model.num_expression) \
        if evaluation.get("coefficients") is not None else max(coeffs.values(), key=len)
    base_coeffs = parse_coefficients(None)
    vertex_index = model.region_indices(regions).cpu()
    mask = torch.zeros(model.num_vertices, dtype=torch.bool)
    mask[vertex_index] = True
    bands = int(bake.get("bands", 3))
    base_kind = str(bake.get("kind", "matrix"))
    lights = {name: light_preset(name, bands=bands, dtype=torch.float64)
              for name in evaluation.get("lights", ["ambient", "side"])}
    distances = [d for d in evaluation.get("distances", (0.5, 1.0, 1.5, 2.0)) if d <= 2.0]
    shapes = evaluation_shapes(model, eval_coeffs, distances=distances,
                               per_distance=int(evaluation.get("per_distance", 3)),
                               seed=int(evaluation.get("seed", 1000)),
                               other_sigma=float(evaluation.get("other_sigma", 0.0)))
    ref_options = {k: v for k, v in bake.items() if k not in ("bands", "kind")}
    ref_options.update(num_rays=int(evaluation.get("num_rays", 2048)), workers=workers)
    refs_by_kind = {}
    for kind in dict.fromkeys([base_kind, *kinds]):
        refs_by_kind[kind], _ = cached_reference_transfers(model, shapes, bands, kind, vertex_index,
                                                           ref_options, cache_dir, progress)

    def training_set(**changes):
        b = dict(bake, **{k: v for k, v in changes.items() if k in ("kind", "num_rays")})
        opts = dict(**b, **dataset, vertex_mask=mask)
        return bake_training_set(model, training_set_dir(cache_dir, model, opts), workers=workers,
                                 progress=progress, **opts)

    def errors(module, kind) -> dict[str, float]:
        res = evaluate_approximation(model, module, shapes, lights, refs_by_kind[kind])
        return {f"error_{light}": 100 * float(err.mean()) for (m, light), err in res.errors.items()
                if m == "momo_prt"} | {
            f"local_{light}": 100 * float(err.mean()) for (m, light), err in res.errors.items()
            if m == "local"}

    def transfer_time(module) -> float:
        theta = torch.zeros(1, module.num_params, dtype=module.dtype)
        with torch.no_grad():
            return time_call(lambda: module(theta), warmup=1)["wall"].median

    rows: list[dict] = []
    base = training_set()
    n_max = base.num_samples
    steps = (len(sample_counts) + len(coeffs) + len(ridges) + len(kinds) + len(ray_counts))
    bar = tqdm(total=steps, desc="knob sweep", disable=not progress)

    for n in sample_counts:
        if n > n_max:
            log.warning("sample count %d exceeds the training set (%d samples); skipped", n, n_max)
            bar.update()
            continue
        module, secs, ridge = _fit(base, base_coeffs, n, ridge_grid)
        rows.append({"knob": "training shapes", "value": n, "time_s": secs, "time_of": "fit",
                     "ridge": ridge, **errors(module, base.kind)})
        bar.update()
    for name, c in coeffs.items():
        module, secs, ridge = _fit(base, c, n_max, ridge_grid)
        rows.append({"knob": "driving coefficients", "value": f"{name} (P={len(c)})",
                     "time_s": transfer_time(module), "time_of": "transfer per frame", "fit_s": secs,
                     "ridge": ridge, **errors(module, base.kind)})
        bar.update()
    for r in ridges:
        module, secs, _ = _fit(base, base_coeffs, n_max, float(r))
        rows.append({"knob": "ridge weight", "value": r, "time_s": secs, "time_of": "fit", "ridge": r,
                     **errors(module, base.kind)})
        bar.update()
    for kind in kinds:
        ts = base if kind == base.kind else training_set(kind=kind)
        module, secs, ridge = _fit(ts, base_coeffs, n_max, ridge_grid)
        light = next(iter(lights.values())).to(module.dtype)
        normals = torch.nn.functional.normalize(torch.randn(1, module.num_vertices, 3),
                                                dim=-1).to(module.dtype)
        theta = torch.zeros(1, module.num_params, dtype=module.dtype)
        with torch.no_grad():
            irradiance = partial(module.irradiance, theta, light, normals if kind == "matrix" else None)
            shade = time_call(irradiance, warmup=1)["wall"].median
        rows.append({"knob": "transfer kind", "value": kind, "time_s": shade,
                     "time_of": "shaded irradiance per frame",
                     "fit_s": secs, "ridge": ridge, **errors(module, kind)})
        bar.update()
    with torch.no_grad():
        mean_verts = model()[0]
    for rays in ray_counts:
        ts = base if rays == int(bake.get("num_rays", 0)) else training_set(num_rays=int(rays))
        module, secs, ridge = _fit(ts, base_coeffs, n_max, ridge_grid)
        t0 = time.perf_counter()
        bake_transfer(mean_verts, model.faces, bands=bands, kind=base_kind, num_rays=int(rays),
                      vertex_mask=mask, workers=workers, progress=False,
                      **{k: v for k, v in bake.items() if k not in ("bands", "kind", "num_rays")})
        rows.append({"knob": "bake rays", "value": int(rays), "time_s": time.perf_counter() - t0,
                     "time_of": "bake per training shape", "fit_s": secs, "ridge": ridge,
                     **errors(module, base_kind)})
        bar.update()
    bar.close()
    write_table(rows, output_dir)
    plot_pareto(rows, output_dir / "pareto.png")
    return rows


def write_table(rows: list[dict], output_dir: Path) -> None:
    """``knobs.json``, ``knobs.csv`` and a markdown table ``knobs.md``."""
    (output_dir / "knobs.json").write_text(json.dumps(rows, indent=1, default=str))
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(output_dir / "knobs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    lines = [("| knob | value | time | time of | MoMo-PRT error, side (%) | MoMo-PRT error, ambient (%) |"
             " local, side (%) | local, ambient (%) |"), "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(
            f"| {r['knob']} | {r['value']} | {_fmt_time(r['time_s'])} | {r['time_of']} | "
            f"{r.get('error_side', float('nan')):.3f} | "
            f"{r.get('error_ambient', float('nan')):.3f} | "
            f"{r.get('local_side', float('nan')):.3f} | {r.get('local_ambient', float('nan')):.3f} |"
        )
    (output_dir / "knobs.md").write_text("\n".join(lines) + "\n")


def _fmt_time(s: float) -> str:
    return f"{s * 1e3:.2f} ms" if s < 1 else f"{s:.2f} s"


def plot_pareto(rows: list[dict], path: Path) -> Path:
    """Time against error, one panel per knob (each knob's time is measured where it is paid)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    knobs = list(dict.fromkeys(r["knob"] for r in rows))
    fig, axes = plt.subplots(1, len(knobs), figsize=(3.3 * len(knobs), 3.4), squeeze=False)
    for ax, knob in zip(axes[0], knobs):
        sel = [r for r in rows if r["knob"] == knob]
        for light, marker in (("side", "o"), ("ambient", "s")):
            xs = [r["time_s"] for r in sel]
            ys = [r.get(f"error_{light}", float("nan")) for r in sel]
            ax.plot(xs, ys, marker=marker, ls="-" if knob != "transfer kind" else "none", label=light)
            for x, y, r in zip(xs, ys, sel):
                ax.annotate(str(r["value"]).split(" (")[0], (x, y), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
        ax.set_xscale("log")
        ax.set_title(knob, fontsize=9)
        ax.set_xlabel(f"time: {sel[0]['time_of']} [s]", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("MoMo-PRT error vs full PRT [% of white]")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
