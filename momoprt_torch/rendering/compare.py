"""Render one face in every shading mode and compare them, as in the paper's Fig. 2.

:func:`render_shading_comparison` is the library side of ``scripts/render.py``: it renders a model
sample with given coefficients, light and pose in the local, MoMo-PRT and full-PRT modes (each when its
transfer is available), writes the images, a side-by-side and a heat map of the RGB difference norm,
and returns a metrics dict.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..io import linear_to_srgb, write_image
from ..metrics import masked_rms
from ..transfer import TransferRegression
from .camera import framing_camera, pose_matrix
from .renderer import render

__all__ = ["difference_norm", "render_shading_comparison", "save_comparison_figure"]

logger = logging.getLogger(__name__)


def difference_norm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-pixel norm of the RGB difference ``(..., H, W)`` (the paper's Fig. 2 (d); max sqrt(3))."""
    return (a - b).norm(dim=-1)


def save_comparison_figure(
    images: dict[str, torch.Tensor], diff: torch.Tensor | None, diff_label: str, path: str | Path,
    mask: torch.Tensor | None = None,
) -> Path:
    """A matplotlib figure: every mode's sRGB image side by side, then the difference heat map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(images) + (diff is not None)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.4), squeeze=False)
    for ax, (name, img) in zip(axes[0], images.items()):
        ax.imshow(img.detach().cpu().clamp(0, 1).numpy())
        ax.set_title(name)
        ax.axis("off")
    if diff is not None:
        ax = axes[0][-1]
        d = diff.detach().cpu().numpy()
        if mask is not None:
            d = np.where(mask.cpu().numpy(), d, np.nan)
        im = ax.imshow(d, cmap="inferno", vmin=0.0,
                       vmax=max(float(np.nanmax(d)) if np.isfinite(d).any() else 0.0, 1e-6))
        ax.set_title(f"|diff| {diff_label}")
        ax.axis("off")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _posed_face(model, coefficients: Mapping[str, torch.Tensor], pose: Mapping | None,
                camera: Mapping | None, width: int, height: int | None):
    """Vertices, albedo and normals (each ``(1, V, 3)``) of the comparison's face, and the camera framing
    it in the given model-to-world pose (rotated about the shape's centre, so the face stays in view)."""
    dtype = model.dtype
    with torch.no_grad():
        vertices = model(coefficients.get("shape"), coefficients.get("expression"))[:1]
        albedo = model.albedo(coefficients.get("color"), clamp=True)[:1]
        normals = model.vertex_normals(vertices)
    cam = framing_camera(vertices[0], width, height, **dict(camera or {}))
    pose = dict(pose or {})
    aa = torch.as_tensor(pose.get("axis_angle", (0.0, 0.0, 0.0)), dtype=dtype).reshape(1, 3)
    tr = torch.as_tensor(pose.get("translation", (0.0, 0.0, 0.0)), dtype=dtype).reshape(1, 3)
    if bool((aa != 0).any()) or bool((tr != 0).any()):
        centre = (vertices[0].amin(0) + vertices[0].amax(0)) / 2
        r, _ = pose_matrix(aa, tr)
        cam = cam.with_pose(aa, (tr[0] + centre - r[0] @ centre).unsqueeze(0))
    return vertices, albedo, normals, cam


def _mode_transfer(mode: str, model, coefficients: Mapping[str, torch.Tensor], vertices, normals, light,
                   momo_prt_checkpoint: str | None, full_prt: Mapping | None, bake_fn: Callable | None):
    """``(transfer or None, {"transfer_vertices", "seconds"})`` of one shading mode, or why it is
    skipped (a message)."""
    dtype = model.dtype
    if mode == "local":
        return None, {}
    if mode == "momo_prt":
        if not momo_prt_checkpoint:
            return "no momo_prt checkpoint given (momo_prt.checkpoint=...)"
        t0 = time.perf_counter()
        reg = TransferRegression.load(momo_prt_checkpoint, model=model)
        shape = coefficients.get("shape")
        shape = shape if shape is not None else torch.zeros(1, 0, dtype=dtype)
        with torch.no_grad():
            t = reg(reg.theta_from_coefficients(shape, coefficients.get("expression")))
        return t, {"transfer_vertices": reg.vertex_index, "seconds": time.perf_counter() - t0}
    fn = bake_fn
    if fn is None:
        try:  # lazy on purpose: full PRT is skipped (logged) if the bake is unavailable (bake_fn)
            from ..prt import bake_transfer as fn
        except (ImportError, AttributeError) as exc:
            return f"momoprt_torch.prt.bake_transfer unavailable ({exc})"
    t0 = time.perf_counter()
    res = fn(vertices[0], model.faces, normals[0], bands=math.isqrt(light.shape[-2]), **dict(full_prt or {}))
    t = res.transfer if hasattr(res, "transfer") else res
    return t.to(dtype), {"transfer_vertices": getattr(res, "vertex_index", None),
                         "seconds": time.perf_counter() - t0}


#: the pairs compared, in order; the first present is the figure's difference (the paper's Fig. 2 (d):
#: MoMo-PRT against full PRT)
_PAIRS = (("momo_prt", "full_prt"), ("local", "full_prt"), ("local", "momo_prt"))


def _differences(images: Mapping[str, torch.Tensor], srgb: Mapping[str, torch.Tensor], mask, metrics: dict):
    """Add ``<a>_vs_<b>`` metrics for every pair of :data:`_PAIRS` rendered; return the first pair's
    difference-norm image and label (``None, ""`` without a pair)."""
    diff, label = None, ""
    for a, b in _PAIRS:
        if a in images and b in images:
            d = difference_norm(srgb[a], srgb[b])
            m = mask if mask is not None else torch.ones_like(d, dtype=torch.bool)
            # RMS on the linear images, like every other error of the package; the difference norms are
            # of the displayed (sRGB) images, as the paper's Fig. 2 (d) shows them
            rms = masked_rms(images[a], images[b], m) if bool(m.any()) else 0.0
            metrics[f"{a}_vs_{b}"] = {
                "rms_relative": rms,  # RGB RMS over the face, linear, relative to white = 1
                "mean_norm": float(d[m].mean()) if bool(m.any()) else 0.0,
                "max_norm": float(d.max()),
            }
            if diff is None:
                diff, label = d, f"{a} - {b}"
    return diff, label


def render_shading_comparison(
    model,
    light: torch.Tensor,
    output_dir: str | Path,
    *,
    coefficients: dict[str, torch.Tensor] | None = None,
    pose: dict[str, Sequence[float]] | None = None,
    camera: dict[str, Any] | None = None,
    width: int = 256,
    height: int | None = None,
    modes: Sequence[str] = ("local", "momo_prt", "full_prt"),
    momo_prt_checkpoint: str | None = None,
    full_prt: dict[str, Any] | None = None,
    per_pixel: bool = True,
    antialias: bool = False,
    cull_backfaces: bool = False,
    background: float | Sequence[float] = 0.0,
    bake_fn: Callable | None = None,
) -> dict[str, Any]:
    """Render a face in each shading mode and write the Fig. 2-style comparison.

    Args:
        model: a :class:`~momoprt_torch.MorphableModel`.
        light: ``(K, 3)`` SH light in model space.
        output_dir: where images go (created).
        coefficients: ``{"shape", "expression", "color"}`` tensors ``(1, K')`` (missing: zero/mean).
        pose: ``{"axis_angle": [3], "translation": [3]}`` model-to-world pose (the light stays in
            model space, as the transfer is baked there).
        camera: keyword arguments of :func:`face_camera` (``distance``, ``field_of_view_mm``, ``yaw_degrees``,
            ...); the target defaults to the centre of the shape.
        width, height: image size.
        modes: any of ``"local"``, ``"momo_prt"``, ``"full_prt"``.
        momo_prt_checkpoint: a :class:`~momoprt_torch.transfer.TransferRegression` checkpoint; without it
            ``momo_prt`` is skipped (logged).
        full_prt: keyword arguments of :func:`momoprt_torch.prt.bake_transfer` (``num_rays``, ``kind``, ...).
        per_pixel, antialias, cull_backfaces, background: renderer settings.
        bake_fn: the bake function (default ``momoprt_torch.prt.bake_transfer``; full PRT is skipped
            with a log line when it is unavailable).

    Returns:
        Metrics: per-mode render and transfer seconds, RMS differences relative to white (as the
        paper's Fig. 3) and mean / max difference norms, the files written, the skipped modes.
    """
    out_dir = Path(output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    coefficients = dict(coefficients or {})
    dtype = model.dtype
    vertices, albedo, normals, cam = _posed_face(model, coefficients, pose, camera, width, height)
    bg = float(background) if isinstance(background, (int, float)) else torch.as_tensor(background,
                                                                                        dtype=dtype)
    settings = {"per_pixel": per_pixel, "antialias": antialias, "cull_backfaces": cull_backfaces,
                "background": bg}

    transfers: dict[str, tuple[Any, dict]] = {}
    metrics: dict[str, Any] = {"modes": {}, "skipped": {}, "files": [], "width": width,
                               "height": height or width}
    for mode in modes:
        if mode not in ("local", "momo_prt", "full_prt"):
            raise ValueError(f"modes: unknown shading mode {mode!r}; expected local, momo_prt or full_prt")
        got = _mode_transfer(mode, model, coefficients, vertices, normals, light, momo_prt_checkpoint,
                             full_prt, bake_fn)
        if isinstance(got, str):
            logger.info("skipping %s: %s", mode, got)
            metrics["skipped"][mode] = got
        else:
            transfers[mode] = got

    images: dict[str, torch.Tensor] = {}
    mask = None
    for mode, (t, extra) in transfers.items():
        t0 = time.perf_counter()
        with torch.no_grad():
            out = render(vertices, model.faces, albedo, light, cam, shading=mode, transfer=t, normals=normals,
                         transfer_vertices=extra.get("transfer_vertices"), **settings)
        dt = time.perf_counter() - t0
        img = out.image[0]
        mask = out.mask[0]
        images[mode] = img
        for ext in ("png", "exr"):
            metrics["files"].append(str(write_image(out_dir / f"{mode}.{ext}", img)))
        metrics["modes"][mode] = {"render_seconds": dt, "transfer_seconds": extra.get("seconds", 0.0)}

    srgb = {m: linear_to_srgb(img) for m, img in images.items()}
    if srgb:
        side = torch.cat(list(srgb.values()), dim=1)
        metrics["files"].append(str(write_image(out_dir / "side_by_side.png", side, linear=False)))
    diff, label = _differences(images, srgb, mask, metrics)
    if diff is not None:
        metrics["files"].append(str(write_image(out_dir / "difference.exr", diff.unsqueeze(-1))))
    fig = save_comparison_figure(srgb, diff, label, out_dir / "comparison.png", mask)
    metrics["files"].append(str(fig))
    metrics["rendered"] = list(images)
    return metrics
