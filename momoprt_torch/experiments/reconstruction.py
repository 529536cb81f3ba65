"""The reconstruction experiment of the paper's Table 2 (Sec. 3.3): does self-shadowing help fitting?

``N`` random faces (shape, expression and albedo drawn from the model) are rendered with **full PRT**
(an embree bake of each exact target shape) under the shadowing side light at a known pose. Each is then
fitted twice from the same initialisation (mean coefficients, the true pose): with the **local**
(unshadowed) model and with **MoMo-PRT**. Reported per method (RMS, as in the paper):

* ``shape``: per-vertex 3D distance to the true shape in model space (mm), on the face region;
* ``texture``: per-vertex linear albedo difference on the face region (RGB, white = 1);
* ``illumination``: a unit-albedo sphere rendered under the true and under the estimated light
  (frontal hemisphere, local shading; the comparison of Barron & Malik that the paper uses);
* ``image``: the fitted rendering against the target on the target's face pixels (linear RGB).

A Wilcoxon signed-rank test (:func:`scipy.stats.wilcoxon`) compares MoMo-PRT with local per metric
(two-sided, and one-sided for "MoMo-PRT lower"). ``scripts/reconstruction.py`` is the Hydra entry point;
:func:`run_reconstruction` returns the metrics and writes ``table2.md``, ``per_face.json``,
``metrics.json`` and ``paired_errors.png``.

MoMo-PRT needs a trained checkpoint; without one, :func:`ensure_transfer` trains one in-process with
:func:`~momoprt_torch.experiments.training.run_training` (the baked training set is cached).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import math
import os
import re
import shutil
import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry.conversions import rotation_matrix_to_axis_angle
from tqdm.auto import tqdm

from ..checks import check_number, check_tensor
from ..fitting import FitterOptions, FullPRTOptions, Schedule, default_camera, fit
from ..fitting.landmarks import landmark_face_mask, read_landmarks, write_landmarks_json
from ..io import read_image, write_image
from ..metrics import masked_rms
from ..morphable.albedo import with_smooth_albedo
from ..plotting import save_figure
from ..prt import bake_transfer
from ..rendering import backend_available, face_camera, interpolate, path_traced_scene, render
from ..rendering.mitsuba import lobe_light
from ..sh import ambient_light, irradiance, light_preset
from ..timing import machine_info
from .training import ensure_transfer

__all__ = [
    "METRICS",
    "albedo_error",
    "ensure_transfer",
    "paired_plot",
    "run_reconstruction",
    "shape_error",
    "sphere_image",
    "sphere_light_error",
    "table_markdown",
    "wilcoxon_tests",
]

log = logging.getLogger(__name__)

METRICS = ("shape", "texture", "illumination", "image")


# --------------------------------------------------------------------------------------------- metrics
def shape_error(vertices: torch.Tensor, reference: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """RMS per-vertex distance ``sqrt(mean_i |v_i - r_i|^2)`` over ``mask`` (mm for model vertices).

    Args:
        vertices, reference: ``(V, 3)``.
        mask: ``(V,)`` bool (default all).
    """
    sizes = check_tensor(vertices, ("V", 3), "vertices")
    check_tensor(reference, ("V", 3), "reference", sizes)
    d = (vertices.double() - reference.double()).square().sum(-1)
    if mask is not None:
        d = d[mask.to(d.device).bool()]
    return float(d.mean().sqrt()) if d.numel() else float("nan")


def albedo_error(albedo: torch.Tensor, reference: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """RMS per-channel albedo difference over the masked vertices (linear RGB, white = 1)."""
    sizes = check_tensor(albedo, ("V", 3), "albedo")
    check_tensor(reference, ("V", 3), "reference", sizes)
    d = (albedo.double() - reference.double()).square()
    if mask is not None:
        d = d[mask.to(d.device).bool()]
    return float(d.mean().sqrt()) if d.numel() else float("nan")


def sphere_image(light: torch.Tensor, size: int = 64, albedo: float = 1.0) -> tuple[torch.Tensor,
                                                                                    torch.Tensor]:
    """An orthographic frontal view of a unit-albedo Lambertian sphere under an SH light (local shading).

    The view looks along ``-z`` (model convention: the face looks along ``+z``), image ``y`` down.

    Args:
        light: ``(K, 3)``.
        size: image side.
        albedo: the sphere's grey albedo.

    Returns:
        ``image (size, size, 3)`` linear radiance (zero outside the disc), ``mask (size, size)`` bool.
    """
    check_tensor(light, (None, 3), "light")
    dt = torch.float64
    c = (torch.arange(size, dtype=dt) + 0.5) / size * 2 - 1
    y, x = torch.meshgrid(-c, c, indexing="ij")
    r2 = x * x + y * y
    mask = r2 < 1.0
    n = torch.stack([x, y, torch.sqrt((1 - r2).clamp_min(0))], -1)
    e = irradiance(n[mask], light.to(dt))
    img = torch.zeros(size, size, 3, dtype=dt)
    img[mask] = albedo * e / math.pi
    return img, mask


def sphere_light_error(light: torch.Tensor, reference: torch.Tensor, size: int = 64) -> float:
    """RMS difference of :func:`sphere_image` under two lights (per channel, over the disc)."""
    a, mask = sphere_image(light, size)
    b, _ = sphere_image(reference, size)
    return float((a - b)[mask].square().mean().sqrt())


# --------------------------------------------------------------------------------------------- statistics
def wilcoxon_tests(local: Sequence[float], momo: Sequence[float]) -> dict[str, float]:
    """Wilcoxon signed-rank test of paired errors (MoMo-PRT vs local).

    Returns ``p_two_sided``, ``p_less`` (alternative: MoMo-PRT errors are lower), ``statistic``, the
    mean and median relative change ``(momo - local) / local`` and ``wins`` (faces where MoMo-PRT is
    lower). With fewer than 2 pairs, or all differences zero, the p-values are NaN.
    """
    a = torch.tensor(list(local), dtype=torch.float64)
    b = torch.tensor(list(momo), dtype=torch.float64)
    ok = torch.isfinite(a) & torch.isfinite(b)
    a, b = a[ok], b[ok]
    out = {"n": int(a.numel()), "wins": int((b < a).sum()),
           "mean_local": float(a.mean()) if a.numel() else float("nan"),
           "mean_momo_prt": float(b.mean()) if b.numel() else float("nan"),
           "relative_change_of_means": float((b.mean() - a.mean()) / a.mean())
           if a.numel() and float(a.mean()) != 0 else float("nan"),
           "median_relative_change": float(((b - a) / a).median()) if a.numel() and bool((a != 0).all())
           else float("nan"),
           "p_two_sided": float("nan"), "p_less": float("nan"), "statistic": float("nan")}
    if a.numel() >= 2 and bool((a != b).any()):
        from scipy.stats import wilcoxon  # lazy: scipy.stats takes ~2 s to import, for these tests only

        res = wilcoxon(b.numpy(), a.numpy())
        out["p_two_sided"], out["statistic"] = float(res.pvalue), float(res.statistic)
        out["p_less"] = float(wilcoxon(b.numpy(), a.numpy(), alternative="less").pvalue)
    return out


def table_markdown(rows: list[dict], tests: dict[str, dict], alpha: float = 0.05,
                   paper: Mapping[str, tuple[float, float]] | None = None) -> str:
    """A markdown table like the paper's Table 2 (means over faces, ``*`` = one-sided p < alpha)."""
    paper = dict(paper or {"shape": (2.51, 2.12), "texture": (0.11, 0.11), "illumination": (0.14, 0.14),
                           "image": (0.14, 0.12)})
    units = {"shape": "shape [mm]", "texture": "texture", "illumination": "illumination", "image": "image"}
    lines = [("| metric | local | global (MoMo-PRT) | change | MoMo-PRT lower | p (one-sided) | p "
              "(two-sided) "
              "| paper local | paper global |"),
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m in METRICS:
        t = tests.get(m)
        if t is None:
            continue
        star = "*" if math.isfinite(t["p_less"]) and t["p_less"] < alpha else ""
        fmt = "{:.3f}" if m == "shape" else "{:.4f}"
        pl, pg = paper.get(m, (float("nan"), float("nan")))
        change = t["relative_change_of_means"]
        change = f"{100 * change:+.1f} %" if math.isfinite(change) else "n/a"
        lines.append(f"| {units[m]} | {fmt.format(t['mean_local'])} | "
                     f"{fmt.format(t['mean_momo_prt'])}{star} | "
                     f"{change} | {t['wins']}/{t['n']} | {t['p_less']:.3g} | "
                     f"{t['p_two_sided']:.3g} | {pl} | {pg}{'*' if m in ('shape', 'image') else ''} |")
    return "\n".join(lines) + "\n"


def paired_plot(rows: list[dict], path: str | Path, tests: dict[str, dict] | None = None) -> Path:
    """One panel per metric: each face's local and MoMo-PRT errors joined by a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(3.4 * len(METRICS), 3.6), squeeze=False)
    for ax, m in zip(axes[0], METRICS):
        a = [r["local"][m] for r in rows]
        b = [r["momo_prt"][m] for r in rows]
        for x, y in zip(a, b):
            ax.plot([0, 1], [x, y], color="tab:green" if y < x else "tab:red", alpha=0.6, marker="o", ms=3)
        ax.set_xticks([0, 1], ["local", "MoMo-PRT"])
        ax.set_xlim(-0.3, 1.3)
        title = m + (" [mm]" if m == "shape" else "")
        if tests and m in tests and math.isfinite(tests[m]["p_less"]):
            title += f"\np = {tests[m]['p_less']:.2g} (one-sided)"
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle("Per-face reconstruction errors (green: MoMo-PRT lower)", fontsize=10)
    return save_figure(fig, path)


# --------------------------------------------------------------------------------------------- MoMo-PRT
# --------------------------------------------------------------------------------------------- experiment
def _face_rows(i: int, truth: dict, fits: dict, face_mask_v: torch.Tensor, target_mask: torch.Tensor,
               target: torch.Tensor) -> dict:
    row = {"face": i, "seconds": {}}
    for name, res in fits.items():
        row[name] = {
            "shape": shape_error(res.vertices[0], truth["vertices"], face_mask_v),
            "texture": albedo_error(res.albedo[0], truth["albedo"], face_mask_v),
            "illumination": sphere_light_error(res.light[0], truth["light"]),
            "image": masked_rms(res.image[0], target, target_mask),
        }
        row["seconds"][name] = res.timings["total_s"]
    return row


def run_reconstruction(
    model,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    num_faces: int = 20,
    seed: int = 0,
    sigma: float = 1.0,
    width: int = 128,
    light: str | torch.Tensor = "side",
    target_bake: Mapping[str, Any] | None = None,
    transfer=None,
    checkpoint: str | None = None,
    train: Mapping[str, Any] | None = None,
    schedule=None,
    loss=None,
    fitter: Mapping[str, Any] | None = None,
    use_landmarks: bool = True,
    camera: Mapping[str, Any] | None = None,
    face_regions: Sequence[str] = ("face",),
    alpha: float = 0.05,
    save_images: bool = True,
    progress: bool = True,
) -> dict:
    """Run the Table 2 experiment; write the table, per-face errors, plots; return the metrics.

    Args:
        model: the morphable model.
        output_dir: artefacts (Hydra's run dir).
        cache_dir: cache of baked training sets (for in-process MoMo-PRT training).
        num_faces: random faces (the paper: 20).
        seed: seeds the faces (face ``i`` uses ``seed + i``).
        sigma: standard deviation of the sampled coefficients.
        width: image size (square).
        light: SH light of the targets (a preset name or ``(K, 3)``); default the shadowing side light.
        target_bake: :func:`~momoprt_torch.prt.bake_transfer` options of the target bakes (``kind``,
            ``num_rays``, ``regions``: baked vertices, ``null`` = all).
        transfer: a :class:`~momoprt_torch.TransferRegression` (else ``checkpoint``, else trained).
        checkpoint: path of a MoMo-PRT checkpoint.
        train: in-process training options (see :func:`ensure_transfer`).
        schedule: the fitting schedule (default ``configs/fit/reconstruction``: pose fixed at the truth).
        loss: a :class:`~momoprt_torch.fitting.FitLoss`.
        fitter: further :class:`~momoprt_torch.fitting.Fitter` options (``image_regions``, ``per_pixel``,
            ...).
        use_landmarks: give the fits the exact projected landmarks (a weak anchor in the schedule).
        camera: :func:`~momoprt_torch.fitting.fitter.default_camera` options.
        face_regions: model regions of the shape and texture errors (and of the target's image mask).
        alpha: significance level of the table's stars.
        save_images: write target / fit images of every face.
        progress: progress bars.

    Returns:
        The metrics dict (``tests`` per metric, ``means``, ``goals``, ``per_face``, timings).
    """
    t_start = time.perf_counter()
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    dt = model.dtype
    light_t = light_preset(light, dtype=dt) if isinstance(light, str) else light.to(dt)
    target_bake = {"kind": "matrix", "num_rays": 1024, "regions": None, "workers": 1,
                   **dict(target_bake or {})}
    if transfer is None:
        transfer, transfer_info = ensure_transfer(model, checkpoint, output_dir, cache_dir, train, progress)
    else:
        transfer_info = {"checkpoint": None, "trained": False, "given": True}
    schedule = Schedule.coerce(schedule)
    fitter = _with_image_regions(fitter, face_regions)
    cam = default_camera(model, width, **dict(camera or {}))
    face_v = model.region_mask(list(face_regions))
    region_w = face_v.to(dt).reshape(-1, 1)
    rows: list[dict] = []
    pose = {"axis_angle": torch.zeros(3, dtype=dt), "translation": torch.zeros(3, dtype=dt)}

    bake_s = []
    for i in tqdm(range(num_faces), desc="reconstruction: faces", disable=not progress):
        c, truth, target, face_px, lms, seconds = _same_renderer_target(
            model, int(seed) + i, 1000 + i, float(sigma), light_t, cam, target_bake, region_w,
            bool(fitter.get("per_pixel", True)))
        bake_s.append(seconds)
        fits = {}
        for name in ("local", "momo_prt"):
            fits[name] = fit(target, model, cam, lms if use_landmarks else None, shading=name,
                             transfer=transfer if name == "momo_prt" else None, schedule=schedule, loss=loss,
                             init=pose, init_pose="none", progress=False, **fitter)
        row = _face_rows(i, truth, fits, face_v, face_px, target[0])
        row["coefficients"] = {k: v[0].tolist() for k, v in c.items()}
        row["iterations"] = {k: r.timings["iterations"] for k, r in fits.items()}
        rows.append(row)
        log.info("face %d: shape %.3f -> %.3f mm, image %.4f -> %.4f", i, row["local"]["shape"],
                 row["momo_prt"]["shape"], row["local"]["image"], row["momo_prt"]["image"])
        if save_images:
            folder = output_dir / "faces"
            write_image(folder / f"face{i:02d}_target.png", target[0])
            for name, r in fits.items():
                write_image(folder / f"face{i:02d}_{name}.png", r.image[0])

    tests = {m: wilcoxon_tests([r["local"][m] for r in rows],
                               [r["momo_prt"][m] for r in rows]) for m in METRICS}
    goals = _same_renderer_goals(tests, alpha)
    table = table_markdown(rows, tests, alpha)
    plot = paired_plot(rows, output_dir / "paired_errors.png", tests)
    metrics = {
        "protocol": "same_renderer",
        "model": model.summary(),
        "num_faces": num_faces,
        "width": width,
        "light": light if isinstance(light, str) else "custom",
        "target_bake": target_bake,
        "transfer": {**transfer_info, "coefficients": getattr(transfer, "coefficient_names", None),
                     "kind": getattr(transfer, "kind", None)},
        "schedule": [s.name for s in schedule.stages],
        "fitter": fitter,
        "use_landmarks": use_landmarks,
        "tests": tests,
        "means": {m: {"local": tests[m]["mean_local"],
                      "momo_prt": tests[m]["mean_momo_prt"]} for m in METRICS},
        "goals": goals,
        "table": table,
        "plot": str(plot),
        "timings": {"total_s": time.perf_counter() - t_start,
                    "mean_target_bake_s": float(sum(bake_s) / max(len(bake_s), 1)),
                    "mean_fit_s": {n: float(sum(r["seconds"][n] for r in rows) / max(len(rows), 1))
                                   for n in ("local", "momo_prt")}},
    }
    (output_dir / "per_face.json").write_text(json.dumps(rows, indent=1))
    (output_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str))
    title = (f"# Table 2 reproduction, same-renderer protocol: {model.name}, {num_faces} faces, {width} px, "
             f"{metrics['light']} light")
    report = [title, "",
              ("Means over faces of RMS errors; `*`: MoMo-PRT significantly lower (Wilcoxon signed-rank, "
               f"one-sided p < {alpha})."), "", table, "", f"Goals: {goals}", "",
              f"MoMo-PRT: {metrics['transfer']}", "", "![paired errors](paired_errors.png)", ""]
    (output_dir / "table2.md").write_text("\n".join(report))
    return metrics


def _same_renderer_target(model, seed: int, bake_seed: int, sigma: float, light, cam, target_bake, region_w,
                          per_pixel: bool):
    """One same-renderer target: a model sample rendered with full PRT (a ray-traced bake of its exact
    shape) at the known pose, its face pixels and exact landmarks (NaN where the model has none).

    Returns ``(coefficients, truth, image, face_pixels, landmarks, bake_seconds)``."""
    c = model.sample(torch.Generator().manual_seed(seed), batch=1, sigma=sigma)
    verts = model(c["shape"], c["expression"])
    albedo = model.albedo(c["color"])
    regions = target_bake.get("regions")
    mask = model.region_mask(list(regions)).cpu() if regions else None
    t0 = time.perf_counter()
    baked = bake_transfer(verts[0].detach().cpu(), model.faces.cpu(), bands=math.isqrt(light.shape[0]),
                          kind=target_bake["kind"], num_rays=int(target_bake["num_rays"]), vertex_mask=mask,
                          workers=int(target_bake.get("workers", 1)), seed=bake_seed, progress=False,
                          return_ao=False)
    seconds = time.perf_counter() - t0
    out = render(verts, model.faces, albedo, light, cam, shading="full_prt",
                 transfer=baked.transfer.to(model.dtype), transfer_vertices=baked.vertex_index,
                 per_pixel=per_pixel)
    face_px = (interpolate(region_w, out.fragments)[0, ..., 0] > 0.5) & out.mask[0]
    lms = cam.project_points(verts[:, model.landmarks.clamp_min(0)])[0]
    lms = torch.where((model.landmarks >= 0)[:, None], lms, torch.full_like(lms, float("nan")))
    truth = {"vertices": verts[0].detach(), "albedo": albedo[0].detach(), "light": light}
    return c, truth, out.image, face_px, lms, seconds


def _same_renderer_goals(tests: Mapping[str, Any], alpha: float) -> dict:
    shape_t, image_t = tests["shape"], tests["image"]
    return {
        "shape_significant": bool(math.isfinite(shape_t["p_less"]) and shape_t["p_less"] < alpha),
        "image_significant": bool(math.isfinite(image_t["p_less"]) and image_t["p_less"] < alpha),
        "shape_at_least_15_percent_lower": bool(shape_t["relative_change_of_means"] <= -0.15),
    }


# ============================================================================================================
# The independent benchmark: path-traced (Mitsuba 3) targets, estimated pose, noisy landmarks (issue #11).
# ============================================================================================================
TARGET_FILES = ("image.exr", "landmarks.json", "truth.json", "face_mask.png")
SPLITS = ("validation", "test")
FIT_METHODS = ("local", "momo_prt", "full_prt")
BASELINES = ("mean_shape", "landmarks")
BENCHMARK_METRICS = ("shape", "shape_similarity", "image", "light", "seconds", "cpu_seconds")
# Albedos of the non-skin parts of a target (linear RGB); unknown regions keep the skin albedo.
PART_ALBEDO = {
    "sclera_left": (0.70, 0.66, 0.62), "sclera_right": (0.70, 0.66, 0.62),
    "iris_left": (0.10, 0.06, 0.04), "iris_right": (0.10, 0.06, 0.04),
    "teeth": (0.70, 0.62, 0.50), "gums_and_tongue": (0.45, 0.12, 0.10), "mouth_socket": (0.35, 0.09, 0.08),
}


class TargetError(ValueError):
    """A cached target folder is incomplete or inconsistent (the message names the file)."""


@dataclass
class TargetSettings:
    """How the benchmark's targets are drawn and rendered (every field enters the target cache key).

    Attributes:
        width: square image size (pixels).
        spp: Mitsuba samples per pixel (two independent halves, so the noise is measured per target).
        max_noise: the rendering noise (per-channel RMS on face pixels, white = 1) every target must stay
            below.
        max_spp: while the noise is not below ``max_noise``, the samples are doubled up to this many
            (``None``: ``spp`` only; a target still too noisy is an error).
        identity_sigma: standard deviation of every identity (shape) coefficient.
        blendshapes: ``(min, max)`` number of active blendshapes, weights uniform in ``[0, blendshape_max]``.
        blendshape_max: the largest blendshape weight.
        jaw_open_probability: chance that ``jawOpen`` is one of the active blendshapes.
        smooth_albedo_probability: chance of a smoothly varying skin albedo (else constant).
        albedo_scale: ``(lo, hi)`` brightness factor on the model's skin albedo (times a +-6 % tint per
            channel).
        albedo_variation: ``(lo, hi)`` relative amplitude (std over the face) of the smooth variation.
        albedo_wavelength_mm: ``(lo, hi)`` wavelengths of its random cosine fields.
        hardness: ``(lo, hi)`` exponent ``p`` of the light lobe ``((1 + d.w) / 2)^p`` (log-uniform; 2 =
            the softest lobe that three SH bands hold exactly, 32 = a lobe 17 degrees wide at half maximum).
        ambient: ``(lo, hi)`` ambient radiance, relative to the lobe's facing irradiance / pi.
        intensity: ``(lo, hi)`` of the lobe (a surface facing it shows ``albedo x intensity``).
        above_probability: chance the lobe comes from above (else from the side).
        yaw_degrees, pitch_degrees: head rotation ranges ``+-`` (uniform).
        translation_mm: ``(x, y, z)`` head translation ranges ``+-`` (uniform).
        landmark_noise_px: standard deviation of the Gaussian landmark noise (pixels).
        occlusion_tolerance_mm: a landmark is self-occluded when a surface lies on its camera ray more than
            this before it.
        distance_mm: camera distance to the face centre.
        field_of_view_mm: image side at the face (the frame is centred on the mean face's landmarks).
        envmap_size: ``(height, width)`` of Mitsuba's lat-long map of the light.
    """

    width: int = 128
    spp: int = 4096
    max_noise: float = 0.005
    max_spp: int | None = None
    identity_sigma: float = 1.0
    blendshapes: tuple[int, int] = (1, 4)
    blendshape_max: float = 0.6
    jaw_open_probability: float = 0.35
    smooth_albedo_probability: float = 0.5
    albedo_scale: tuple[float, float] = (0.8, 1.1)
    albedo_variation: tuple[float, float] = (0.05, 0.2)
    albedo_wavelength_mm: tuple[float, float] = (60.0, 200.0)
    hardness: tuple[float, float] = (2.0, 32.0)
    ambient: tuple[float, float] = (0.05, 0.35)
    intensity: tuple[float, float] = (0.7, 1.0)
    above_probability: float = 0.4
    yaw_degrees: float = 20.0
    pitch_degrees: float = 10.0
    translation_mm: tuple[float, float, float] = (5.0, 5.0, 20.0)
    landmark_noise_px: float = 1.0
    occlusion_tolerance_mm: float = 1.5
    distance_mm: float = 600.0
    field_of_view_mm: float = 210.0
    envmap_size: tuple[int, int] = (128, 256)

    def __post_init__(self) -> None:
        for name in ("blendshapes", "albedo_scale", "albedo_variation", "albedo_wavelength_mm", "hardness",
                     "ambient", "intensity", "translation_mm", "envmap_size"):
            setattr(self, name, tuple(getattr(self, name)))
        if int(self.width) < 16:
            raise ValueError(f"width: expected >= 16 pixels, got {self.width}")
        if int(self.spp) < 2:
            raise ValueError(f"spp: expected >= 2 (two independent halves measure the noise), got {self.spp}")
        lo, hi = self.blendshapes
        if not 0 <= lo <= hi:
            raise ValueError(f"blendshapes: expected 0 <= min <= max, got {self.blendshapes}")
        if not 1.0 <= self.hardness[0] <= self.hardness[1]:
            raise ValueError(f"hardness: expected 1 <= lo <= hi, got {self.hardness}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def key(self, model) -> str:
        """Cache key: the model's hash and these settings (fields that are ``None`` are left out, so an
        optional field added later keeps existing caches valid)."""
        settings = {k: v for k, v in self.to_dict().items() if v is not None}
        text = json.dumps({"model": model.model_hash(), "settings": settings}, sort_keys=True)
        return f"{model.model_hash()[:10]}_{hashlib.sha256(text.encode()).hexdigest()[:10]}"


@dataclass
class BenchmarkSettings:
    """What a benchmark run fits and reports.

    Attributes:
        split: ``"validation"`` (every choice of settings) or ``"test"`` (final numbers only).
        splits: per split ``{"seed": first seed, "count": targets}``; target ``i`` uses ``seed + i`` and the
            seed ranges of the splits must not overlap.
        num_targets: fit only the first ``n`` targets of the split (``None``: all).
        shard: ``"k/n"``: only every n-th target from the k-th (0-based), so that n processes share a split
            (each writes its own targets' fits; a final run without ``shard`` into the same run directory
            refits nothing and reports all); ``None``: every target.
        methods: photometric fits, from one landmark fit: ``local``, ``momo_prt``, ``full_prt``.
        full_prt_targets: fit ``full_prt`` only on the first ``n`` targets (``None``: all; it is slow).
        loss_pixels: the target pixels of the image loss (:func:`loss_pixel_mask`).
        fit_width: fit at this resolution (a divisor of the targets' width; the targets are box-filtered down;
            ``None``: the targets' own).
        init: where the photometric fits start: ``"landmarks"`` (the landmark fit, as a user's fit does) or
            ``"truth"`` (the true shape, expression and pose: an oracle diagnostic that shows where the
            objective's minimum lies, apart from the optimiser's path to it).
        truth_bake_rays: rays of a full-PRT bake of each true shape, against which the MoMo-PRT and local
            renderings of the truth are compared (:func:`transfer_error_at_truth`; 0: skipped).
        transfer_rank: fit MoMo-PRT with the regression compressed to this many shared transfer modes
            (:meth:`~momoprt_torch.TransferRegression.compress`; an all-component regression streams its
            whole basis twice per iteration, a rank-``R`` one ``R + 1`` modes); ``None``: as loaded.
        fit_albedo: ``{"degree", "std", "regions"}`` of a smooth albedo basis the fits get
            (:func:`~momoprt_torch.morphable.albedo.with_smooth_albedo`; the targets vary smoothly), or
            ``None``.
        forehead: ``loss_pixels="landmarks"``: how far the mask reaches above the brows (x face height).
        face_regions: vertices of the shape error, pixels of the image error.
        alpha: significance level.
        save_images: write each fit's rendering.
        progress: progress bars.
    """

    split: str = "validation"
    splits: dict = field(default_factory=lambda: {"validation": {"seed": 1000, "count": 10},
                                                  "test": {"seed": 2000, "count": 30}})
    num_targets: int | None = None
    shard: str | None = None
    methods: tuple[str, ...] = FIT_METHODS
    full_prt_targets: int | None = None
    loss_pixels: str = "model"
    forehead: float = 0.0
    fit_albedo: dict | None = None
    fit_width: int | None = None
    init: str = "landmarks"
    truth_bake_rays: int = 512
    transfer_rank: int | None = None
    face_regions: tuple[str, ...] = ("face",)
    alpha: float = 0.05
    save_images: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        self.methods = tuple(self.methods)
        self.face_regions = tuple(self.face_regions)
        self.splits = {k: dict(v) for k, v in dict(self.splits).items()}
        if self.split not in self.splits:
            raise ValueError(f"split: expected one of {sorted(self.splits)}, got {self.split!r}")
        if self.loss_pixels not in LOSS_PIXELS:
            raise ValueError(f"loss_pixels: expected one of {LOSS_PIXELS}, got {self.loss_pixels!r}")
        if self.init not in FIT_INITS:
            raise ValueError(f"init: expected one of {FIT_INITS}, got {self.init!r}")
        bad = [m for m in self.methods if m not in FIT_METHODS]
        if bad:
            raise ValueError(f"methods: unknown {bad}; expected names from {FIT_METHODS}")
        if self.transfer_rank is not None:
            check_number(self.transfer_rank, "transfer_rank", minimum=1, integer=True)
        ranges = sorted((int(v["seed"]), int(v["seed"]) + int(v["count"]), k) for k, v in self.splits.items())
        for (a0, a1, a), (b0, b1, b) in itertools.pairwise(ranges):
            if b0 < a1:
                raise ValueError(f"splits: the seeds of {a!r} [{a0}, {a1}) and {b!r} [{b0}, {b1}) overlap; "
                                 "validation and test targets must be disjoint")
        self.shard_index()

    def shard_index(self) -> tuple[int, int]:
        """``(k, n)`` of :attr:`shard` (``(0, 1)`` without one)."""
        if self.shard is None:
            return 0, 1
        m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(self.shard))
        if not m or not int(m.group(1)) < int(m.group(2)):
            raise ValueError(f"shard: expected 'k/n' with 0 <= k < n (e.g. '0/2'), got {self.shard!r}")
        return int(m.group(1)), int(m.group(2))

    def seeds(self) -> list[int]:
        s = self.splits[self.split]
        n = int(s["count"]) if self.num_targets is None else min(int(self.num_targets), int(s["count"]))
        k, every = self.shard_index()
        return [int(s["seed"]) + i for i in range(k, n, every)]


# -------------------------------------------------------------------------------------------- target sampling
def benchmark_camera(model, settings: TargetSettings, dtype=None):
    """The benchmark's known camera (intrinsics and placement), aimed at the centre of the mean face's
    landmarks; the head pose of each target is composed into it (:meth:`Camera.with_pose`)."""
    lm = model.landmarks[model.landmarks >= 0]
    pts = model.mean[lm].detach()
    centre = ((pts.amin(0) + pts.amax(0)) / 2).tolist()
    return face_camera(int(settings.width), distance=float(settings.distance_mm), target=centre,
                       field_of_view_mm=float(settings.field_of_view_mm), dtype=dtype or model.dtype)


def _uniform(gen: torch.Generator, lo: float, hi: float) -> float:
    return float(lo + (hi - lo) * torch.rand((), generator=gen, dtype=torch.float64))


def sample_coefficients(model, gen: torch.Generator, settings: TargetSettings) -> tuple[dict, list[str]]:
    """Identity ``N(0, identity_sigma^2)`` in every mode; 1-4 random blendshapes in ``[0, blendshape_max]``
    (``jawOpen`` with probability ``jaw_open_probability``). Returns ``({"shape", "expression"}, active
    names)``."""
    shape = torch.randn(model.num_shape, generator=gen, dtype=torch.float64) * float(settings.identity_sigma)
    expr = torch.zeros(model.num_expression, dtype=torch.float64)
    names = list(model.expression_names)
    lo, hi = settings.blendshapes
    count = min(int(torch.randint(int(lo), int(hi) + 1, (), generator=gen)), len(names))
    chosen: list[int] = []
    jaw = names.index("jawOpen") if "jawOpen" in names else None
    if jaw is not None and count and _uniform(gen, 0, 1) < settings.jaw_open_probability:
        chosen.append(jaw)
    others = [i for i in torch.randperm(len(names), generator=gen).tolist() if i != jaw]
    chosen += others[: count - len(chosen)]
    for i in chosen:
        expr[i] = _uniform(gen, 0.0, settings.blendshape_max)
    if model.expression_range is None:  # PCA expressions: N(0, 1) in every mode instead
        expr = torch.randn(model.num_expression, generator=gen, dtype=torch.float64)
        chosen = list(range(model.num_expression))
    return {"shape": shape, "expression": expr}, [names[i] for i in sorted(chosen)]


def smooth_field(points: torch.Tensor, gen: torch.Generator, wavelengths: tuple[float, float],
                 terms: int = 4) -> tuple[torch.Tensor, list[dict]]:
    """A random smooth scalar field on ``(V, 3)`` points: a sum of ``terms`` cosines with random directions,
    wavelengths (uniform in ``wavelengths``, mm) and phases. Returns the field ``(V,)`` and its parameters."""
    pts = points.detach().double()
    out = torch.zeros(pts.shape[0], dtype=torch.float64)
    params = []
    for _ in range(terms):
        d = torch.randn(3, generator=gen, dtype=torch.float64)
        d = d / d.norm()
        lam = _uniform(gen, *wavelengths)
        phase = _uniform(gen, 0, 2 * math.pi)
        out += torch.cos(2 * math.pi * (pts @ d) / lam + phase)
        params.append({"direction": d.tolist(), "wavelength_mm": lam, "phase": phase})
    return out, params


def sample_albedo(model, gen: torch.Generator, settings: TargetSettings,
                  face_regions=("face",)) -> tuple[torch.Tensor, dict]:
    """Per-vertex linear albedo ``(V, 3)`` of a target: the model's skin albedo scaled per channel, constant
    or (with probability ``smooth_albedo_probability``) modulated by a smooth random field (std = the drawn
    amplitude over the face, mostly luminance); eyes, teeth and mouth get fixed part colours."""
    base = model.albedo_mean.detach().double().mean(0)
    tint = torch.tensor([_uniform(gen, 0.94, 1.06) for _ in range(3)], dtype=torch.float64)
    scale = _uniform(gen, *settings.albedo_scale) * tint / tint.mean()
    albedo = (base * scale).expand(model.num_vertices, 3).clone()
    info: dict[str, Any] = {"skin": (base * scale).tolist(), "kind": "constant"}
    if _uniform(gen, 0, 1) < settings.smooth_albedo_probability:
        face = model.region_mask(list(face_regions)).cpu()
        amp = _uniform(gen, *settings.albedo_variation)
        lum, p_lum = smooth_field(model.mean, gen, settings.albedo_wavelength_mm)
        chans = [smooth_field(model.mean, gen, settings.albedo_wavelength_mm)[0] for _ in range(3)]
        fields = torch.stack([0.8 * lum + 0.2 * c for c in chans], -1)
        fields = (fields - fields[face].mean(0)) / fields[face].std(0).clamp_min(1e-9)
        albedo = albedo * (1 + amp * fields).clamp_min(0.2)
        info.update(kind="smooth", amplitude=amp, luminance_field=p_lum)
    for name, colour in PART_ALBEDO.items():
        if name in model.region_names:
            albedo[model.region(name).cpu()] = torch.tensor(colour, dtype=torch.float64)
    return albedo.clamp(0.01, 0.95).to(model.dtype), info


def sample_light(
    gen: torch.Generator, settings: TargetSettings, dtype=torch.float32
) -> tuple[torch.Tensor, dict]:
    """A positive SH light: ambient plus the lobe ``((1 + d.w) / 2)^p`` (exactly ``p + 1`` bands) from the
    side
    or from above, hardness ``p`` log-uniform in ``settings.hardness``, slightly tinted."""
    above = _uniform(gen, 0, 1) < settings.above_probability
    side = 1.0 if _uniform(gen, 0, 1) < 0.5 else -1.0
    if above:
        elevation, azimuth = _uniform(gen, 45, 75), side * _uniform(gen, 0, 35)
    else:
        elevation, azimuth = _uniform(gen, -10, 35), side * _uniform(gen, 45, 90)
    e, a = math.radians(elevation), math.radians(azimuth)
    direction = [math.sin(a) * math.cos(e), math.sin(e), math.cos(a) * math.cos(e)]
    lo, hi = settings.hardness
    p = round(math.exp(_uniform(gen, math.log(lo), math.log(hi))))
    colour = torch.tensor([_uniform(gen, 0.9, 1.1) for _ in range(3)], dtype=torch.float64)
    colour = colour / colour.mean()
    ambient, intensity = _uniform(gen, *settings.ambient), _uniform(gen, *settings.intensity)
    light = lobe_light(direction, bands=p + 1, intensity=intensity, ambient=ambient, color=colour.tolist(),
                       dtype=torch.float64)
    half = math.degrees(math.acos(2 * 0.5 ** (1 / p) - 1))
    return light.to(dtype), {"from": "above" if above else "side", "direction": direction,
                             "elevation": elevation,
                             "azimuth": azimuth, "hardness": p, "half_width_degrees": half, "bands": p + 1,
                             "ambient": ambient, "intensity": intensity, "colour": colour.tolist()}


def sample_pose(gen: torch.Generator, settings: TargetSettings) -> dict:
    """Yaw (about model ``y``) and pitch (about model ``x``) uniform in ``+-`` the ranges, a small
    translation."""
    yaw, pitch = _uniform(gen, -settings.yaw_degrees, settings.yaw_degrees), _uniform(
        gen, -settings.pitch_degrees, settings.pitch_degrees)
    cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    ry = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]], dtype=torch.float64)
    rx = torch.tensor([[1, 0, 0], [0, cp, -sp], [0, sp, cp]], dtype=torch.float64)
    aa = rotation_matrix_to_axis_angle((ry @ rx)[None])[0]
    t = [_uniform(gen, -r, r) for r in settings.translation_mm]
    return {"yaw_degrees": yaw, "pitch_degrees": pitch, "axis_angle": aa.tolist(), "translation": t}


# ------------------------------------------------------------------------------------------- target rendering
def make_target(model, seed: int, settings: TargetSettings, face_regions=("face",), variant: str | None = None
                ) -> dict:
    """Draw and path-trace one target: ``image (H, W, 3)``, ``face_mask (H, W)``, ``landmarks (68, 2)``,
    ``visible (68,)`` and the ``truth`` dict (coefficients, light, pose, albedo parameters, noise)."""
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(int(seed))
    coeffs, active = sample_coefficients(model, gen, settings)
    albedo, albedo_info = sample_albedo(model, gen, settings, face_regions)
    light, light_info = sample_light(gen, settings, model.dtype)
    pose = sample_pose(gen, settings)
    dt = model.dtype
    with torch.no_grad():
        verts = model(coeffs["shape"][None].to(dt), coeffs["expression"][None].to(dt))[0]
    cam = benchmark_camera(model, settings).with_pose(torch.tensor(pose["axis_angle"], dtype=dt),
                                                      torch.tensor(pose["translation"], dtype=dt))
    scene = path_traced_scene(verts, model.faces, albedo, cam, light, backend="mitsuba",
                              envmap_size=tuple(settings.envmap_size))
    prim = scene.primitives()
    face_tri = model.region_mask(list(face_regions)).cpu()[model.faces.cpu()].all(-1)
    face_mask = (prim >= 0) & face_tri[prim.clamp_min(0)]
    if not bool(face_mask.any()):
        raise RuntimeError(f"target seed {seed}: no face pixel in the image (camera / pose settings?)")
    half, spp, rounds = int(settings.spp) // 2, 0, 0
    a = b = None
    while True:
        # two independent halves; the noise of their mean from their difference (var(a - b) = 4 var(mean))
        a2 = scene.render(half, seed=2 * int(seed) + 7919 * rounds)
        b2 = scene.render(half, seed=2 * int(seed) + 1 + 7919 * rounds)
        a = a2 if a is None else (a * spp + a2 * 2 * half) / (spp + 2 * half)
        b = b2 if b is None else (b * spp + b2 * 2 * half) / (spp + 2 * half)
        spp, rounds = spp + 2 * half, rounds + 1
        half = spp // 2  # the next round doubles the samples
        noise = float((a - b)[face_mask].std() / 2)
        if noise < settings.max_noise or settings.max_spp is None or spp * 2 > int(settings.max_spp):
            break
    image = (a + b) / 2
    lm_idx = model.landmarks.clamp_min(0)
    with torch.no_grad():
        lms = cam.project_points(verts[lm_idx][None])[0].double()
    lms = lms + float(settings.landmark_noise_px) * torch.randn(lms.shape, generator=gen, dtype=torch.float64)
    visible = scene.visible(cam.center[0], verts[lm_idx], float(settings.occlusion_tolerance_mm))
    visible &= (model.landmarks >= 0).cpu()
    inside = (lms[:, 0] >= 0) & (lms[:, 0] <= settings.width) & (lms[:, 1] >= 0) & (lms[:,
                                                                                        1] <= settings.width)
    visible &= inside
    face = model.region_mask(list(face_regions)).cpu()
    truth = {
        "seed": int(seed), "variant": variant, "model": model.summary(), "settings": settings.to_dict(),
        "coefficients": {"shape": coeffs["shape"].tolist(), "expression": coeffs["expression"].tolist()},
        "active_blendshapes": active,
        "albedo": {**albedo_info, "face_mean": albedo[face].double().mean(0).tolist()},
        "light": {**light_info, "sh": light.double().tolist(), "sh3": light[:9].double().tolist()},
        "pose": pose,
        "camera": {"focal": cam.focal[0].tolist(), "principal": cam.principal[0].tolist(),
                   "width": cam.width, "height": cam.height},
        "render": {"renderer": "mitsuba 3, direct illumination (MIS), pixel-centre primary rays",
                   "spp": spp, "noise_rms": noise, "max_noise": float(settings.max_noise),
                   "seconds": time.perf_counter() - t0, "face_pixels": int(face_mask.sum())},
        "landmarks": {"noise_px": float(settings.landmark_noise_px), "visible": int(visible.sum())},
    }
    if noise >= settings.max_noise:
        raise RuntimeError(f"target seed {seed}: rendering noise {noise:.4f} at {spp} spp is not below "
                           "max_noise "
                           f"{settings.max_noise} (raise spp or max_spp)")
    return {"image": image, "face_mask": face_mask, "landmarks": lms.float(), "visible": visible,
            "truth": truth}


def write_target(folder: str | Path, target: Mapping[str, Any]) -> Path:
    """Write a target folder (``image.exr``, ``face_mask.png``, ``landmarks.json``, ``truth.json``,
    ``preview.png``) atomically: into a temporary sibling, renamed into place when complete."""
    folder = Path(folder)
    tmp = folder.with_name(f".{folder.name}.tmp{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    write_image(tmp / "image.exr", target["image"])
    write_image(tmp / "preview.png", target["image"])
    write_image(tmp / "face_mask.png", target["face_mask"].float(), linear=False)
    write_landmarks_json(tmp / "landmarks.json", target["landmarks"], target["visible"])
    (tmp / "truth.json").write_text(json.dumps(target["truth"], indent=1))
    if (folder / "truth.json").is_file():  # another process sharing the cache finished it meanwhile
        shutil.rmtree(tmp)
        return folder
    if folder.exists():  # an incomplete folder (no truth.json: nothing reads it)
        shutil.rmtree(folder, ignore_errors=True)
    try:
        os.replace(tmp, folder)
    except OSError:
        if not (folder / "truth.json").is_file():
            raise
        shutil.rmtree(tmp)  # another process's complete folder landed first
    return folder


def load_target(folder: str | Path, model=None, width: int | None = None) -> dict:
    """Read and check a target folder; ``TargetError`` naming the file when one is missing, has the wrong
    size, or all landmarks are invisible (and when ``model`` is not the one the target was made with)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise TargetError(f"{folder}: target folder not found")
    for name in TARGET_FILES:
        if not (folder / name).is_file():
            raise TargetError(f"{folder / name}: missing (a target folder holds {', '.join(TARGET_FILES)}); "
                              "delete the folder to render it again")
    try:
        truth = json.loads((folder / "truth.json").read_text())
    except json.JSONDecodeError as e:
        raise TargetError(f"{folder / 'truth.json'}: not valid JSON ({e})") from None
    for key in ("coefficients", "light", "pose", "camera", "albedo"):
        if key not in truth:
            raise TargetError(f"{folder / 'truth.json'}: no {key!r} entry")
    size = int(width or truth["camera"]["width"])
    image = read_image(folder / "image.exr")
    if tuple(image.shape) != (size, size, 3):
        raise TargetError(f"{folder / 'image.exr'}: expected a {size} x {size} RGB image, got shape "
                          f"{tuple(image.shape)}")
    mask = read_image(folder / "face_mask.png", linear=False)
    if tuple(mask.shape[:2]) != (size, size):
        raise TargetError(
            f"{folder / 'face_mask.png'}: expected {size} x {size}, got {tuple(mask.shape[:2])}"
        )
    mask = mask[..., 0] > 0.5
    if not bool(mask.any()):
        raise TargetError(f"{folder / 'face_mask.png'}: no face pixel")
    lms, visible = read_landmarks(folder / "landmarks.json")
    if not bool(visible.any()):
        raise TargetError(f"{folder / 'landmarks.json'}: all 68 landmarks are invisible (nothing to fit "
                          "the pose to)")
    if model is not None and truth.get("model", {}).get("hash") != model.model_hash():
        raise TargetError(f"{folder / 'truth.json'}: made with model {truth.get('model', {}).get('hash')}, "
                          f"not the given {model.model_hash()}")
    return {"folder": str(folder), "name": folder.name, "image": image, "face_mask": mask, "landmarks": lms,
            "visible": visible, "truth": truth}


def downsample_target(target: Mapping[str, Any], width: int) -> dict:
    """The target at a lower resolution ``width`` (an integer divisor of its own): the image box-filtered
    (area average), the face mask where most of a block is face, landmarks scaled (pixel-centre
    convention)."""
    size = int(target["image"].shape[1])
    if width == size:
        return dict(target)
    if width > size or size % width:
        raise ValueError(f"fit_width: expected a divisor of the target width {size}, got {width}")
    k = size // width
    image = F.avg_pool2d(target["image"].permute(2, 0, 1)[None], k)[0].permute(1, 2, 0)
    mask = F.avg_pool2d(target["face_mask"].float()[None, None], k)[0, 0] > 0.5
    return {**target, "image": image, "face_mask": mask, "landmarks": target["landmarks"] / k}


def target_folder(cache_dir: str | Path, model, settings: TargetSettings, seed: int) -> Path:
    """Where the target of ``seed`` is cached: ``cache_dir/reconstruction_targets/<model+settings
    key>/seed_<seed>``."""
    return Path(cache_dir) / "reconstruction_targets" / settings.key(model) / f"seed_{int(seed):06d}"


def make_targets(model, settings: TargetSettings, seeds: Sequence[int], cache_dir: str | Path,
                 face_regions=("face",), progress: bool = True) -> list[Path]:
    """Render (or reuse from the cache) the targets of ``seeds``; returns their folders."""
    folders = []
    todo = [s for s in seeds if not (target_folder(cache_dir, model, settings, s) / "truth.json").is_file()]
    if todo:
        ok, reason = backend_available("mitsuba")
        if not ok:
            raise RuntimeError(f"{len(todo)} benchmark targets need rendering but Mitsuba is "
                               f"unavailable: {reason}")
        log.info("rendering %d targets with Mitsuba (%d spp, %d px) into %s", len(todo), settings.spp,
                 settings.width, target_folder(cache_dir, model, settings, todo[0]).parent)
    for s in tqdm(list(seeds), desc="targets", disable=not progress or not todo):
        folder = target_folder(cache_dir, model, settings, s)
        if s in todo:
            write_target(folder, make_target(model, s, settings, face_regions))
        folders.append(folder)
    return folders


# --------------------------------------------------------------------------------------------- metrics
def kabsch(source: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation ``R (3, 3)`` and translation ``t (3,)`` minimising ``sum_i |R s_i + t - t_i|^2`` (no
    scale)."""
    rot, t, _ = similarity_transform(source, target, scale=False)
    return rot, t


def similarity_transform(source: torch.Tensor, target: torch.Tensor,
                         scale: bool = True) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Rotation ``R (3, 3)``, translation ``t (3,)`` and uniform scale ``c`` minimising
    ``sum_i |c R s_i + t - t_i|^2`` (Umeyama, 1991; ``scale=False``: ``c = 1``, Kabsch)."""
    check_tensor(source, ("N", 3), "source")
    check_tensor(target, ("N", 3), "target", {"N": source.shape[0]})
    s, t = source.double(), target.double()
    cs, ct = s.mean(0), t.mean(0)
    h = (s - cs).T @ (t - ct)
    u, sv, vh = torch.linalg.svd(h)
    signs = torch.tensor([1.0, 1.0, float(torch.sign(torch.linalg.det(vh.T @ u.T)))], dtype=torch.float64)
    r = vh.T @ torch.diag(signs) @ u.T
    c = float((sv * signs).sum() / (s - cs).square().sum()) if scale else 1.0
    return r, ct - c * (r @ cs), c


def aligned_vertex_errors(vertices: torch.Tensor, reference: torch.Tensor, mask: torch.Tensor,
                          scale: bool = False) -> torch.Tensor:
    """Per-vertex distances ``(M,)`` (mm) of the masked vertices after rigid (Kabsch) alignment to the
    reference; ``scale=True``: a similarity alignment (uniform scale too), which leaves out the head's size,
    the part of the shape that a single image at an unknown distance barely shows (through perspective
    alone)."""
    v, r = vertices.detach().double()[mask], reference.detach().double()[mask]
    rot, t, c = similarity_transform(v, r, scale=scale)
    return (c * (v @ rot.T) + t - r).norm(dim=-1)


def size_modes(model, face_mask_v: torch.Tensor) -> list[dict]:
    """Per identity mode, how much of its displacement over the masked vertices is a uniform scale of the mean
    shape about its centroid (``scale_share``, 0-1) and its RMS per unit coefficient with its mean translation
    removed (``rms_mm``): the modes
    that change the head's size, which one image at an unknown distance barely shows. Sorted by
    ``scale_share``, largest first."""
    basis = model.shape_basis.detach().double()[face_mask_v]  # (M, 3, K)
    if basis.shape[-1] == 0:
        return []
    centred = model.mean.detach().double()[face_mask_v]
    centred = centred - centred.mean(0)
    disp = basis - basis.mean(0, keepdim=True)
    dot = torch.einsum("mc,mck->k", centred, disp)
    norm2 = disp.square().sum((0, 1))
    share = dot.square() / (centred.square().sum() * norm2).clamp_min(1e-300)
    rms = (norm2 / basis.shape[0]).sqrt()
    order = torch.argsort(share, descending=True)
    return [{"mode": int(k), "scale_share": float(share[k]), "rms_mm": float(rms[k])} for k in order]


def apparent_light_error(light: torch.Tensor, albedo: torch.Tensor, reference: torch.Tensor,
                         reference_albedo: torch.Tensor) -> float:
    """:func:`sphere_light_error` of the lights times the mean face albedos (per channel): the product is
    what an image determines (a brighter albedo under a dimmer light looks the same)."""
    a = light.detach().double()[:9] * albedo.detach().double().reshape(1, 3)
    b = reference.detach().double()[:9] * reference_albedo.detach().double().reshape(1, 3)
    return sphere_light_error(a, b)


def truth_vertices(model, truth: Mapping[str, Any]) -> torch.Tensor:
    """The target's true vertices ``(V, 3)`` (model space)."""
    dt = model.dtype
    c = truth["coefficients"]
    with torch.no_grad():
        return model(torch.tensor(c["shape"], dtype=dt)[None],
                     torch.tensor(c["expression"], dtype=dt)[None])[0]


def _rms(x: torch.Tensor) -> float:
    return float(x.square().mean().sqrt())


def similarity_shape_error(model, coefficients: Mapping[str, Any] | None, target: Mapping[str, Any],
                           face_mask_v: torch.Tensor) -> float:
    """The shape RMS after a similarity alignment of a stored fit's ``coefficients`` (``{"shape",
    "expression"}``; ``None``: the mean shape), for fits stored before :func:`evaluate_fit` reported it."""
    c = coefficients
    with torch.no_grad():
        verts = model.mean if c is None else model(torch.tensor(c["shape"], dtype=model.dtype)[None],
                                                   torch.tensor(c["expression"], dtype=model.dtype)[None])[0]
    return _rms(aligned_vertex_errors(verts, truth_vertices(model, target["truth"]), face_mask_v, scale=True))


def evaluate_fit(model, result, target: Mapping[str, Any], face_mask_v: torch.Tensor, photometric: bool = True
                 ) -> tuple[dict, torch.Tensor]:
    """Metrics of one fit (a :class:`FitResult`, or ``None`` for the mean shape): ``shape`` (aligned RMS, mm),
    and for ``photometric`` fits ``image`` (RMS on the target's face pixels, linear) and ``light``
    (:func:`apparent_light_error`); times. Returns ``(metrics, per-vertex errors (M,))``."""
    truth = target["truth"]
    ref = truth_vertices(model, truth)
    verts = model.mean.detach() if result is None else result.vertices[0]
    err = aligned_vertex_errors(verts, ref, face_mask_v)
    out = {"shape": _rms(err), "shape_mean_distance": float(err.mean()),
           "shape_similarity": _rms(aligned_vertex_errors(verts, ref, face_mask_v, scale=True))}
    if result is not None:
        out["seconds"] = float(result.timings["total_s"])
        out["cpu_seconds"] = float(result.timings["cpu_total_s"])
        out["iterations"] = int(result.timings["iterations"])
        out["coefficients"] = {"shape": result.shape[0].tolist(), "expression": result.expression[0].tolist()}
        if photometric:
            out["image"] = masked_rms(result.image[0], target["image"].to(result.image.dtype),
                                      target["face_mask"])
            alb = result.albedo[0][face_mask_v].double().mean(0)
            out["light"] = apparent_light_error(result.light[0], alb, torch.tensor(truth["light"]["sh3"]),
                                                torch.tensor(truth["albedo"]["face_mean"]))
    return out, err.float()


# --------------------------------------------------------------------------------------------- fitting
def split_schedule(schedule, loss=None):
    """``(landmark part, photometric part)`` of a schedule: the stages before the first one with an image
    term, and the rest (each a :class:`~momoprt_torch.fitting.Schedule` with the same step sizes)."""
    schedule = Schedule.coerce(schedule)
    default_image = float((loss.weights if loss is not None else {}).get("image", 1.0))
    first = next((i for i, s in enumerate(schedule.stages)
                  if float(s.weights.get("image", default_image)) != 0),
                 len(schedule.stages))
    if first == len(schedule.stages):
        raise ValueError("schedule: no stage has an image term; the benchmark needs a photometric stage")
    return replace(schedule, stages=schedule.stages[:first]), replace(schedule,
                                                                      stages=schedule.stages[first:])


def result_init(result) -> dict:
    """The starting values :func:`~momoprt_torch.fitting.fit` takes (``init=``) from a fit result."""
    return {"shape": result.shape[0], "expression": result.expression[0], "color": result.color[0],
            "axis_angle": result.axis_angle[0], "translation": result.translation[0]}


def fit_landmarks_only(model, camera, target: Mapping[str, Any], schedule, loss=None, fitter=None):
    """The landmark stages alone (pose from the landmarks by POSIT first): the start of every photometric
    fit."""
    lms, vis = target["landmarks"].to(model.dtype), target["visible"]
    opts = {k: v for k, v in dict(fitter or {}).items() if k not in ("full_prt",)}
    return fit(None, model, camera, lms, vis, shading="local", schedule=schedule, loss=loss,
               init_pose="landmarks", progress=False, **opts)


LOSS_PIXELS = ("model", "landmarks", "target")
FIT_INITS = ("landmarks", "truth")


def loss_pixel_mask(target: Mapping[str, Any], mode: str = "model",
                    forehead: float = 0.0) -> torch.Tensor | None:
    """The target pixels of a fit's image loss: ``"model"`` (``None``: the fit's own face region),
    ``"landmarks"`` (:func:`~momoprt_torch.fitting.landmarks.landmark_face_mask` of the target's landmarks,
    what a fit of a photograph has too) or ``"target"`` (the target's true face pixels: an oracle
    segmentation, for comparison only)."""
    if mode not in LOSS_PIXELS:
        raise ValueError(f"loss_pixels: expected one of {LOSS_PIXELS}, got {mode!r}")
    if mode == "model":
        return None
    if mode == "target":
        return target["face_mask"]
    h, w = target["face_mask"].shape
    return landmark_face_mask(target["landmarks"], target["visible"], h, w, forehead=forehead)


def _with_image_regions(fitter: Mapping[str, Any] | None, face_regions: Sequence[str]) -> dict:
    """The fitter options with the image loss on ``face_regions`` unless they name other regions (a
    composed ``fitter`` config always has the key, ``None`` at its default)."""
    out = dict(fitter or {})
    if out.get("image_regions") is None:
        out["image_regions"] = list(face_regions)
    return out


def fit_photometric(model, camera, target: Mapping[str, Any], method: str, init: Mapping[str, Any], schedule,
                    loss=None, fitter=None, transfer=None, pixel_mask: torch.Tensor | None = None):
    """One photometric fit (``local``, ``momo_prt`` or ``full_prt``) of a target from ``init``."""
    if method not in FIT_METHODS:
        raise ValueError(f"method: expected one of {FIT_METHODS}, got {method!r}")
    lms, vis = target["landmarks"].to(model.dtype), target["visible"]
    return fit(target["image"].to(model.dtype), model, camera, lms, vis, shading=method,
               transfer=transfer if method == "momo_prt" else None, schedule=schedule, loss=loss,
               init=dict(init), init_pose="none", progress=False, pixel_mask=pixel_mask, **dict(fitter or {}))


def truth_init(truth: Mapping[str, Any], dtype) -> dict:
    """The starting values :func:`~momoprt_torch.fitting.fit` takes (``init=``) at the target's true shape,
    expression and pose (the colour coefficients stay at their start)."""
    c, pose = truth["coefficients"], truth["pose"]
    return {"shape": torch.tensor(c["shape"], dtype=dtype),
            "expression": torch.tensor(c["expression"], dtype=dtype),
            "axis_angle": torch.tensor(pose["axis_angle"], dtype=dtype),
            "translation": torch.tensor(pose["translation"], dtype=dtype)}


def _init_to_json(init: Mapping[str, torch.Tensor]) -> dict:
    return {k: torch.as_tensor(v).detach().double().tolist() for k, v in init.items()}


def _init_from_json(data: Mapping[str, Any], dtype) -> dict:
    return {k: torch.tensor(v, dtype=dtype) for k, v in data.items()}


class _FitStore:
    """One target's finished fits on disk: ``<method>.json`` (metrics and the settings hash they were made
    with) and ``<method>_errors.npy`` (per-vertex errors), written atomically so a crash loses no fit."""

    def __init__(self, out_dir: Path, settings_hashes: Mapping[str, str] | None):
        self.out_dir, self.hashes = out_dir, dict(settings_hashes or {})
        self.read: list[str] = []  # fits found on disk (made by an earlier or a sharded run)

    def cached(self, name: str) -> dict | None:
        """The stored metrics of fit ``name``, or ``None``; a fit made with other settings is an error."""
        path = self.out_dir / f"{name}.json"
        if not path.is_file():
            return None
        data = json.loads(path.read_text())
        if data.get("settings_hash") != self.hashes.get(name, ""):
            raise TargetError(f"{path}: written with other fit settings ({data.get('settings_hash')} != "
                              f"{self.hashes.get(name, '')}); use a new run directory or delete it")
        self.read.append(name)
        return data

    def store(self, name: str, metrics: Mapping[str, Any], errors: torch.Tensor) -> dict:
        np.save(self.out_dir / f"{name}_errors.npy", errors.numpy())
        metrics = {**metrics, "settings_hash": self.hashes.get(name, "")}
        tmp = self.out_dir / f".{name}.json.tmp"
        tmp.write_text(json.dumps(metrics, indent=1))
        tmp.replace(self.out_dir / f"{name}.json")
        return metrics


def _with_similarity_error(model, metrics: dict, target: Mapping[str, Any],
                           face_mask_v: torch.Tensor) -> dict:
    """``metrics`` with ``shape_similarity``, computed from its coefficients when a fit stored before it was
    reported lacks it (the file is left as it is)."""
    if "shape_similarity" in metrics:
        return metrics
    if "coefficients" not in metrics and "seconds" in metrics:  # a fit (not the mean shape) without them
        raise TargetError("a stored fit has neither shape_similarity nor coefficients to compute it from; "
                          "delete its json to refit it")
    return {**metrics, "shape_similarity": similarity_shape_error(model, metrics.get("coefficients"), target,
                                                                  face_mask_v)}


def _cached_transfer_at_truth(path: Path, transfer_id: str | None, model, target, camera, transfer,
                              rays: int) -> dict:
    """:func:`transfer_error_at_truth`, cached in ``path`` with the regression's fingerprint: a file made with
    another regression is recomputed (files from before the fingerprint was stored are read as they are)."""
    if path.is_file():
        data = json.loads(path.read_text())
        if data.get("fingerprint", transfer_id) == transfer_id:
            return data
        log.info("%s: made with another regression (%s); recomputing", path, data.get("fingerprint"))
    data = {**transfer_error_at_truth(model, target, camera, transfer, rays), "fingerprint": transfer_id}
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)
    return data


def fit_target(model, camera, target: Mapping[str, Any], out_dir: str | Path, *, methods: Sequence[str],
               transfer=None, schedule=None, loss=None, fitter=None, face_mask_v: torch.Tensor,
               settings_hashes: Mapping[str, str] | None = None, save_images: bool = True,
               pixel_mask: torch.Tensor | None = None, truth_bake_rays: int = 0,
               transfer_id: str | None = None, init_from: str = "landmarks") -> dict:
    """All fits of one target (mean shape, landmarks only, then each photometric method from the landmark
    fit), resumable: each method's metrics go to ``out_dir/<method>.json`` (per-vertex errors to
    ``<method>_errors.npy``) and methods already there (with the same ``settings_hashes[method]``, see
    :func:`fit_settings_hashes`) are not refitted. ``transfer_id`` (the regression's
    :func:`transfer_fingerprint`) keys the cached transfer error at the truth. ``init_from="truth"`` starts
    the photometric fits from the true shape, expression and pose instead (:attr:`BenchmarkSettings.init`).

    Returns ``{"target": name, <method>: metrics, ...}`` plus the target's light hardness / albedo kind and
    ``fits_read``, the fits found on disk instead of made."""
    if init_from not in FIT_INITS:
        raise ValueError(f"init_from: expected one of {FIT_INITS}, got {init_from!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lm_schedule, photo_schedule = split_schedule(schedule, loss)
    truth = target["truth"]
    row: dict[str, Any] = {"target": target["name"], "seed": truth["seed"],
                           "hardness": truth["light"]["hardness"],
                           "light_from": truth["light"]["from"], "albedo": truth["albedo"]["kind"],
                           "active_blendshapes": truth["active_blendshapes"],
                           "yaw": truth["pose"]["yaw_degrees"]}

    fits = _FitStore(out_dir, settings_hashes)
    if (m := fits.cached("mean_shape")) is None:
        m = fits.store("mean_shape", *evaluate_fit(model, None, target, face_mask_v))
    row["mean_shape"] = _with_similarity_error(model, m, target, face_mask_v)
    if truth_bake_rays and "momo_prt" in methods:
        row["transfer_at_truth"] = _cached_transfer_at_truth(out_dir / "transfer_at_truth.json", transfer_id,
                                                             model, target, camera, transfer, truth_bake_rays)
    if (m := fits.cached("landmarks")) is None:
        res = fit_landmarks_only(model, camera, target, lm_schedule, loss, fitter)
        metrics, err = evaluate_fit(model, res, target, face_mask_v, photometric=False)
        metrics["init"] = _init_to_json(result_init(res))
        m = fits.store("landmarks", metrics, err)
    row["landmarks"] = m = _with_similarity_error(model, m, target, face_mask_v)
    init = (_init_from_json(m["init"], model.dtype) if init_from == "landmarks"
            else truth_init(truth, model.dtype))
    lm_seconds, lm_cpu = m["seconds"], m["cpu_seconds"]
    for method in methods:
        if (m := fits.cached(method)) is None:
            res = fit_photometric(model, camera, target, method, init, photo_schedule, loss, fitter, transfer,
                                  pixel_mask)
            metrics, err = evaluate_fit(model, res, target, face_mask_v)
            metrics["total_seconds"] = metrics["seconds"] + lm_seconds
            metrics["total_cpu_seconds"] = metrics["cpu_seconds"] + lm_cpu
            metrics["bakes"] = int(res.timings.get("bakes", 0))
            if save_images:
                write_image(out_dir / f"{method}.png", res.image[0])
            m = fits.store(method, metrics, err)
            log.info("%s %s: shape %.3f mm (landmarks %.3f), image %.4f", target["name"], method, m["shape"],
                     row["landmarks"]["shape"], m["image"])
        row[method] = _with_similarity_error(model, m, target, face_mask_v)
    row["fits_read"] = fits.read
    return row


def transfer_error_at_truth(model, target: Mapping[str, Any], camera, transfer, num_rays: int = 512,
                            face_regions=("face",)) -> dict:
    """How far the shading models are from full PRT at the target's *true* shape, pose and (three-band) light:
    image RMS on the target's face pixels of MoMo-PRT and of local shading against a full-PRT rendering with
    a ``num_rays`` bake (our renderer, the model's albedo). The part of the fits' error no optimiser can
    remove."""
    truth = target["truth"]
    dt = model.dtype
    verts = truth_vertices(model, truth)[None]
    cam = camera.with_pose(torch.tensor(truth["pose"]["axis_angle"], dtype=dt),
                           torch.tensor(truth["pose"]["translation"], dtype=dt))
    light = torch.tensor(truth["light"]["sh3"], dtype=dt)
    albedo = model.albedo(None)
    mask_v = model.region_mask(list(face_regions)).cpu()
    with torch.no_grad():
        baked = bake_transfer(verts[0].cpu(), model.faces.cpu(), bands=3, kind="matrix",
                              num_rays=int(num_rays),
                              vertex_mask=mask_v, workers=1, progress=False, return_ao=False,
                              seed=int(truth["seed"]))
        full = render(verts, model.faces, albedo, light, cam, shading="full_prt",
                      transfer=baked.transfer.to(dt), transfer_vertices=baked.vertex_index)
        local = render(verts, model.faces, albedo, light, cam, shading="local")
        out = {"local": masked_rms(local.image[0], full.image[0], target["face_mask"] & full.mask[0])}
        if transfer is not None:
            theta = transfer.theta_from_coefficients(torch.tensor(truth["coefficients"]["shape"],
                                                                  dtype=dt)[None],
                                                     torch.tensor(truth["coefficients"]["expression"],
                                                                  dtype=dt)[None])
            momo = render(verts, model.faces, albedo, light, cam, shading="momo_prt",
                          transfer=transfer(theta), transfer_vertices=transfer.vertex_index)
            out["momo_prt"] = masked_rms(momo.image[0], full.image[0], target["face_mask"] & full.mask[0])
    return out


def load_vertex_errors(out_dir: str | Path, method: str) -> torch.Tensor:
    """The per-vertex errors ``fit_target`` stored for ``method``."""
    return torch.from_numpy(np.load(Path(out_dir) / f"{method}_errors.npy"))


# --------------------------------------------------------------------------------------------- summary
def paired_test(rows: Sequence[Mapping], metric: str, base: str, other: str) -> dict:
    """:func:`wilcoxon_tests` of ``other`` against ``base`` over the rows that have both."""
    pairs = [(r[base][metric], r[other][metric]) for r in rows
             if base in r and other in r and metric in r[base] and metric in r[other]]
    t = wilcoxon_tests([a for a, _ in pairs], [b for _, b in pairs])
    t["base"], t["other"] = base, other
    return t


def summarise_benchmark(rows: Sequence[Mapping], methods: Sequence[str], alpha: float = 0.05,
                        hardness_bins: Sequence[float] = (2, 5, 12, 1000)) -> dict:
    """Means / medians per method and metric, paired Wilcoxon tests, goals and shape error by light
    hardness."""
    names = [*BASELINES, *methods]
    means: dict[str, dict[str, float]] = {}
    for n in names:
        means[n] = {}
        for metric in (*BENCHMARK_METRICS, "total_seconds", "total_cpu_seconds"):
            vals = [r[n][metric] for r in rows if n in r and metric in r[n]]
            if vals:
                means[n][metric] = float(sum(vals) / len(vals))
                means[n][metric + "_median"] = float(statistics.median(vals))
        means[n]["n"] = sum(1 for r in rows if n in r)
    tests: dict[str, dict] = {}
    pairs = [("local", "momo_prt"), ("local", "full_prt"), ("full_prt", "momo_prt"), ("landmarks", "local"),
             ("landmarks", "momo_prt"), ("landmarks", "full_prt")]
    for base, other in pairs:
        if (base in names) and (other in names):
            for metric in ("shape", "shape_similarity", "image", "light"):
                t = paired_test(rows, metric, base, other)
                if t["n"]:
                    tests[f"{other}_vs_{base}:{metric}"] = t
    by_hardness = []
    for lo, hi in itertools.pairwise(hardness_bins):
        sel = [r for r in rows if lo <= r["hardness"] < hi]
        entry = {"hardness": [lo, hi], "n": len(sel)}
        for n in names:
            vals = [r[n]["shape"] for r in sel if n in r]
            entry[n] = float(sum(vals) / len(vals)) if vals else float("nan")
        by_hardness.append(entry)
    hardness = {}

    for label, fn in (("local", lambda r: r["local"]["shape"]),
                      ("local_minus_momo_prt", lambda r: r["local"]["shape"] - r["momo_prt"]["shape"]),
                      ("local_minus_full_prt", lambda r: r["local"]["shape"] - r["full_prt"]["shape"])):
        sel = [r for r in rows if all(k in r for k in ("local", *(["momo_prt"] if "momo" in label else []),
                                                       *(["full_prt"] if "full" in label else [])))]
        if len(sel) >= 3:
            from scipy.stats import spearmanr  # lazy: ~2 s to import

            res = spearmanr([r["hardness"] for r in sel], [fn(r) for r in sel])
            hardness[label] = {"n": len(sel), "spearman_rho": float(res.statistic), "p": float(res.pvalue)}
    goals = {}
    t = tests.get("momo_prt_vs_local:shape")
    if t is not None:
        ti = tests.get("momo_prt_vs_local:image", {})
        mean_shape = means["mean_shape"]["shape"]
        goals = {
            "shape_15_percent_lower_than_local": bool(t["relative_change_of_means"] <= -0.15),
            "shape_p_less_than_alpha": bool(math.isfinite(t["p_less"]) and t["p_less"] < alpha),
            "image_lower_than_local": bool(ti.get("relative_change_of_means", 0.0) < 0),
            "shape_at_most_55_percent_of_mean_shape": bool(means["momo_prt"]["shape"] <= 0.55 * mean_shape),
            "momo_prt_shape_relative_to_mean_shape": float(means["momo_prt"]["shape"] / mean_shape),
        }
        if "shape_similarity" in means["momo_prt"]:  # not a goal of the issue: the size left out
            goals["momo_prt_similarity_relative_to_mean_shape"] = float(
                means["momo_prt"]["shape_similarity"] / means["mean_shape"]["shape_similarity"])
    at_truth = {}
    for n in ("local", "momo_prt"):
        vals = [r["transfer_at_truth"][n] for r in rows if n in r.get("transfer_at_truth", {})]
        if vals:
            at_truth[n] = float(sum(vals) / len(vals))
    size_share = {}  # of the mean squared shape error, the part the size alignment removes
    for n in names:
        both = [(r[n]["shape"], r[n]["shape_similarity"]) for r in rows if "shape_similarity" in r.get(n, {})]
        if both:
            size_share[n] = 1.0 - sum(b * b for _, b in both) / max(sum(a * a for a, _ in both), 1e-300)
    return {"means": means, "tests": tests, "by_hardness": by_hardness, "hardness_correlation": hardness,
            "transfer_at_truth": at_truth, "size_share": size_share, "goals": goals}


def _cell(row: Mapping[str, Any], key: str, fmt: str = "{:.4f}") -> str:
    return fmt.format(row[key]) if key in row else "-"


def benchmark_table(summary: Mapping[str, Any], methods: Sequence[str]) -> str:
    """Markdown: one row per method (means; shape also relative to the mean-shape baseline), then the
    tests."""
    means = summary["means"]
    base = means["mean_shape"]["shape"]
    base_sim = means["mean_shape"].get("shape_similarity", float("nan"))
    lines = [("| method | n | shape RMS [mm] | / mean shape | shape RMS, size aligned [mm] | / mean shape | "
              "image RMS | light error | wall s / fit | CPU s / fit |"),
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for n in [*BASELINES, *methods]:
        m = means.get(n, {})
        if not m.get("n"):
            continue
        f = partial(_cell, m)
        lines.append(f"| {n} | {m['n']} | {f('shape', '{:.3f}')} | {m['shape'] / base:.1%} | "
                     f"{f('shape_similarity', '{:.3f}')} | "
                     f"{m.get('shape_similarity', float('nan')) / base_sim:.1%} | {f('image')} | "
                     f"{f('light')} | {f('total_seconds_median', '{:.1f}')} | "
                     f"{f('total_cpu_seconds_median', '{:.1f}')} |")
    lines += ["",
              ("| comparison | metric | n | mean base | mean other | change | other lower | p (one-sided) | "
                   "p (two-sided) |"), "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for key, t in summary["tests"].items():
        metric = key.split(":")[1]
        lines.append(f"| {t['other']} vs {t['base']} | {metric} | {t['n']} | {t['mean_local']:.4g} | "
                     f"{t['mean_momo_prt']:.4g} | {100 * t['relative_change_of_means']:+.1f} % | "
                     f"{t['wins']}/{t['n']} | "
                     f"{t['p_less']:.3g} | {t['p_two_sided']:.3g} |")
    hb = summary.get("by_hardness") or []
    if hb:
        names = [n for n in [*BASELINES, *methods] if n in hb[0]]
        lines += ["", "| light hardness p | n | " + " | ".join(f"{n} shape [mm]" for n in names) + " |",
                  "| --- | --- | " + " | ".join("---" for _ in names) + " |"]
        for e in hb:
            lines.append(f"| [{e['hardness'][0]}, {e['hardness'][1]}) | {e['n']} | " +
                         " | ".join(f"{e[n]:.3f}" for n in names) + " |")
    share = summary.get("size_share") or {}
    if share:
        lines += ["", "Of the mean squared shape error, the part that aligning the size removes: "
                  + ", ".join(f"{k} {v:.0%}" for k, v in share.items()) + "."]
    mode = summary.get("size_mode")
    if mode:
        lines += ["", (f"The model's size: identity mode {mode['mode']} is {mode['scale_share']:.0%} a "
                       f"uniform scale of the mean face ({mode['rms_mm']:.2f} mm RMS over the face per unit "
                       "coefficient); a larger head farther away gives the same shading, and landmarks that "
                       "differ only by perspective.")]
    at = summary.get("transfer_at_truth") or {}
    if at:
        lines += ["",
                  "At the true shape, pose and light, against full PRT (image RMS on face pixels): "
                  + ", ".join(
            f"{k} {v:.4f}" for k, v in at.items()) + " (what the shading model itself misses)."]
    hc = summary.get("hardness_correlation") or {}
    if hc:
        lines += ["", "Spearman correlation with the light hardness p: " + "; ".join(
            f"{k.replace('_', ' ')} shape error rho = {v['spearman_rho']:+.2f} (p = {v['p']:.2g}, n "
            f"= {v['n']})"
            for k, v in hc.items()) + "."]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------- plots
def plot_shape_scatter(rows: Sequence[Mapping], path: str | Path,
                       pairs=(("local", "momo_prt"), ("local", "full_prt")),
                       summary: Mapping | None = None) -> Path:
    """Paired scatter plots of per-target shape errors (one panel per pair; below the diagonal = ``other``
    lower), points coloured by the target's light hardness."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = [p for p in pairs if any(p[0] in r and p[1] in r for r in rows)]
    fig, axes = plt.subplots(1, max(len(pairs), 1), figsize=(4.2 * max(len(pairs), 1), 4.0), squeeze=False)
    for ax, (a, b) in zip(axes[0], pairs):
        sel = [r for r in rows if a in r and b in r]
        x = [r[a]["shape"] for r in sel]
        y = [r[b]["shape"] for r in sel]
        sc = ax.scatter(x, y, c=[math.log2(r["hardness"]) for r in sel], cmap="viridis", s=22, vmin=1, vmax=5)
        lo, hi = min(x + y) * 0.9, max(x + y) * 1.05
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        ax.set_xlabel(f"{a} shape RMS [mm]")
        ax.set_ylabel(f"{b} shape RMS [mm]")
        title = f"{b} vs {a}"
        t = (summary or {}).get("tests", {}).get(f"{b}_vs_{a}:shape")
        if t and math.isfinite(t["p_less"]):
            title += f": {100 * t['relative_change_of_means']:+.1f} %, p = {t['p_less']:.2g}"
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    if pairs:
        fig.colorbar(sc, ax=axes[0].tolist(), label="log2 light hardness p")
    return save_figure(fig, path)


def plot_error_maps(model, errors: Mapping[str, torch.Tensor], face_mask_v: torch.Tensor, path: str | Path,
                    width: int = 256, vmax: float | None = None) -> Path:
    """Per-vertex shape error (mean over targets, mm) of each labelled set of fits, drawn on the mean face
    (frontal, colour = error, one shared scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cam = benchmark_camera(model, TargetSettings(width=width))
    vmax = float(vmax if vmax is not None else max(float(torch.quantile(e, 0.98)) for e in errors.values()))
    cmap = matplotlib.colormaps["magma"]
    fig, axes = plt.subplots(1, len(errors), figsize=(3.0 * len(errors), 3.4), squeeze=False)
    for ax, (label, err) in zip(axes[0], errors.items()):
        full = torch.zeros(model.num_vertices)
        full[face_mask_v.cpu()] = err.float()
        colours = torch.tensor(cmap((full / vmax).clamp(0, 1).numpy())[:, :3], dtype=model.dtype)
        colours[~face_mask_v.cpu()] = 0.25
        with torch.no_grad():
            img = render(model.mean, model.faces, colours, ambient_light(3, 1.0, dtype=model.dtype),
                         cam).image[0]
        ax.imshow(img.clamp(0, 1).numpy())
        ax.set_title(f"{label}\nRMS {float(err.square().mean().sqrt()):.2f} mm", fontsize=9)
        ax.axis("off")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=matplotlib.colors.Normalize(0, vmax))
    fig.colorbar(sm, ax=axes[0].tolist(), label="mean per-vertex error [mm]", shrink=0.8)
    return save_figure(fig, path)


# --------------------------------------------------------------------------------------------- the run
def transfer_fingerprint(transfer) -> str:
    """A content hash of a MoMo-PRT regression (its coefficients, kind and basis), not of where it came
    from."""
    h = hashlib.sha256(json.dumps([getattr(transfer, "coefficient_names", None),
                                   getattr(transfer, "kind", None)],
                                  default=str).encode())
    for t in transfer.state_dict().values():
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


#: Fitter options that only change rendering, so not the landmark fit (which renders nothing).
RENDER_OPTIONS = ("full_prt", "illumination", "antialias", "per_pixel", "cull_backfaces", "background",
                  "image_regions", "light_mode")


#: full-PRT re-bake options that joined the typed settings later: hashed only when not at their default,
#: so that runs made before them resume
_LATE_FULL_PRT_OPTIONS = {f.name: f.default for f in fields(FullPRTOptions)
                          if f.name in ("seed", "offset_scale")}


# Fitter options that joined the benchmark's config when it took every FitterOptions field (before, it listed
# only light_mode, per_pixel, antialias, cull_backfaces, image_regions, illumination and full_prt): at their
# defaults they stay out of the settings hash, so runs made before resume.
_LATE_FITTER_OPTIONS = {f.name: f.default for f in fields(FitterOptions)
                        if f.name in ("bands", "num_shape", "num_expression", "num_color", "optimise_focal",
                                      "background", "expression_mode", "coefficient_bound")}


def _hashed_fitter(fitter: Mapping[str, Any]) -> dict:
    out = {k: v for k, v in dict(fitter).items()
           if not (k in _LATE_FITTER_OPTIONS and v == _LATE_FITTER_OPTIONS[k])}
    full = out.get("full_prt")
    if isinstance(full, Mapping):
        out["full_prt"] = {k: v for k, v in full.items()
                           if not (k in _LATE_FULL_PRT_OPTIONS and v == _LATE_FULL_PRT_OPTIONS[k])}
    return out


def _hashed_schedule(schedule) -> dict:
    """``asdict(schedule)`` without stage fields that joined later and are at their default (a stage's own
    ``optimizer``), so that runs made before them resume."""
    out = asdict(schedule)
    out["stages"] = [{k: v for k, v in st.items() if not (k == "optimizer" and v is None)}
                     for st in out["stages"]]
    return out


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def fit_settings_hashes(schedule, loss, fitter: Mapping[str, Any], transfer_info: Mapping[str, Any],
                        methods: Sequence[str], extra: Mapping[str, Any] | None = None) -> dict[str, str]:
    """Per method, a short hash of everything that changes its fit, so that a resumed run refuses cached fits
    made otherwise, and a run copied with only photometric settings changed keeps its landmark fits (and one
    with only a new MoMo-PRT regression keeps all but its MoMo-PRT fits).

    ``extra``: further settings of the photometric fits (loss pixels, albedo basis, resolution, ...)."""
    fitter = _hashed_fitter(fitter)
    lm_schedule, _ = split_schedule(schedule, loss)
    losses = {"loss": repr(loss) + json.dumps(getattr(loss, "weights", {}), sort_keys=True),
              "image_loss": repr(getattr(loss, "image", None)),
              "landmark_loss": [getattr(getattr(loss, "landmarks", None), k,
                                        None) for k in ("robust", "scale")]}
    lm_fitter = {k: v for k, v in dict(fitter).items() if k not in RENDER_OPTIONS}
    landmarks = {"schedule": _hashed_schedule(lm_schedule), **losses, "fitter": lm_fitter}
    hashes = {"mean_shape": "mean_shape", "landmarks": _digest(landmarks)}
    photo = {"schedule": _hashed_schedule(schedule), **losses, "fitter": dict(fitter),
             "extra": dict(extra or {})}
    transfer = {k: transfer_info.get(k) for k in ("coefficients", "kind", "fingerprint")}
    for m in methods:
        hashes[m] = _digest({**photo, "method": m, **({"transfer": transfer} if m == "momo_prt" else {})})
    return hashes


def run_benchmark(
    model,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    targets: TargetSettings | Mapping[str, Any] | None = None,
    benchmark: BenchmarkSettings | Mapping[str, Any] | None = None,
    schedule=None,
    loss=None,
    fitter: Mapping[str, Any] | None = None,
    transfer=None,
    checkpoint: str | None = None,
    train: Mapping[str, Any] | None = None,
    reference_errors: str | Path | None = None,
) -> dict:
    """The independent reconstruction benchmark (issue #11): make (or reuse) the split's Mitsuba targets, fit
    each (landmarks only, then every photometric method from that fit), evaluate, summarise, plot.

    Writes to ``output_dir``: ``fits/<target>/<method>.json|_errors.npy|.png`` (a rerun into the same
    directory resumes without refitting), ``per_target.json``, ``metrics.json``, ``benchmark.md``,
    ``shape_scatter.png``, ``error_maps.png`` and ``vertex_errors.npz`` (mean per-vertex error per method).

    Args:
        model: the morphable model of targets and fits.
        output_dir: the run directory.
        cache_dir: the target cache (``reconstruction_targets/<key>/seed_<n>``) and MoMo-PRT training sets.
        targets: :class:`TargetSettings` (or its fields).
        benchmark: :class:`BenchmarkSettings` (or its fields).
        schedule: the fitting schedule (landmark stages, then photometric stages; see :func:`split_schedule`).
        loss: the :class:`~momoprt_torch.fitting.FitLoss`.
        fitter: further :func:`~momoprt_torch.fitting.fit` options (``image_regions``, ``full_prt``, ...).
        transfer, checkpoint, train: the MoMo-PRT regression (see :func:`ensure_transfer`).
        reference_errors: a ``vertex_errors.npz`` of an earlier run, drawn as "before" rows in the error maps.

    Returns:
        The metrics (``means``, ``tests``, ``goals``, ``by_hardness``, ``noise``, ``table``, ...).
    """
    t_start = time.perf_counter()
    targets = targets if isinstance(targets, TargetSettings) else TargetSettings(**dict(targets or {}))
    bench = benchmark if isinstance(benchmark,
                                    BenchmarkSettings) else BenchmarkSettings(**dict(benchmark or {}))
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    schedule = Schedule.coerce(schedule)
    split_schedule(schedule, loss)  # fail early on a schedule without a photometric stage
    fitter = _with_image_regions(fitter, bench.face_regions)
    face_v = model.region_mask(list(bench.face_regions)).cpu()
    seeds = bench.seeds()
    folders = make_targets(model, targets, seeds, cache_dir, bench.face_regions, bench.progress)
    loaded = [load_target(f, model, targets.width) for f in folders]  # every file checked before any fit
    if bench.fit_width:
        loaded = [downsample_target(t, int(bench.fit_width)) for t in loaded]
    transfer, transfer_info = _benchmark_transfer(model, bench, output_dir, cache_dir, transfer, checkpoint,
                                                  train)
    camera = benchmark_camera(model,
                              targets if not bench.fit_width else replace(targets,
                                                                          width=int(bench.fit_width)))
    fit_model = model
    if bench.fit_albedo:
        fit_model = with_smooth_albedo(model, **dict(bench.fit_albedo))
    extra = {"loss_pixels": bench.loss_pixels, "forehead": bench.forehead, "fit_albedo": bench.fit_albedo}
    if bench.fit_width:  # only when set, so that earlier runs resume
        extra["fit_width"] = int(bench.fit_width)
    if bench.init != "landmarks":
        extra["init"] = bench.init
    shash = fit_settings_hashes(Schedule.coerce(schedule), loss, fitter, transfer_info, bench.methods, extra)
    rows = []
    for tgt in tqdm(loaded, desc=f"benchmark {bench.split}", disable=not bench.progress):
        rows.append(fit_target(fit_model, camera, tgt, output_dir / "fits" / tgt["name"],
                               methods=_target_methods(bench, tgt), transfer=transfer, schedule=schedule,
                               loss=loss, fitter=fitter, face_mask_v=face_v, settings_hashes=shash,
                               save_images=bench.save_images,
                               pixel_mask=loss_pixel_mask(tgt, bench.loss_pixels, bench.forehead),
                               truth_bake_rays=bench.truth_bake_rays,
                               transfer_id=transfer_info.get("fingerprint"), init_from=bench.init))
    summary = summarise_benchmark(rows, bench.methods, bench.alpha)
    summary["size_mode"] = next(iter(size_modes(model, face_v)), None)
    table = benchmark_table(summary, bench.methods)
    fitting = fit_time_totals(rows, ("landmarks", *bench.methods))
    noise = [t["truth"]["render"]["noise_rms"] for t in loaded]
    plots = _benchmark_figures(model, rows, summary, bench.methods, face_v, output_dir, reference_errors)
    metrics = {
        "protocol": "independent",
        "split": bench.split, "seeds": seeds, "num_targets": len(rows),
        "model": model.summary(), "targets": targets.to_dict(), "target_cache": str(Path(folders[0]).parent),
        "benchmark": {k: (list(v) if isinstance(v, tuple) else v) for k, v in bench.__dict__.items()},
        "schedule": [{"name": s.name, "iterations": s.iterations, "lr_scale": s.lr_scale,
                      "weights": s.weights, "optimise": list(s.optimise)} for s in schedule.stages],
        "fitter": fitter, "transfer": transfer_info, "fit_settings_hashes": shash,
        "noise": {"max": float(max(noise)), "median": float(sorted(noise)[len(noise) // 2]),
                  "below_max_noise": bool(max(noise) < targets.max_noise)},
        **summary, "table": table, "plots": plots, "machine": machine_info(),
        "timings": {"total_s": time.perf_counter() - t_start, "fitting": fitting},
    }
    (output_dir / "per_target.json").write_text(json.dumps(rows, indent=1))
    (output_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str))
    (output_dir / "benchmark.md").write_text(_benchmark_report(model, targets, bench, summary, table, noise,
                                                               len(rows), fitting))
    return metrics


def _benchmark_transfer(model, bench: BenchmarkSettings, output_dir: Path, cache_dir, transfer, checkpoint,
                        train) -> tuple[Any, dict]:
    """The MoMo-PRT regression of the fits (given, loaded or trained) and what identifies it."""
    if "momo_prt" not in bench.methods:
        return transfer, {}
    if transfer is None:
        trained = output_dir / "momo_prt_training" / "momoprt.safetensors"
        if not checkpoint and trained.is_file():  # a resumed run keeps the regression it trained
            checkpoint = trained
        transfer, info = ensure_transfer(model, checkpoint, output_dir, cache_dir, train, bench.progress)
    else:
        info = {"given": True}
    if bench.transfer_rank is not None:
        transfer = transfer.compress(int(bench.transfer_rank))
        info["rank"] = int(bench.transfer_rank)
    info.update(coefficients=len(getattr(transfer, "coefficient_names", []) or []),
                kind=getattr(transfer, "kind", None), fingerprint=transfer_fingerprint(transfer))
    return transfer, info


def _target_methods(bench: BenchmarkSettings, target: Mapping[str, Any]) -> list[str]:
    """The methods fitted to ``target``: full PRT only on the first ``full_prt_targets`` of the split (by
    position in the split, so any shard agrees)."""
    position = int(target["truth"]["seed"]) - int(bench.splits[bench.split]["seed"])
    return [m for m in bench.methods
            if m != "full_prt" or bench.full_prt_targets is None or position < int(bench.full_prt_targets)]


def _benchmark_figures(model, rows, summary, methods, face_v, output_dir: Path, reference_errors) -> dict:
    """``vertex_errors.npz`` (per-vertex RMS over the targets, per method), the shape scatter plot and the
    error maps (with "before" rows from ``reference_errors``)."""
    errors = {}
    for name in (*BASELINES, *methods):
        have = [load_vertex_errors(output_dir / "fits" / r["target"], name) for r in rows if name in r]
        if have:
            errors[name] = torch.stack(have).square().mean(0).sqrt()  # RMS over targets, per vertex
    np.savez(output_dir / "vertex_errors.npz", **{k: v.numpy() for k, v in errors.items()})
    maps = dict(errors)
    if reference_errors:
        ref = np.load(reference_errors)
        maps = {**{f"before: {k}": torch.from_numpy(ref[k]) for k in ref.files if k in ("local", "momo_prt")},
                **{f"after: {k}" if k in ("local", "momo_prt") else k: v for k, v in errors.items()}}
    return {"shape_scatter": str(plot_shape_scatter(rows, output_dir / "shape_scatter.png", summary=summary)),
            "error_maps": str(plot_error_maps(model, maps, face_v, output_dir / "error_maps.png"))}


def fit_time_totals(rows: Sequence[Mapping], methods: Sequence[str]) -> dict:
    """How the fits of ``rows`` (from :func:`fit_target`) came about: how many were made by this run and how
    many were read from its folder (made by an earlier or a sharded run), and the wall and CPU minutes of all
    of them summed (each fit's own time, the landmark stage counted once), so that a summary run that
    refits nothing still reports what the fitting cost.

    Example:
        >>> rows = [{"landmarks": {"seconds": 6.0, "cpu_seconds": 5.0}, "local": {"seconds": 54.0,
        ...          "cpu_seconds": 49.0}, "fits_read": ["landmarks"]}]
        >>> fit_time_totals(rows, ["landmarks", "local", "momo_prt"])
        {'fits': 2, 'made': 1, 'read': 1, 'wall_minutes': 1.0, 'cpu_minutes': 0.9}
    """
    fits = [(r[m], m in r.get("fits_read", ())) for r in rows for m in methods if m in r]
    read = sum(was_read for _, was_read in fits)
    return {"fits": len(fits), "made": len(fits) - read, "read": read,
            "wall_minutes": round(sum(f["seconds"] for f, _ in fits) / 60, 2),
            "cpu_minutes": round(sum(f["cpu_seconds"] for f, _ in fits) / 60, 2)}


def _benchmark_report(model, targets: TargetSettings, bench: BenchmarkSettings, summary, table: str,
                      noise: Sequence[float], count: int, fitting: Mapping[str, Any]) -> str:
    """``benchmark.md``: the protocol, the tables and the goals."""
    protocol = (f"Mitsuba targets ({targets.spp} spp, noise max {max(noise):.4f} of white), "
                f"{targets.width} px, "
                f"estimated pose, landmarks + N(0, {targets.landmark_noise_px} px). Shape: RMS over "
                f"{', '.join(bench.face_regions)} after rigid alignment (rotation and translation; "
                "size aligned: a uniform scale too, which leaves out the head's size, which one image at "
                "an unknown distance barely shows); image: RMS on the target's face pixels "
                "(linear); light: sphere under light x mean face albedo. Times: medians per fit (landmark "
                "stage included).")
    made = (f"Fits: {fitting['fits']}, {fitting['made']} made by this run and {fitting['read']} read from "
            f"its folder (made by an earlier or a sharded run); all of them took "
            f"{fitting['wall_minutes']:.1f} min wall and {fitting['cpu_minutes']:.1f} min CPU, summed "
            "over the fits.")
    report = [f"# Reconstruction benchmark ({bench.split}, {count} targets): {model.name}", "", protocol,
              "", made, "", table, "", f"Goals: {summary['goals']}", "",
              "![shape scatter](shape_scatter.png)", "", "![error maps](error_maps.png)", ""]
    return "\n".join(report)
