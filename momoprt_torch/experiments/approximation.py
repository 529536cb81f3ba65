"""Approximation quality of MoMo-PRT against full PRT, as the paper's Fig. 3.

Held-out shapes at increasing distance from the mean are shaded three ways under each light: with the
full PRT bake of that exact shape (the reference), with MoMo-PRT (the regression) and with the local,
unshadowed model. The error is the RMS over vertices and RGB channels of the outgoing radiance difference,
relative to white (radiance 1), as the paper scales image errors to the maximal possible value.

Held-out shapes come in two settings (:func:`evaluation_shapes`), each with its notion of distance ``d``:

* ``"faces"``, faces as they occur (:func:`momoprt_torch.morphable.faces_as_they_occur` with
  ``sigma = d``): *every* identity coefficient ``N(0, d^2)`` and, for blendshape models, 1-4 active
  blendshapes with weights ``d * U(0, 0.6)`` (clipped to the range); ``d = 1`` is a typical face,
  "within 2 sigma" means ``d <= 2``. This is what a regression meets in use: components it is not driven
  by vary too.
* ``"paper"``, the paper's Fig. 3: only the driving coefficients vary, on a random direction scaled so that
  their per-coefficient RMS is ``d`` (``d = 2`` reaches the corners of the training hypercube at +/-2
  sigma), the others stay at the mean (``other_sigma`` gives them a spread). For blendshape expression
  models (weights in [0, 1]) the driving expression weights are ``clip(|c| / 2, 0, 1)``, so ``d = 2``
  reaches weight 1. This isolates the regression's own error.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from ..checks import check_number
from ..morphable import MorphableModel, faces_as_they_occur
from ..plotting import save_figure
from ..prt import BakePool, bake_transfer
from ..prt.bake import resolve_workers
from ..radiance import lambertian_radiance, transfer_irradiance
from ..rendering import face_camera, render
from ..sh import ambient_light, irradiance

log = logging.getLogger(__name__)

__all__ = [
    "EVALUATION_SETTINGS",
    "EvaluationShapes",
    "cached_reference_transfers",
    "check_distances",
    "evaluate_approximation",
    "evaluation_shapes",
    "mean_within",
    "plot_error_vs_distance",
    "radiance_error",
    "reference_transfers",
    "summarise_by_distance",
]

#: The held-out settings of :func:`evaluation_shapes` (see the module docstring).
EVALUATION_SETTINGS = ("faces", "paper")


@dataclass
class EvaluationShapes:
    """Held-out shapes: ``distance (N,)``, ``shape (N, Ks)``, ``expression (N, Ke)`` coefficients."""

    distance: torch.Tensor
    shape: torch.Tensor
    expression: torch.Tensor


def check_distances(distances: Sequence[float], per_distance: int, name: str = "evaluation") -> list[float]:
    """The evaluation distances as a non-empty list of finite numbers >= 0, and ``per_distance >= 1``."""
    if isinstance(distances, (str, bytes)) or not hasattr(distances, "__len__") or len(distances) == 0:
        raise ValueError(f"{name}.distances: expected a non-empty list of distances (e.g. [0.5, 1, 2]), "
                         f"got {distances!r}")
    out = [check_number(d, f"{name}.distances[{i}]", minimum=0) for i, d in enumerate(distances)]
    check_number(per_distance, f"{name}.per_distance", minimum=1, integer=True)
    return out


def evaluation_shapes(
    model: MorphableModel,
    parameters: Sequence[tuple[str, int]],
    distances: Sequence[float] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0),
    per_distance: int = 10,
    seed: int = 12345,
    other_sigma: float = 0.0,
    setting: str = "paper",
    faces: dict | None = None,
) -> EvaluationShapes:
    """Random held-out shapes at each distance (see the module docstring for the two settings).

    Args:
        model: the morphable model.
        parameters: the driving coefficients as ``("shape", i)`` / ``("expression", i)`` pairs (used by the
            ``"paper"`` setting only).
        distances: ``"paper"``: per-coefficient RMS of the driving coefficients; ``"faces"``: the faces'
            ``sigma``.
        per_distance: shapes per distance.
        seed: seeds the shapes (use one the training set did not use).
        other_sigma: ``"paper"`` only: standard deviation of the coefficients that do not drive the
            regression (0: they stay at the mean, which isolates the regression's own error).
        setting: ``"faces"`` (faces as they occur, every component varies) or ``"paper"``.
        faces: ``"faces"`` only: options of :func:`~momoprt_torch.morphable.faces_as_they_occur`
            (``num_active``, ``max_weight``, ``frequent``, ...).

    Raises:
        ValueError: an unknown setting, no distances, or ``per_distance < 1``.
    """
    if setting not in EVALUATION_SETTINGS:
        raise ValueError(f"setting: expected one of {EVALUATION_SETTINGS}, got {setting!r}")
    distances = check_distances(distances, per_distance)
    if setting == "faces":
        return _face_shapes(model, distances, int(per_distance), int(seed), dict(faces or {}))
    g = torch.Generator().manual_seed(int(seed))
    p = len(parameters)
    n = len(distances) * per_distance
    u = torch.randn(n, p, generator=g, dtype=torch.float64)
    u = u / u.norm(dim=1, keepdim=True) * math.sqrt(p)
    dist = torch.tensor([d for d in distances for _ in range(per_distance)], dtype=torch.float64)
    theta = u * dist[:, None]
    shape = other_sigma * torch.randn(n, model.num_shape, generator=g, dtype=torch.float64)
    expr = other_sigma * torch.randn(n, model.num_expression, generator=g, dtype=torch.float64)
    for j, (part, i) in enumerate(parameters):
        (shape if part == "shape" else expr)[:, i] = theta[:, j]
    if model.expression_range is not None:
        lo, hi = model.expression_range
        expr = (expr.abs() / 2).clamp(lo, hi)
    return EvaluationShapes(dist.float(), shape.to(model.dtype), expr.to(model.dtype))


def _face_shapes(model: MorphableModel, distances: Sequence[float], per_distance: int, seed: int,
                 options: dict) -> EvaluationShapes:
    dist = torch.tensor([float(d) for d in distances for _ in range(per_distance)], dtype=torch.float64)
    drawn = faces_as_they_occur(model, dist.numel(), sigma=dist, seed=seed, **options)
    return EvaluationShapes(dist.float(), drawn["shape"], drawn["expression"])


def radiance_error(pred: torch.Tensor, ref: torch.Tensor, white: float = 1.0) -> torch.Tensor:
    """RMS over vertices and channels of ``pred - ref`` ``(..., V, 3)``, relative to ``white``: ``(...)``."""
    return ((pred - ref) ** 2).mean(dim=(-1, -2)).sqrt() / white


@dataclass
class ApproximationResult:
    """Per-shape errors ``errors[(model_name, light_name)] (N,)`` with timings."""

    shapes: EvaluationShapes
    errors: dict[tuple[str, str], torch.Tensor] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    def rows(self) -> list[dict]:
        out = []
        for (m, light), err in self.errors.items():
            for i in range(err.numel()):
                out.append({"model": m, "light": light, "distance": float(self.shapes.distance[i]),
                            "error": float(err[i])})
        return out


def reference_transfers(
    model: MorphableModel,
    shapes: EvaluationShapes,
    bands: int,
    kind: str,
    vertex_index: torch.Tensor,
    bake_options: dict,
    progress: bool = True,
) -> tuple[list[torch.Tensor], float]:
    """Full PRT bakes of every held-out shape at ``vertex_index``: list of ``(V', D...)`` float64 tensors,
    and the median seconds per bake. Computed once and shared by every model compared against them."""
    idx = vertex_index.long().cpu()
    mask = torch.zeros(model.num_vertices, dtype=torch.bool)
    mask[idx] = True
    options = dict(bake_options)
    workers = resolve_workers(options.pop("workers", 1))
    pool = BakePool(workers) if workers > 1 else None  # one pool for every bake, not one per shape
    out, secs = [], []
    try:
        for i in tqdm(range(shapes.distance.numel()), desc="reference bakes (full PRT)",
                      disable=not progress):
            with torch.no_grad():
                verts = model(shapes.shape[i : i + 1], shapes.expression[i : i + 1])[0].cpu()
                normals = model.vertex_normals(verts)
            t0 = time.perf_counter()
            baked = bake_transfer(verts, model.faces.cpu(), normals=normals, bands=bands, kind=kind,
                                  vertex_mask=mask, progress=False, pool=pool, **options)
            secs.append(time.perf_counter() - t0)
            t = baked.transfer
            if t.shape[0] == model.num_vertices and idx.numel() != model.num_vertices:
                t = t[idx]
            out.append(t.double())
    finally:
        if pool is not None:
            pool.close()
    secs.sort()
    return out, secs[len(secs) // 2] if secs else 0.0


def evaluate_approximation(
    model: MorphableModel,
    regression,
    shapes: EvaluationShapes,
    lights: dict[str, torch.Tensor],
    references: list[torch.Tensor],
    albedo: torch.Tensor | None = None,
    image_size: int = 0,
) -> ApproximationResult:
    """Errors of MoMo-PRT and of the local model against full PRT, per held-out shape and light.

    Args:
        model: the morphable model.
        regression: a :class:`~momoprt_torch.transfer.TransferRegression`; its ``vertex_index`` must be the
            vertices the references were baked at.
        shapes: from :func:`evaluation_shapes`.
        lights: name -> SH light ``(K, 3)``.
        references: from :func:`reference_transfers` (same shapes, bands and kind as the regression).
        albedo: ``(V, 3)`` linear albedo of the whole model (default: its mean albedo).
        image_size: also render every shape from a frontal camera at this resolution (0: off) and
            report the RMS pixel error over the pixels of the baked region, as the paper measures
            rendered images (keys ``"<model>_image"``); per-vertex errors weigh hidden vertices (inside the
            mouth, behind the eyeballs) as much as visible ones, images only what a camera sees.

    Returns:
        Per-shape errors and the median time per shape of the MoMo-PRT transfer and of local shading.
    """
    kind = regression.kind
    idx = regression.vertex_index.long().cpu()
    alb_full = (model.albedo_mean if albedo is None else albedo).detach().cpu()
    alb = alb_full[idx].double()
    result = ApproximationResult(shapes)
    per: dict[tuple[str, str], list[float]] = {}
    t_momo, t_local = [], []
    n = shapes.distance.numel()
    if len(references) != n:
        raise ValueError(f"references: expected {n} reference transfers (one per shape), got "
                         f"{len(references)}")
    for i in range(n):
        with torch.no_grad():
            verts = model(shapes.shape[i : i + 1], shapes.expression[i : i + 1])[0].cpu()
            n_sel = model.vertex_normals(verts)[idx].double()
            t0 = time.perf_counter()
            theta = regression.theta_from_coefficients(shapes.shape[i : i + 1], shapes.expression[i : i + 1])
            momo_t = regression(theta)[0]
            t_momo.append(time.perf_counter() - t0)
        momo_t = momo_t.double()
        ref_t = references[i]
        for lname, light in lights.items():
            l64 = light.double().cpu()
            ref = lambertian_radiance(alb, transfer_irradiance(ref_t, l64, kind, normals=n_sel))
            momo = lambertian_radiance(alb, transfer_irradiance(momo_t, l64, kind, normals=n_sel))
            t0 = time.perf_counter()
            local = lambertian_radiance(alb, irradiance(n_sel, l64))
            t_local.append(time.perf_counter() - t0)
            per.setdefault(("momo_prt", lname), []).append(float(radiance_error(momo, ref)))
            per.setdefault(("local", lname), []).append(float(radiance_error(local, ref)))
    if image_size:
        _image_errors(model, regression, shapes, lights, references, alb_full, idx, image_size, per)
    result.errors = {k: torch.tensor(v) for k, v in per.items()}
    med = lambda xs: sorted(xs)[len(xs) // 2] if xs else 0.0
    result.seconds = {"momo_prt_transfer": med(t_momo), "local_shading": med(t_local)}
    return result


def _image_errors(model, regression, shapes, lights, references, albedo, idx, size, per) -> None:
    """Frontal renders (per-pixel shading) of every shape: full PRT, MoMo-PRT and local; RMS over the pixels
    whose triangle lies in the baked region (elsewhere all three shade alike)."""
    faces = model.faces.cpu()
    cam = face_camera(size, distance=600.0, field_of_view_mm=260.0, dtype=torch.float32)
    inside = torch.zeros(model.num_vertices, 3)
    inside[idx] = 1.0
    alb = albedo[None].float()
    for i in range(shapes.distance.numel()):
        with torch.no_grad():
            verts = model(shapes.shape[i : i + 1], shapes.expression[i : i + 1]).cpu().float()
            theta = regression.theta_from_coefficients(shapes.shape[i : i + 1], shapes.expression[i : i + 1])
            momo_t = regression(theta).float()
            region = (
                render(verts, faces, inside[None], ambient_light(regression.bands), cam).image[0, ..., 0]
                > 0.999
            )
            if not bool(region.any()):
                continue
            for lname, light in lights.items():
                lf = light.float()
                ref = render(verts, faces, alb, lf, cam, shading="full_prt",
                             transfer=references[i][None].float(), transfer_vertices=idx).image[0][region]
                momo = render(verts, faces, alb, lf, cam, shading="momo_prt", transfer=momo_t,
                              transfer_vertices=idx).image[0][region]
                local = render(verts, faces, alb, lf, cam, shading="local").image[0][region]
                per.setdefault(("momo_prt_image", lname), []).append(float(((momo - ref) ** 2).mean().sqrt()))
                per.setdefault(("local_image", lname), []).append(float(((local - ref) ** 2).mean().sqrt()))


def regression_dtype(regression) -> torch.dtype:
    return next(iter(regression.state_dict().values())).dtype


def summarise_by_distance(result: ApproximationResult) -> dict[str, dict[str, list[float]]]:
    """``{"momo_prt/side": {"distance": [...], "mean": [...], "max": [...]}, ...}``."""
    dist = result.shapes.distance
    levels = sorted(set(dist.tolist()))
    out = {}
    for (m, light), err in result.errors.items():
        means = [float(err[dist == d].mean()) for d in levels]
        maxes = [float(err[dist == d].max()) for d in levels]
        out[f"{m}/{light}"] = {"distance": levels, "mean": means, "max": maxes}
    return out


def mean_within(summary: dict[str, dict[str, list[float]]], limit: float = 2.0) -> dict[str, float]:
    """Per key of :func:`summarise_by_distance`: the mean over distances ``<= limit`` of the per-distance
    means
    (``nan`` when no distance is that close)."""
    out = {}
    for key, s in summary.items():
        vals = [m for d, m in zip(s["distance"], s["mean"]) if d <= limit + 1e-9]
        out[key] = sum(vals) / len(vals) if vals else float("nan")
    return out


def plot_error_vs_distance(result: ApproximationResult, path: str | Path, title: str = "",
                           xlabel: str = "distance from the mean (per-coefficient RMS, sigma)") -> Path:
    """Error against distance from the mean, one line per model and light (the paper's Fig. 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = summarise_by_distance(result)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    names = {"momo_prt": "MoMo-PRT", "local": "local", "momo_prt_adam": "MoMo-PRT (Adam fit)",
             "momo_prt_image": "MoMo-PRT, image", "local_image": "local, image"}
    for key, s in sorted(summary.items()):
        m, light = key.split("/")
        style = "--" if m.startswith("local") else "-"
        marker = "s" if m.endswith("image") else "o"
        ax.plot(s["distance"], [100 * v for v in s["mean"]], style, marker=marker,
                label=f"{names.get(m, m)} ({light})")
    ax.axvline(2.0, color="grey", lw=0.8, ls=":")
    ax.text(2.02, ax.get_ylim()[1] * 0.95, "2 sigma", fontsize=8, color="grey", va="top")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("RMS radiance error vs full PRT [% of white]")
    ax.set_title(title or "Approximation of full PRT (cf. paper Fig. 3)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path, dpi=120)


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
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")  # one per writer: a cache may be shared
        save_file({**{f"t{i}": r.float().contiguous() for i, r in enumerate(refs)},
                   "seconds": torch.tensor(seconds)}, str(tmp))
        tmp.replace(path)
    return refs, seconds
