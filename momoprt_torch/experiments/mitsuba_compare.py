"""Time per frame against error: MoMo-PRT, full PRT and the local model beside Mitsuba 3, on one face.

One face, one camera, one light for everything. The ground truth is Mitsuba's ``direct`` integrator at a
high sample count (rendered as two independent halves, so that its own Monte Carlo noise is measured and
can be taken out of every error). Each method is timed per frame as a user would pay for a new face
shape: model evaluation, then

* ``local``: unshadowed SH shading (rasterised, per pixel);
* ``momo_prt``: the transfer regression evaluated for the shape, PRT shading;
* ``full_prt``: an embree bake of the exact shape (``vector`` or ``matrix``, several ray counts), PRT shading;
* ``mitsuba``: the new vertices and normals uploaded (BVH rebuild), then ``spp`` samples per pixel; Mitsuba's
  one-off kernel compilation (first frame) is reported separately.

Error = RMS over the face-region pixels and RGB of the difference to the ground truth, relative to white
(the README's image metric). ``error`` is measured against the ground truth as is; ``error_true`` takes
the ground truth's own noise out (``sqrt(error^2 - noise^2)``, since that noise is independent of every
method's). "Cost at equal error" interpolates Mitsuba's measured curve (log error against log spp, and
log time against log spp) at MoMo-PRT's error.
"""

from __future__ import annotations

import csv
import functools
import json
import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ..checks import coerce_settings
from ..io import linear_to_srgb, write_image
from ..metrics import masked_rms
from ..plotting import save_figure
from ..prt import bake_transfer
from ..rendering import mitsuba as mb
from ..rendering import path_traced_scene, render
from ..rendering.camera import framing_camera
from ..rendering.compare import difference_norm, save_comparison_figure
from ..timing import machine_info, time_once, time_round_robin
from .training import ensure_transfer

log = logging.getLogger(__name__)

__all__ = ["FrameTimingSettings", "FullPRTSweepSettings", "MitsubaSettings", "face_coefficients",
           "interpolate_loglog", "plot_time_vs_error", "run_mitsuba_comparison"]

_DTYPE = torch.float32  # every method renders in float32


# --------------------------------------------------------------------------------------------- helpers
def face_coefficients(
    model,
    seed: int = 0,
    sigma: float = 1.0,
    num_shape: int | None = None,
    num_expression: int | None = None,
    color_sigma: float | None = None,
) -> dict[str, torch.Tensor]:
    """One random face ``{"shape", "expression", "color"}`` ``(1, K')`` from ``model.sample`` with ``sigma``
    (0: the mean face), only the first ``num_shape`` / ``num_expression`` components non-zero (None: all);
    the colour with ``color_sigma`` (default ``sigma``)."""
    c = model.sample(torch.Generator().manual_seed(int(seed)), batch=1, sigma=float(sigma),
                     num_shape=num_shape, num_expression=num_expression)
    cs = float(sigma if color_sigma is None else color_sigma)
    col = model.sample(torch.Generator().manual_seed(int(seed)), batch=1, sigma=cs)["color"]
    return {"shape": c["shape"], "expression": c["expression"], "color": col}


def interpolate_loglog(x: Sequence[float], y: Sequence[float], y_target: float, slope: float | None = None
                       ) -> tuple[float, str]:
    """``x`` where the piecewise log-log curve ``y(x)`` (``y`` decreasing) reaches ``y_target``.

    Returns ``(x, how)`` with ``how`` ``"interpolated"``, ``"extrapolated"`` (beyond the last point, along
    ``slope`` in log-log, e.g. ``-0.5`` for Monte Carlo, or the last segment's) or ``"below_first"``
    (the first point already does better: ``x[0]`` is returned).
    """
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    lt = math.log(y_target)
    if lt >= ly[0]:
        return float(x[0]), "below_first"
    for i in range(len(lx) - 1):
        if ly[i] >= lt >= ly[i + 1] and ly[i] != ly[i + 1]:
            f = (lt - ly[i]) / (ly[i + 1] - ly[i])
            return float(math.exp(lx[i] + f * (lx[i + 1] - lx[i]))), "interpolated"
    s = slope if slope is not None else (ly[-1] - ly[-2]) / (lx[-1] - lx[-2]) if len(lx) > 1 else -0.5
    if s >= 0:
        return float("inf"), "unreachable"
    return float(math.exp(lx[-1] + (lt - ly[-1]) / s)), "extrapolated"


def _interp_log(x: Sequence[float], y: Sequence[float], x_at: float) -> float:
    """log-log linear interpolation (and extrapolation along the end segments) of ``y(x)`` at ``x_at``."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    if len(lx) == 1:
        return float(y[0] * x_at / x[0])
    la = math.log(x_at)
    i = int(np.clip(np.searchsorted(lx, la) - 1, 0, len(lx) - 2))
    f = (la - lx[i]) / (lx[i + 1] - lx[i])
    return float(math.exp(ly[i] + f * (ly[i + 1] - ly[i])))


def _time(fn, repeats: int, budget_s: float, clock: str) -> tuple[dict, Any]:
    """First call (kept apart: JIT compiles, caches), then the median of up to ``repeats`` more calls
    within about ``budget_s`` seconds (at least one) with :func:`time_round_robin`."""
    first, result = time_once(fn, clock)
    n = int(max(1, min(repeats, budget_s // max(first, 1e-9))))
    if first > budget_s:  # too slow to repeat: one more timed call after the warm one
        t, _ = time_once(fn, clock)
        stats = {"median": t, "q1": t, "q3": t, "min": t, "repeats": 1, "clock": clock}
    else:
        stats = time_round_robin({"f": fn}, repeats=n, warmup=1, clock=clock)["f"].to_dict()
    stats["first"] = first
    return stats, result


def plot_time_vs_error(rows: list[dict], path: str | Path, title: str = "", equal: dict | None = None,
                       clock: str = "cpu") -> Path:
    """Log-log plot: time per frame (x) against error (y) for every method, on the same axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    styles = {"mitsuba": ("o-", "C0"), "full_prt_vector": ("s-", "C1"), "full_prt_matrix": ("^-", "C2"),
              "momo_prt": ("*", "C3"), "local": ("D", "C7")}
    labels = {"mitsuba": "Mitsuba 3 (direct, spp)", "full_prt_vector": "full PRT vector (rays)",
              "full_prt_matrix": "full PRT matrix (rays)", "momo_prt": "MoMo-PRT",
              "local": "local (no shadows)"}
    for method, (marker, color) in styles.items():
        pts = [r for r in rows if r["method"] == method]
        if not pts:
            continue
        x = [r["time_s"] for r in pts]
        y = [100 * r["error_true"] for r in pts]
        ax.plot(x, y, marker, color=color, label=labels[method], markersize=12 if method == "momo_prt" else 6)
        if method in ("mitsuba", "full_prt_vector", "full_prt_matrix"):
            offset = (4, -11) if method == "full_prt_matrix" else (4, 4)
            for r, xi, yi in zip(pts, x, y):
                ax.annotate(str(r["samples"]), (xi, yi), textcoords="offset points", xytext=offset,
                            fontsize=7, color=color)
    if equal and math.isfinite(equal.get("time_s", float("nan"))):
        ax.axhline(100 * equal["error"], color="C3", lw=0.8, ls="--")
        ax.plot([equal["time_s"]], [100 * equal["error"]], "x", color="C0", markersize=10,
                label=f"Mitsuba at MoMo-PRT's error ({equal['spp']:.0f} spp, {equal['how']})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"time per frame (s, median {clock} time)")
    ax.set_ylabel("error vs ground truth (% of white, GT noise removed)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return save_figure(fig, path)


def _machine() -> dict:
    info = machine_info()
    try:
        import drjit as dr
        import mitsuba as mi

        info.update(mitsuba=mi.__version__, drjit=dr.__version__, llvm=os.environ.get("DRJIT_LIBLLVM_PATH"))
    except ImportError:
        pass
    return info


# --------------------------------------------------------------------------------------------- settings
@dataclass
class MitsubaSettings:
    """Mitsuba 3 in the comparison (``direct`` integrator on the CPU LLVM variant)."""

    spp: list[int] = field(default_factory=lambda: [1, 4, 16, 64, 256, 1024])
    reference_spp: int = 4096     # ground truth, rendered as two independent halves to measure its noise
    threads: int = 1              # Dr.Jit LLVM worker threads (same CPU budget as torch by default)
    variant: str = mb.DEFAULT_VARIANT
    envmap_size: list[int] = field(default_factory=lambda: [128, 256])  # lat-long texels (height, width)
    pixel_sampling: str = "center"  # center (like our rasterizer) | box (mi.render with a box filter)
    emitter_samples: int = 1
    bsdf_samples: int = 1
    max_lanes: int = 1 << 22      # samples traced at once (memory bound)
    seed: int = 0

    def __post_init__(self):
        if int(self.reference_spp) < 2 or any(int(s) < 1 for s in self.spp):
            raise ValueError("mitsuba.spp: expected positive sample counts and reference_spp >= 2, got "
                             f"{sorted(self.spp)}, {self.reference_spp}")


@dataclass
class FullPRTSweepSettings:
    """Full PRT in the comparison: a bake of the exact shape (:func:`~momoprt_torch.prt.bake_transfer`) per
    frame, at several ray counts, then per-pixel shading."""

    kinds: list[str] = field(default_factory=lambda: ["vector", "matrix"])
    ray_counts: list[int] = field(default_factory=lambda: [64, 256, 1024, 4096])
    workers: int = 1
    seed: int = 0


@dataclass
class FrameTimingSettings:
    """Per-method frame timing."""

    repeats: int = 7              # at most this many timed frames per method (median reported)
    budget_s: float = 20.0        # seconds of repeated frames per method (slow ones get fewer, at least 1)
    clock: str = "cpu"            # cpu (process CPU time, all threads: load-independent) | wall


# --------------------------------------------------------------------------------------------- experiment
class _Frames:
    """One face, camera, light and Mitsuba scene, and each method's frame for a new shape: the model
    evaluated, then the method's transfer (if any) and its render."""

    def __init__(self, model, coeffs: dict, albedo, camera, light: torch.Tensor, bands: int,
                 vertex_mask: torch.Tensor, regression, scene, mitsuba: MitsubaSettings,
                 full_prt: FullPRTSweepSettings):
        self.model, self.coeffs, self.albedo, self.camera = model, coeffs, albedo, camera
        self.faces, self.light, self.bands, self.vertex_mask = model.faces, light, bands, vertex_mask
        self.regression, self.scene, self.full_prt_settings = regression, scene, full_prt
        self.theta_args = (coeffs["shape"].to(_DTYPE), coeffs["expression"].to(_DTYPE))
        self.ms_kwargs = {"pixel_sampling": str(mitsuba.pixel_sampling), "max_lanes": int(mitsuba.max_lanes)}
        self.frame_seed = int(mitsuba.seed) + 17
        self.bakes: dict[tuple[str, int], Any] = {}

    def shape(self):
        with torch.no_grad():
            v = self.model(self.coeffs["shape"], self.coeffs["expression"])[0].to(_DTYPE)
            return v, self.model.vertex_normals(v[None])[0]

    def mitsuba(self, spp: int) -> torch.Tensor:
        v, n = self.shape()
        self.scene.update(v, n)
        self.frame_seed += 1
        return self.scene.render(spp, seed=self.frame_seed, **self.ms_kwargs)

    def local(self) -> torch.Tensor:
        v, n = self.shape()
        with torch.no_grad():
            return render(v, self.faces, self.albedo, self.light, self.camera, normals=n).image[0]

    def momo_prt(self) -> torch.Tensor:
        v, n = self.shape()
        reg = self.regression
        with torch.no_grad():
            t = reg(reg.theta_from_coefficients(*self.theta_args))
            return render(v, self.faces, self.albedo, self.light, self.camera, shading="momo_prt", transfer=t,
                          transfer_vertices=reg.vertex_index, normals=n).image[0]

    def full_prt(self, kind: str, rays: int) -> torch.Tensor:
        v, n = self.shape()
        s = self.full_prt_settings
        res = bake_transfer(v, self.faces, n, bands=self.bands, kind=kind, num_rays=rays,
                            vertex_mask=self.vertex_mask, seed=int(s.seed), workers=int(s.workers),
                            progress=False)
        self.bakes[(kind, rays)] = res
        with torch.no_grad():
            return render(v, self.faces, self.albedo, self.light, self.camera, shading="full_prt",
                          transfer=res.transfer, transfer_vertices=res.vertex_index, normals=n).image[0]


@dataclass
class _Errors:
    """Error against the ground truth over the region's pixels, as is and with its noise taken out."""

    ground_truth: torch.Tensor
    noise: float
    region_px: torch.Tensor

    def __call__(self, img: torch.Tensor) -> dict:
        e = masked_rms(img, self.ground_truth, self.region_px)
        return {"error": e, "error_true": self.true(e),
                "bias": float((img.double() - self.ground_truth.double())[self.region_px].mean())}

    def true(self, e: float) -> float:
        return math.sqrt(max(e * e - self.noise * self.noise, 0.0))


def _ground_truth(scene, mitsuba: MitsubaSettings, ms_kwargs: dict, region_px: torch.Tensor, bar):
    """Mitsuba at ``reference_spp`` as two independent halves: their mean, its noise, and the seconds."""
    ref_spp, seed0 = int(mitsuba.reference_spp), int(mitsuba.seed)
    half = ref_spp // 2
    t0 = time.perf_counter()
    gt_a = scene.render(half, seed=seed0 + 1_000_001, **ms_kwargs)
    bar.update()
    gt_b = scene.render(ref_spp - half, seed=seed0 + 2_000_003, **ms_kwargs)
    bar.update()
    seconds = time.perf_counter() - t0
    gt = (gt_a * half + gt_b * (ref_spp - half)) / ref_spp
    # Var(gt) = Var(a-b) * h (N-h) / N^2 for halves of h and N-h samples
    noise = masked_rms(gt_a, gt_b, region_px) * math.sqrt(half * (ref_spp - half)) / ref_spp
    return gt, noise, seconds


def _row(method: str, samples, stats: dict, errors: dict) -> dict:
    return {"method": method, "samples": samples, "time_s": stats["median"], "first_s": stats["first"],
            "repeats": stats["repeats"], "q1_s": stats["q1"], "q3_s": stats["q3"], **errors}


def _time_methods(frames: _Frames, errors: _Errors, spps: Sequence[int], full_prt: FullPRTSweepSettings,
                  timing: FrameTimingSettings, out: Path, bar):
    """Every method's frame timed and scored: Mitsuba per spp, local, MoMo-PRT, full PRT per kind and ray
    count. Returns the rows, the images by label and the full-PRT images by ``(kind, rays)``."""
    clock, reps, budget = str(timing.clock), int(timing.repeats), float(timing.budget_s)
    rows: list[dict] = []
    images: dict[str, torch.Tensor] = {"ground truth": errors.ground_truth}
    for spp in spps:
        stats, img = _time(functools.partial(frames.mitsuba, spp), reps, budget, clock)
        rows.append(_row("mitsuba", spp, stats, errors(img)))
        for ext in ("exr", "png"):
            write_image(out / "images" / f"mitsuba_{spp}.{ext}", img)
        images[f"mitsuba {spp} spp"] = img
        bar.update()
    for name, fn in (("local", frames.local), ("momo_prt", frames.momo_prt)):
        stats, img = _time(fn, reps, budget, clock)
        rows.append(_row(name, "", stats, errors(img)))
        for ext in ("png", "exr"):
            write_image(out / "images" / f"{name}.{ext}", img)
        images[name] = img
        bar.update()
    full_images: dict[tuple[str, int], torch.Tensor] = {}
    for kind in full_prt.kinds:
        for rays in sorted(int(r) for r in full_prt.ray_counts):
            stats, img = _time(functools.partial(frames.full_prt, kind, rays), reps, budget, clock)
            rows.append(_row(f"full_prt_{kind}", rays, stats, errors(img)))
            full_images[(kind, rays)] = img
            bar.update()
    return rows, images, full_images


def _equal_error_costs(rows: Sequence[dict], kinds: Sequence[str]) -> tuple[dict, dict]:
    """What Mitsuba (and full PRT per kind) would cost at MoMo-PRT's error, interpolated on their curves."""
    mit = [r for r in rows if r["method"] == "mitsuba"]
    momo = next(r for r in rows if r["method"] == "momo_prt")
    target = max(momo["error_true"], 1e-12)
    curve = [(r["samples"], max(r["error_true"], 1e-12), r["time_s"]) for r in mit]
    spp_eq, how = interpolate_loglog([c[0] for c in curve], [c[1] for c in curve], target, slope=-0.5)
    time_eq = _interp_log([c[0] for c in curve], [c[2] for c in curve],
                          spp_eq) if math.isfinite(spp_eq) else float("inf")
    equal = {"error": target, "spp": spp_eq, "time_s": time_eq, "how": how,
             "speedup": time_eq / momo["time_s"] if momo["time_s"] > 0 else float("nan")}
    equal_full = {}
    for kind in kinds:
        fr = [r for r in rows if r["method"] == f"full_prt_{kind}"]
        if fr:
            xs = [r["samples"] for r in fr]
            ys = [max(r["error_true"], 1e-12) for r in fr]
            rays_eq, how_f = interpolate_loglog(xs, ys, target)
            if how_f == "extrapolated" and ys[-1] > 0.8 * ys[0]:
                how_f, rays_eq = "unreachable (error floor)", float("inf")
            t_f = (_interp_log(xs, [r["time_s"] for r in fr], rays_eq) if math.isfinite(rays_eq)
                   else float("inf"))
            equal_full[kind] = {"rays": rays_eq, "time_s": t_f, "how": how_f}
    return equal, equal_full


def _full_prt_against_ground_truth(model, bake, img: torch.Tensor, errors: _Errors, tri: torch.Tensor):
    """Where full PRT differs from the ground truth: how concentrated the squared error is (the worst 1 %
    of the pixels) and the error over smooth against crease triangles (the AO range across a triangle)."""
    ao = torch.ones(model.num_vertices)
    if getattr(bake, "ao", None) is not None:
        ao[bake.vertex_index] = bake.ao.float().cpu()
    ao_range = ao[model.faces].amax(1) - ao[model.faces].amin(1)  # per triangle
    px_range = ao_range[tri.clamp_min(0)]
    gt, region_px = errors.ground_truth, errors.region_px
    sq = (img.double() - gt.double())[region_px].square().mean(-1).sort(descending=True).values
    top = max(1, sq.numel() // 100)
    interp_top = {"top1pct_share": float(sq[:top].sum() / sq.sum().clamp_min(1e-30)),
                  "without_top1pct": math.sqrt(max(float(sq[top:].mean()) - errors.noise ** 2, 0.0))}
    interp = {}
    for label, sel in (("smooth", region_px & (px_range < 0.05)), ("crease", region_px & (px_range >= 0.05))):
        if bool(sel.any()):
            e = masked_rms(img, gt, sel)
            interp[label] = {"pixels": int(sel.sum()), "fraction": float(sel.sum() / region_px.sum()),
                             "error": e, "error_true": errors.true(e),
                             "bias": float((img.double() - gt.double())[sel].mean())}
    return interp, interp_top


def _figures(out: Path, images: dict, full_images: dict, best_full, errors: _Errors, spps: Sequence[int]):
    gt, region_px = errors.ground_truth, errors.region_px
    srgb = {k: linear_to_srgb(v) for k, v in images.items() if k in ("ground truth", "local", "momo_prt")
            or k.startswith("full PRT") or k == f"mitsuba {spps[0]} spp" or k == f"mitsuba {spps[-1]} spp"}
    diff = difference_norm(images["momo_prt"], gt)
    save_comparison_figure(srgb, diff, "MoMo-PRT - GT (linear)", out / "comparison.png", region_px)
    write_image(out / "difference_momo_prt.exr", diff.unsqueeze(-1))
    if best_full is not None:
        dfull = difference_norm(full_images[best_full], gt)
        write_image(out / "difference_full_prt.exr", dfull.unsqueeze(-1))
        _heatmaps(out / "difference.png",
                  {"MoMo-PRT - GT": diff, f"full PRT {best_full[0]} {best_full[1]} - GT": dfull,
                   "local - GT": difference_norm(images["local"], gt)}, region_px)


def _mitsuba_startup(scene, frames: _Frames, mcfg: MitsubaSettings, tcfg: FrameTimingSettings):
    """Mitsuba's one-off cost: the first frame traces and JIT-compiles the kernels (or loads them from
    Dr.Jit's on-disk kernel cache); the second frame of the same kind shows what is left per frame.

    Returns ``(first_frame_s, second_frame_s, jit_statistics)``."""
    first_v, first_n = frames.shape()
    one_frame = functools.partial(_first_frame, scene, first_v, first_n, int(mcfg.seed) + 7, frames.ms_kwargs)
    (first_frame_s, _), jit = mb.jit_statistics(functools.partial(time_once, one_frame, str(tcfg.clock)))
    second_frame_s, _ = time_once(one_frame, str(tcfg.clock))
    return first_frame_s, second_frame_s, jit


def _write_images(folder: Path, images: dict, full_images: dict, gt: torch.Tensor):
    """Every full-PRT frame, the ground truth, and ``full_prt.*``: the most-rayed bake of the vector kind
    (else the first kind), which also joins ``images``. Returns its ``(kind, rays)`` or ``None``."""
    for (kind, rays), img in full_images.items():
        write_image(folder / f"full_prt_{kind}_{rays}.png", img)
    best_full = None
    if full_images:
        kind0 = "vector" if any(k == "vector" for k, _ in full_images) else next(iter(full_images))[0]
        best_full = (kind0, max(r for k, r in full_images if k == kind0))
        images[f"full PRT {best_full[0]} {best_full[1]}"] = full_images[best_full]
        for ext in ("png", "exr"):
            write_image(folder / f"full_prt.{ext}", full_images[best_full])
    for ext in ("exr", "png"):
        write_image(folder / f"ground_truth.{ext}", gt)
    return best_full


def _against_full_prt(kind: str, images: dict, full_images: dict, best_full, region_px) -> dict:
    """How far MoMo-PRT and local are from full PRT itself (the regression's own error, as in Fig. 3),
    against the most-rayed bake of the regression's kind."""
    if not full_images:
        return {}
    kind_ref = kind if any(k == kind for k, _ in full_images) else best_full[0]
    ref_key = (kind_ref, max(r for k, r in full_images if k == kind_ref))
    vs_full: dict[str, Any] = {name: masked_rms(images[name], full_images[ref_key], region_px)
                               for name in ("momo_prt", "local")}
    vs_full["reference"] = f"full_prt_{ref_key[0]}_{ref_key[1]}"
    return vs_full


def _write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    keys = ["method", "samples", "time_s", "first_s", "repeats", "q1_s", "q3_s", "error", "error_true",
            "bias"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows({k: r.get(k) for k in keys} for r in rows)


def _row_metrics(rows, equal_full: Mapping[str, Any], interp_top: Mapping[str, Any],
                 interp: Mapping[str, Any]) -> dict:
    """The flat per-row metrics: each Mitsuba spp and full-PRT bake's error and time, equal-error costs and
    full PRT against the ground truth."""
    metrics: dict[str, Any] = {}
    for r in rows:
        if r["method"] in ("mitsuba",) or r["method"].startswith("full_prt"):
            tag = f"{r['method']}_{r['samples']}"
            metrics[f"error_{tag}"] = r["error_true"]
            metrics[f"time_{tag}_s"] = r["time_s"]
    for kind, e in equal_full.items():
        metrics[f"equal_error_full_prt_{kind}_rays"] = e["rays"]
        metrics[f"equal_error_full_prt_{kind}_time_s"] = e["time_s"]
    for key, value in interp_top.items():
        metrics[f"full_prt_vs_gt_{key}"] = value
    for label, d in interp.items():
        metrics[f"full_prt_vs_gt_{label}_error"] = d["error_true"]
        metrics[f"full_prt_vs_gt_{label}_fraction"] = d["fraction"]
    return metrics


def _face_and_camera(model, face: Mapping | None, width: int, camera: Mapping | None):
    """The comparison's face (:func:`face_coefficients`), its vertices, albedo and normals, and the camera
    framing it."""
    coeffs = face_coefficients(model, **dict(face or {}))
    with torch.no_grad():
        verts = model(coeffs["shape"], coeffs["expression"])[0].to(_DTYPE)
        albedo = model.albedo(coeffs["color"], clamp=True)[0].to(_DTYPE)
        normals = model.vertex_normals(verts[None])[0]
    cam = framing_camera(verts, int(width),
                         **{"distance": 600.0, "field_of_view_mm": 260.0, **dict(camera or {})})
    return coeffs, verts, albedo, normals, cam


def _headline_metrics(model, width: int, light_name: str, negative: str, neg: Mapping,
                      mcfg: MitsubaSettings, region_px: torch.Tensor, rows: Sequence[dict],
                      measured: Mapping[str, float], jit: Mapping, reg, reg_info: Mapping, equal: Mapping,
                      vs_full: Mapping) -> dict[str, Any]:
    """The flat ``metrics.json`` of :func:`run_mitsuba_comparison`, before the per-row metrics;
    ``measured``: the reference's time and noise, the mask agreement and the scene and first-frame times,
    under their metric names."""
    momo = next(r for r in rows if r["method"] == "momo_prt")
    local = next(r for r in rows if r["method"] == "local")
    return {
        "model": model.name, "model_hash": model.model_hash(), "width": int(width), "light": light_name,
        "negative_mode": negative, "light_negative_fraction": neg["fraction"],
        "mitsuba_version": _machine().get("mitsuba"), "mitsuba_threads": mcfg.threads,
        "pixel_sampling": mcfg.pixel_sampling, "reference_spp": int(mcfg.reference_spp),
        **measured, "region_pixels": int(region_px.sum()),
        "mitsuba_jit_compile_s": jit["compile_s"], "mitsuba_jit_codegen_s": jit["codegen_s"],
        "mitsuba_kernels_compiled": jit["compiled"],
        "mitsuba_kernels_cached": jit["cache_hits"],
        "error_local": local["error_true"], "error_momo_prt": momo["error_true"],
        "time_local_s": local["time_s"], "time_momo_prt_s": momo["time_s"],
        "momo_prt_trained": bool(reg_info.get("trained")), "momo_prt_kind": reg.kind,
        "equal_error_mitsuba_spp": equal["spp"], "equal_error_mitsuba_time_s": equal["time_s"],
        "equal_error_how": equal["how"], "equal_error_speedup": equal["speedup"],
        "momo_prt_vs_full_prt": vs_full.get("momo_prt"), "local_vs_full_prt": vs_full.get("local"),
        "full_prt_reference": vs_full.get("reference"),
    }


def run_mitsuba_comparison(
    model,
    output_dir: str | Path,
    *,
    light: torch.Tensor | None = None,
    light_name: str = "lobe",
    negative: str = "error",
    face: dict | None = None,
    width: int = 256,
    camera: dict | None = None,
    regions: Sequence[str] | None = ("face",),
    checkpoint: str | None = None,
    train: dict | None = None,
    cache_dir: str | Path = "outputs/cache",
    full_prt: FullPRTSweepSettings | dict | None = None,
    mitsuba: MitsubaSettings | dict | None = None,
    timing: FrameTimingSettings | dict | None = None,
    progress: bool = True,
) -> dict:
    """Render one face with every method, time them per frame and measure their error against Mitsuba.

    Phases: the face, camera and light; MoMo-PRT (a checkpoint or trained); the Mitsuba scene and its
    coverage against our rasterizer; Mitsuba's first-frame cost; the ground truth; every method's frames
    (:class:`_Frames`, timed); costs at equal error; where full PRT differs; figures, tables, metrics.

    Args:
        model: a :class:`~momoprt_torch.MorphableModel`.
        output_dir: where ``pathtracer.csv/.md/.json/.png``, ``metrics.json`` and the images go.
        light: ``(K, 3)`` SH light in model space (default
            :func:`~momoprt_torch.rendering.mitsuba.lobe_light`,
            non-negative and exactly band-limited, so both renderers see the same light).
        light_name: its label.
        negative: ``"error"``, ``"clamp"`` or ``"allow"`` for a light with negative radiance (see
            :func:`~momoprt_torch.rendering.mitsuba.mitsuba_scene`); with ``"clamp"`` the SH renderers use the
            SH projection of the clamped map (:func:`~momoprt_torch.rendering.mitsuba.clamped_light`).
        face: :func:`face_coefficients` options (``seed``, ``sigma``, ``num_shape``, ``num_expression``,
            ``color_sigma``).
        width: square image size.
        camera: :func:`~momoprt_torch.rendering.face_camera` options (target: the face's bounding-box centre).
        regions: baked / regressed vertices; the error is measured over the pixels of their triangles.
        checkpoint: a MoMo-PRT checkpoint; None trains a small one in-process (cached training set) with
            ``train`` (options of :func:`momoprt_torch.experiments.training.ensure_transfer`).
        cache_dir: training-set cache.
        full_prt: :class:`FullPRTSweepSettings` (or a mapping of its fields).
        mitsuba: :class:`MitsubaSettings`.
        timing: :class:`FrameTimingSettings` (``clock="cpu"``: CPU time of this process, all its threads,
            which on a shared machine is what the frame costs on an idle core).
        progress: progress bars.

    Returns:
        Flat headline metrics (also written to ``metrics.json``); per-method rows are in ``pathtracer.json``.

    Raises:
        MitsubaUnavailableError: Mitsuba or LLVM is missing (Mitsuba is an optional dependency).
    """
    mcfg = coerce_settings(MitsubaSettings, mitsuba, "mitsuba")
    pcfg = coerce_settings(FullPRTSweepSettings, full_prt, "full_prt")
    tcfg = coerce_settings(FrameTimingSettings, timing, "timing")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "images").mkdir(exist_ok=True)
    spps = sorted({int(s) for s in mcfg.spp})
    t_all = time.perf_counter()
    mb.import_mitsuba(str(mcfg.variant), threads=mcfg.threads)

    coeffs, verts, albedo, normals, cam = _face_and_camera(model, face, width, camera)
    faces = model.faces
    light = (mb.lobe_light(bands=3, dtype=torch.float64) if light is None else light).to(torch.float64)
    bands = math.isqrt(light.shape[0])
    neg = mb.negative_radiance(light)
    light_sh = mb.clamped_light(light) if negative == "clamp" and neg["fraction"] > 0 else light
    vmask = torch.zeros(model.num_vertices, dtype=torch.bool)
    vmask[model.region_indices(None if regions is None else list(regions)).cpu()] = True
    inside = vmask[faces].all(1)  # triangles of the region

    reg, reg_info = ensure_transfer(model, checkpoint, out, cache_dir, train, progress=progress)
    reg = reg.to(dtype=_DTYPE)

    t0 = time.perf_counter()
    scene = path_traced_scene(verts, faces, albedo, cam, light, backend="mitsuba", normals=normals,
                              envmap_size=tuple(int(s) for s in mcfg.envmap_size), negative=negative,
                              emitter_samples=int(mcfg.emitter_samples), bsdf_samples=int(mcfg.bsdf_samples))
    scene_build_s = time.perf_counter() - t0
    frames = _Frames(model, coeffs, albedo, cam, light_sh.to(_DTYPE), bands, vmask, reg, scene, mcfg, pcfg)

    mask_agreement, tri, region_px = _region_pixels(verts, faces, albedo, frames.light, cam, normals, scene,
                                                    inside, regions)

    first_frame_s, second_frame_s, jit = _mitsuba_startup(scene, frames, mcfg, tcfg)

    bar = tqdm(total=2 + len(spps) + len(pcfg.kinds) * len(pcfg.ray_counts) + 2, desc="pathtracer",
               disable=not progress)
    gt, noise, reference_s = _ground_truth(scene, mcfg, frames.ms_kwargs, region_px, bar)
    errors = _Errors(gt, noise, region_px)
    rows, images, full_images = _time_methods(frames, errors, spps, pcfg, tcfg, out, bar)
    bar.close()
    best_full = _write_images(out / "images", images, full_images, gt)

    equal, equal_full = _equal_error_costs(rows, pcfg.kinds)
    interp, interp_top = {}, {}
    if best_full is not None and frames.bakes.get(best_full) is not None:
        interp, interp_top = _full_prt_against_ground_truth(model, frames.bakes[best_full],
                                                            full_images[best_full], errors, tri)
    vs_full = _against_full_prt(reg.kind, images, full_images, best_full, region_px)

    _figures(out, images, full_images, best_full, errors, spps)
    clock = str(tcfg.clock)
    title = (f"{model.name}, {width}x{width}, light {light_name}, mitsuba {_machine().get('mitsuba', '?')} "
             f"({mcfg.threads} thread{'s' if mcfg.threads != 1 else ''}), torch 1 thread")
    plot_time_vs_error(rows, out / "pathtracer.png", title, equal, clock=clock)

    _write_csv(out / "pathtracer.csv", rows)
    momo = next(r for r in rows if r["method"] == "momo_prt")
    metrics = _headline_metrics(model, width, light_name, negative, neg, mcfg, region_px, rows, {
        "reference_seconds": reference_s, "reference_noise": noise, "mask_agreement": mask_agreement,
        "scene_build_s": scene_build_s, "mitsuba_first_frame_s": first_frame_s,
        "mitsuba_second_frame_s": second_frame_s}, jit, reg, reg_info, equal, vs_full)
    metrics.update(_row_metrics(rows, equal_full, interp_top, interp))
    metrics["total_seconds"] = time.perf_counter() - t_all
    metrics = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in metrics.items()}
    _write_results(out, metrics, {
        "metrics": metrics, "rows": rows, "equal_error": equal, "equal_error_full_prt": equal_full,
        "full_prt_vs_gt": interp, "momo_prt": {k: v for k, v in reg_info.items() if k != "report"},
        "light": light.tolist(), "light_sh_ours": light_sh.tolist(), "negative_radiance": neg,
        "settings": {"mitsuba": asdict(mcfg), "full_prt": asdict(pcfg), "timing": asdict(tcfg),
                     "face": dict(face or {}), "camera": dict(camera or {}),
                     "regions": list(regions) if regions else None},
        "machine": _machine()})
    log.info("MoMo-PRT %.3f %% in %.1f ms; Mitsuba needs %.0f spp (%s) = %.2f s for that: %.0fx",
             100 * momo["error_true"], 1e3 * momo["time_s"], equal["spp"], equal["how"], equal["time_s"],
             equal["speedup"])
    return metrics


def _region_pixels(verts, faces, albedo, light, cam, normals, scene, inside: torch.Tensor, regions):
    """Our rasterizer's mask against Mitsuba's primary hits (the camera cross-check): the fraction of
    agreeing pixels, our ``(H, W)`` triangle ids and the region's pixels both renderers see."""
    with torch.no_grad():
        base = render(verts, faces, albedo, light, cam, normals=normals)
    mi_mask = scene.coverage()
    agreement = float((base.mask[0] == mi_mask).float().mean())
    tri = base.fragments.triangle_id[0]
    region_px = (tri >= 0) & inside[tri.clamp_min(0)] & mi_mask
    if not bool(region_px.any()):
        raise ValueError(f"regions {regions}: no pixel of the region is visible from the camera")
    return agreement, tri, region_px


def _write_results(out: Path, metrics: dict, details: dict) -> None:
    (out / "pathtracer.json").write_text(json.dumps(details, indent=1, default=_json_default))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=_json_default))
    (out / "pathtracer.md").write_text(_markdown(details))


def _first_frame(scene, vertices, normals, seed: int, ms_kwargs: dict):
    scene.update(vertices, normals)
    return scene.render(1, seed=seed, **ms_kwargs)


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, torch.Tensor):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    return str(x)


def _heatmaps(path: Path, diffs: dict[str, torch.Tensor], mask: torch.Tensor) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vmax = max(float(d[mask].max()) for d in diffs.values()) if bool(mask.any()) else 1.0
    fig, axes = plt.subplots(1, len(diffs), figsize=(3.6 * len(diffs), 3.5), squeeze=False)
    for ax, (name, d) in zip(axes[0], diffs.items()):
        im = ax.imshow(np.where(mask.numpy(), d.numpy(), np.nan), cmap="inferno", vmin=0,
                       vmax=max(vmax, 1e-6))
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    fig.colorbar(im, ax=axes[0].tolist(), fraction=0.03, pad=0.02, label="|RGB difference| (linear)")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _fmt_t(s: float) -> str:
    if s is None or not math.isfinite(s):
        return "-"
    return f"{1e3 * s:.1f} ms" if s < 1 else f"{s:.2f} s"


def _markdown(d: dict) -> str:
    m, rows, eq = d["metrics"], d["rows"], d["equal_error"]
    lines = [
        f"# Time per frame against error: {m['model']}, {m['width']}x{m['width']}, light `{m['light']}`",
        "",
        (f"Ground truth: Mitsuba {m['mitsuba_version']} `direct` integrator at {m['reference_spp']} spp "
         f"({m['reference_seconds']:.1f} s), its own noise {100 * m['reference_noise']:.3f} % "
         "(measured from two "
         f"independent halves) taken out of every error. Error: RMS over {m['region_pixels']} "
         "face-region pixels "
         f"and RGB, % of white. Mask agreement rasterizer / Mitsuba: {100 * m['mask_agreement']:.2f} %. "
         f"Mitsuba: {m['mitsuba_threads']} thread(s), pixel sampling `{m['pixel_sampling']}`, scene build "
         f"{_fmt_t(m['scene_build_s'])}; first frame (1 spp) {_fmt_t(m['mitsuba_first_frame_s'])} against "
         f"{_fmt_t(m['mitsuba_second_frame_s'])} for the next: {m['mitsuba_kernels_compiled']} "
         "kernel(s) compiled "
         f"by LLVM in {_fmt_t(m['mitsuba_jit_compile_s'])} wall (+ {_fmt_t(m['mitsuba_jit_codegen_s'])} IR "
         f"generation), {m['mitsuba_kernels_cached']} loaded from Dr.Jit's kernel cache; this one-off "
         "cost is not "
         "in the times below."),
        "",
        (f"Times: median {d['settings']['timing']['clock']} time per frame (a new shape each frame: "
         "model, then "
         "render; Mitsuba: mesh upload + BVH rebuild + render; full PRT: bake + render)."),
        "",
        ("| method | samples (spp / rays) | time per frame | error (% of white, GT noise removed) | error vs "
        "GT as measured | mean bias |"), "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['method']} | {r['samples']} | {_fmt_t(r['time_s'])} | "
                     f"{100 * r['error_true']:.3f} | "
                     f"{100 * r['error']:.3f} | {100 * r['bias']:+.3f} |")
    lines += [
        "",
        "## Cost at equal error",
        "",
        (f"MoMo-PRT: {100 * eq['error']:.3f} % in {_fmt_t(m['time_momo_prt_s'])} per frame. Mitsuba "
         "reaches that "
         f"error at about **{eq['spp']:.0f} spp ({eq['how']})**, i.e. **{_fmt_t(eq['time_s'])}** per frame: "
         f"**{eq['speedup']:.0f}x** the time of MoMo-PRT."),
    ]
    if m.get("momo_prt_vs_full_prt") is not None:
        lines.append(
            f"MoMo-PRT against full PRT itself ({m['full_prt_reference']}): "
            f"{100 * m['momo_prt_vs_full_prt']:.3f} % (local: {100 * m['local_vs_full_prt']:.3f} %)."
        )
    for kind, e in d["equal_error_full_prt"].items():
        if e["how"] == "below_first":
            rays = f"<= {e['rays']:.0f} rays (the fewest measured already does better)"
        else:
            rays = f"{e['rays']:.0f} rays ({e['how']})" if math.isfinite(e["rays"]) else f"never ({e['how']})"
        lines.append(f"Full PRT ({kind}) at that error: {rays}, {_fmt_t(e['time_s'])} per frame.")
    if d["full_prt_vs_gt"]:
        lines += ["", "## Full PRT against the path tracer", "",
                  ("Full PRT (vector) at many rays and Mitsuba compute the same integral; they differ only "
                   "where the "
                   "per-vertex transfer, interpolated across a triangle, misses how visibility changes "
                   "inside it. "
                   "Split by triangles whose vertices' ambient occlusion differs by < 0.05 (smooth) or "
                   "more (crease):"),
                  "", "| pixels | share | error (% of white) | mean bias |", "|---|---|---|---|"]
        for label, x in d["full_prt_vs_gt"].items():
            lines.append(f"| {label} | {100 * x['fraction']:.1f} % | {100 * x['error_true']:.3f} | "
                         f"{100 * x['bias']:+.3f} |")
        if m.get("full_prt_vs_gt_top1pct_share") is not None:
            lines += ["",
                      (f"The worst 1 % of the pixels hold {100 * m['full_prt_vs_gt_top1pct_share']:.0f} % of "
                       "the squared "
                           "difference; without them it is "
                           f"{100 * m['full_prt_vs_gt_without_top1pct']:.3f} %.")]
    lines += ["", f"Machine: {d['machine']}", ""]
    return "\n".join(lines)
