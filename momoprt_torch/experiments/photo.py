"""Fitting one image, a photograph or a synthetic target: the library side of ``scripts/fit.py``.

* :func:`load_photo` reads any image OpenImageIO reads (sRGB decoded to linear) and its landmark file
  (JSON or iBUG ``.pts``); :func:`astronaut_target` is scikit-image's real portrait
  (``skimage.data.astronaut()``) with the 68 hand-placed landmarks shipped in ``momoprt_torch/data``.
* :func:`synthetic_target` renders random model coefficients (full PRT by default, with a bake of the
  exact shape) and keeps the truth, so the fit's shape / texture / light errors can be measured.
* :func:`write_fit_outputs` writes what a user wants to look at: fitted parameters (JSON), the
  reconstruction (PNG + EXR), an overlay (reconstruction over the target, with landmarks), an error
  heat map, the fitted mesh (PLY and OBJ via trimesh), the loss curves, and the paper's Fig. 5 view:
  the fitted albedo on the *mean* shape under ambient light, which shows what the texture had to explain.
* :func:`run_fit` does all of it for one or several shading modes (``local``, ``momo_prt``,
  ``full_prt``) and writes a side-by-side ``comparison.png`` (target, fits, Fig. 5 views, as in the
  paper's Fig. 4 and 5).
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import kornia.geometry.transform as kt
import numpy as np
import torch

from ..checks import check_number, check_tensor
from ..fitting import check_landmarks, default_camera, detect_landmarks, fit, read_landmarks
from ..fitting.albedo import delit_albedo, mirror_vertices
from ..fitting.export import albedo_texture, write_obj, write_ply
from ..fitting.landmarks import landmark_face_mask
from ..fitting.layers import fit_transfer, light_envmap, light_sphere, shading_layers, vertex_ao
from ..io import linear_to_srgb, read_image, srgb_to_linear, write_image
from ..mesh import vertex_normals
from ..metrics import masked_rms
from ..plotting import save_figure
from ..prt import bake_transfer
from ..rendering import face_camera, interpolate, render
from ..rendering.shading import SHADING_MODES
from ..sh import ambient_light, light_preset
from .reconstruction import albedo_error, shape_error, sphere_light_error
from .training import ensure_transfer

__all__ = [
    "ASTRONAUT_LANDMARKS",
    "albedo_view",
    "astronaut_target",
    "comparison_figure",
    "crop_box",
    "crop_target",
    "landmark_error",
    "layers_figure",
    "load_photo",
    "photo_camera",
    "prepare_photo",
    "resize_target",
    "run_fit",
    "srgb_array",
    "synthetic_target",
    "write_fit_outputs",
    "write_layers",
]

log = logging.getLogger(__name__)

SHADING_NAMES = {"local": "local illumination", "momo_prt": "MoMo-PRT (self-shadowing)",
                 "full_prt": "full PRT"}
SHADING_SHORT = {"local": "local", "momo_prt": "MoMo-PRT", "full_prt": "full PRT"}
ASTRONAUT_LANDMARKS = Path(__file__).resolve().parents[1] / "data" / "astronaut_landmarks.json"


# --------------------------------------------------------------------------------------------- targets
def load_photo(path: str | Path, landmarks: str | Path | None = None, linear: bool | None = None) -> dict:
    """An image file (any OpenImageIO format) and optional landmark file as a fitting target.

    Args:
        path: the image. 8-bit / 16-bit formats are sRGB-decoded to linear; float formats (EXR, HDR)
            are taken as linear.
        landmarks: ``.json`` or ``.pts`` (iBUG 68), see :func:`~momoprt_torch.fitting.read_landmarks`.
        linear: force decoding (``True``) or not (``False``); default by format.

    Returns:
        ``{"image": (H, W, 3) linear, "landmarks": (68, 2) | None, "visible": (68,) | None, "name"}``.
    """
    img = read_image(path, linear=True if linear is None else bool(linear))
    if img.shape[-1] == 1:
        img = img.expand(-1, -1, 3)
    img = img[..., :3].contiguous()
    lm = vis = None
    if landmarks:
        lm, vis = read_landmarks(landmarks)
    return {"image": img.clamp_min(0.0), "landmarks": lm, "visible": vis, "name": Path(path).stem}


def astronaut_target() -> dict:
    """``skimage.data.astronaut()`` (sRGB -> linear, 512 x 512) with the shipped hand-placed landmarks."""
    from skimage import data

    img = torch.from_numpy(np.asarray(data.astronaut(), dtype=np.float32) / 255.0)
    lm, vis = read_landmarks(ASTRONAUT_LANDMARKS)
    return {"image": srgb_to_linear(img[..., :3]), "landmarks": lm, "visible": vis, "name": "astronaut"}


def crop_box(
    landmarks: torch.Tensor, size: tuple[int, int], margin: float = 0.6
) -> tuple[int, int, int, int]:
    """A square ``(x0, y0, x1, y1)`` pixel box around the finite landmarks, enlarged by ``margin`` x
    their extent on every side and clipped to the ``(H, W)`` image."""
    ok = torch.isfinite(landmarks).all(-1)
    if int(ok.sum()) < 2:
        raise ValueError("crop_box: need at least 2 finite landmarks")
    p = landmarks[ok]
    lo, hi = p.amin(0), p.amax(0)
    centre = (lo + hi) / 2
    half = float((hi - lo).max()) * (0.5 + margin)
    h, w = size
    half = min(half, w / 2, h / 2)
    x0 = round(min(max(float(centre[0]) - half, 0), w - 2 * half))
    y0 = round(min(max(float(centre[1]) - half, 0), h - 2 * half))
    side = round(2 * half)
    return x0, y0, min(x0 + side, w), min(y0 + side, h)


def crop_target(image: torch.Tensor, landmarks: torch.Tensor | None,
                box: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Crop ``(H, W, 3)`` to ``box = (x0, y0, x1, y1)`` (pixels, end exclusive) and shift the landmarks."""
    check_tensor(image, ("H", "W", 3), "image")
    x0, y0, x1, y1 = (int(v) for v in box)
    if not (0 <= x0 < x1 <= image.shape[1] and 0 <= y0 < y1 <= image.shape[0]):
        raise ValueError(f"crop box {tuple(box)} is not inside the {image.shape[1]}x{image.shape[0]} image")
    out = image[y0:y1, x0:x1].contiguous()
    if landmarks is not None:
        landmarks = landmarks - torch.tensor([x0, y0], dtype=landmarks.dtype)
    return out, landmarks


def resize_target(image: torch.Tensor, landmarks: torch.Tensor | None,
                  width: int | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Resize ``(H, W, 3)`` to ``width`` columns (aspect kept; kornia, antialiased) and scale landmarks.

    Landmarks are continuous pixel coordinates (pixel ``u`` spans ``[u, u + 1)``), so they scale with
    the image size exactly.
    """
    check_tensor(image, ("H", "W", 3), "image")
    width = check_number(width, "width", minimum=1, integer=True, allow_none=True)
    h, w = image.shape[:2]
    if width is None or width == w:
        return image, landmarks

    nw = int(width)
    nh = max(1, round(h * nw / w))
    out = kt.resize(image.permute(2, 0, 1).unsqueeze(0), (nh, nw), antialias=True)[0].permute(1, 2, 0)
    if landmarks is not None:
        scale = torch.tensor([nw / w, nh / h], dtype=landmarks.dtype)
        landmarks = landmarks * scale
    return out.clamp_min(0.0).contiguous(), landmarks


def prepare_photo(
    tgt: Mapping[str, Any],
    *,
    width: int | None = 256,
    crop: str | Sequence[int] | None = None,
    crop_margin: float = 0.6,
    face: int | str | None = None,
    detector: str = "hog",
    upsample: int = 1,
) -> dict:
    """A photograph ready to fit: landmarks (the given ones, else detected), crop and resize.

    Args:
        tgt: ``{"image": (H, W, 3) linear, "landmarks": (68, 2) | None, "visible", "name"}`` (as
            :func:`load_photo` returns).
        width: fitting resolution (columns after the crop).
        crop: ``"auto"`` (a square around the landmarks), ``[x0, y0, x1, y1]``, ``"none"``, or ``None``:
            auto when the landmarks were detected, the whole image when they were given.
        crop_margin: margin of the auto crop, as a fraction of the landmarks' extent.
        face, detector, upsample: :func:`~momoprt_torch.fitting.detect_landmarks` options (one face;
            ``face="all"`` is a folder run's business).

    Returns:
        ``image``, ``landmarks``, ``visible`` (fitting resolution), ``name``, ``detected`` (bool),
        ``box`` (detector box, original pixels, or ``None``), ``crop`` (``[x0, y0, x1, y1]`` or
        ``None``), ``scale`` (fitting pixels per original pixel), ``original_landmarks``.

    Raises:
        NoFaceError: no landmarks given and no face found.
    """
    image, lms, vis = tgt["image"], tgt.get("landmarks"), tgt.get("visible")
    detected, box = False, None
    if lms is None:
        if face == "all":
            raise ValueError("face='all': fit every face with a folder run (target.images) or pick one face")
        pts, vis_d, boxes = detect_landmarks(image, face=face, detector=detector, upsample=upsample)
        lms, vis, box, detected = pts[0], vis_d[0], boxes[0].tolist(), True
    original = lms.clone()
    if crop is None:
        crop = "auto" if detected else None
    if crop == "auto":
        crop = crop_box(lms, tuple(image.shape[:2]), float(crop_margin))
    elif crop == "none":
        crop = None
    if crop:
        crop = [int(v) for v in crop]
        image, lms = crop_target(image, lms, crop)
    cols = image.shape[1]
    image, lms = resize_target(image, lms, width)
    return {"image": image, "landmarks": lms, "visible": vis, "name": tgt.get("name", "photo"),
            "detected": detected, "box": box, "crop": crop, "scale": image.shape[1] / cols,
            "original_landmarks": original}


def synthetic_target(
    model,
    camera,
    *,
    seed: int = 1,
    sigma: float = 1.0,
    shading: str = "full_prt",
    light: str | torch.Tensor = "side",
    num_rays: int = 1024,
    kind: str = "matrix",
    transfer=None,
    noise: float = 0.0,
    pose: Mapping[str, Sequence[float]] | None = None,
    face_regions: Sequence[str] = ("face",),
) -> dict:
    """Render random model coefficients as a fitting target and keep the truth.

    Args:
        model: the morphable model.
        camera: the camera (its size is the image size).
        seed, sigma: the coefficients are ``model.sample(Generator(seed), sigma=sigma)``.
        shading: ``"full_prt"`` (bake of the exact shape, all vertices), ``"momo_prt"`` (needs
            ``transfer``) or ``"local"``.
        light: SH light preset name or ``(K, 3)``.
        num_rays, kind: the full-PRT bake.
        noise: standard deviation of Gaussian pixel noise added (linear units).
        pose: ``axis_angle`` / ``translation`` of the head.
        face_regions: regions of the truth's face mask.

    Returns:
        ``image (H, W, 3)``, ``landmarks (68, 2)`` (the projected model landmarks, NaN where the model
        has none), ``visible (68,)``, ``truth`` (coefficients, vertices, albedo, light, pose, face
        vertex mask, face pixel mask), ``name``.
    """
    dt = model.dtype
    gen = torch.Generator().manual_seed(int(seed))
    c = model.sample(gen, batch=1, sigma=float(sigma))
    light_t = light_preset(light, dtype=dt) if isinstance(light, str) else torch.as_tensor(light, dtype=dt)
    bands = math.isqrt(light_t.shape[0])
    pose = dict(pose or {})
    aa = torch.as_tensor(pose.get("axis_angle", (0.0, 0.0, 0.0)), dtype=dt)
    tr = torch.as_tensor(pose.get("translation", (0.0, 0.0, 0.0)), dtype=dt)
    cam = camera.with_pose(aa, tr)
    verts = model(c["shape"], c["expression"])
    albedo = model.albedo(c["color"])
    kw: dict[str, Any] = {}
    if shading == "full_prt":
        baked = bake_transfer(verts[0].detach().cpu(), model.faces.cpu(), bands=bands, kind=kind,
                              num_rays=int(num_rays), progress=False, return_ao=False)
        kw = {"transfer": baked.transfer.to(dt)}
    elif shading == "momo_prt":
        if transfer is None:
            raise ValueError("synthetic_target: shading='momo_prt' needs a TransferRegression (transfer=)")
        kw = {"transfer": transfer, "theta": transfer.theta_from_coefficients(c["shape"], c["expression"])}
    out = render(verts, model.faces, albedo, light_t, cam, shading=shading, **kw)
    img = out.image[0]
    if noise:
        img = img + float(noise) * torch.randn(img.shape, generator=gen, dtype=torch.float64).to(dt)
    face_v = model.region_mask(list(face_regions))
    face_px = (interpolate(face_v.to(dt).reshape(-1, 1), out.fragments)[0, ..., 0] > 0.5) & out.mask[0]
    lm = cam.project_points(verts[:, model.landmarks.clamp_min(0)])[0]
    exists = model.landmarks >= 0
    lm = torch.where(exists[:, None], lm, torch.full_like(lm, float("nan")))
    truth = {"coefficients": {k: v.detach() for k, v in c.items()}, "vertices": verts[0].detach(),
             "albedo": albedo[0].detach(), "light": light_t, "pose": {"axis_angle": aa, "translation": tr},
             "face_vertices": face_v, "face_pixels": face_px, "shading": shading}
    return {"image": img.clamp_min(0.0).detach(), "landmarks": lm.detach(), "visible": exists, "truth": truth,
            "name": f"synthetic_{shading}_seed{seed}"}


# --------------------------------------------------------------------------------------------- outputs
def albedo_view(model, albedo: torch.Tensor, width: int, height: int | None = None,
                background: float = 1.0) -> torch.Tensor:
    """The paper's Fig. 5 view: ``(V, 3)`` albedo on the model's mean shape, frontal, under ambient light
    of radiance 1 with local shading (an unshadowed surface then shows exactly its albedo).

    Returns ``(H, W, 3)`` linear.
    """
    check_tensor(albedo, (model.num_vertices, 3), "albedo")
    cam = default_camera(model, width, height)
    out = render(model.mean, model.faces, albedo.to(model.dtype), ambient_light(3, dtype=model.dtype), cam,
                 antialias=True, background=background)
    return out.image[0].detach()


def srgb_array(img: torch.Tensor):
    """A linear image as a clamped sRGB numpy array (for matplotlib)."""
    return linear_to_srgb(img.detach().cpu().float().clamp(0, 1)).numpy()


def _composite(target: torch.Tensor, render: torch.Tensor, weight: torch.Tensor,
               alpha: float = 1.0) -> torch.Tensor:
    w = (alpha * weight.clamp(0, 1)).unsqueeze(-1).to(target.dtype)
    return target * (1 - w) + render.to(target.dtype) * w


def _loss_plot(history: dict, stages: list[dict], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    n = len(history.get("stage", []))
    for key, vals in history.items():
        if key in ("stage", "seconds") or not any(math.isfinite(v) and v > 0 for v in vals):
            continue
        ax.semilogy(range(n), [v if math.isfinite(v) and v > 0 else float("nan") for v in vals], label=key,
                    lw=1.8 if key == "total" else 1.0)
    st = history.get("stage", [])
    for i in range(1, n):
        if st[i] != st[i - 1]:
            ax.axvline(i, color="k", ls="--", lw=0.8)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss term (unweighted)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _overlay_plot(target: torch.Tensor, result, target_landmarks: torch.Tensor | None, path: Path,
                  title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    comp = _composite(target, result.image[0], result.mask[0].float(), alpha=0.6)
    h, w = target.shape[:2]
    fig, ax = plt.subplots(figsize=(5.0, 5.0 * h / w))
    ax.imshow(srgb_array(comp), extent=(0, w, h, 0))
    if target_landmarks is not None:
        t = target_landmarks.detach().cpu()
        ax.scatter(t[:, 0], t[:, 1], s=9, c="lime", label="target landmarks")
    p = result.landmarks[0].detach().cpu()
    ax.scatter(p[:, 0], p[:, 1], s=9, c="red", marker="x", label="fitted model landmarks")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _error_plot(err: torch.Tensor, valid: torch.Tensor, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e = np.where(valid.cpu().numpy(), err.detach().cpu().numpy(), np.nan)
    vmax = float(np.nanpercentile(e, 99)) if np.isfinite(e).any() else 1.0
    fig, ax = plt.subplots(figsize=(5.0, 4.4))
    im = ax.imshow(e, cmap="inferno", vmin=0.0, vmax=max(vmax, 1e-6))
    ax.axis("off")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="|RGB difference| (linear)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_mesh(path: Path, vertices: torch.Tensor, faces: torch.Tensor,
               albedo: torch.Tensor | None = None) -> Path:
    """A PLY or OBJ (by extension) of the fitted shape in model space (mm), vertex colours = sRGB albedo."""
    colors = None
    if albedo is not None:
        colors = (np.clip(srgb_array(albedo), 0, 1) * 255).round().astype(np.uint8)
        colors = np.concatenate([colors, np.full((colors.shape[0], 1), 255, np.uint8)], 1)
    import trimesh  # lazy: ~1.8 s to import, for the mesh export only

    mesh = trimesh.Trimesh(vertices.detach().cpu().double().numpy(), faces.cpu().numpy(),
                           vertex_colors=colors, process=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(str(path))
    return path


def fit_metrics(result, target: torch.Tensor, truth: Mapping[str, Any] | None = None) -> dict:
    """Image error of the fit (on its face pixels, and on the truth's when known) and, for synthetic
    targets, the shape / texture / illumination errors of :mod:`.reconstruction`."""
    weight = result.image_weight[0] > 0.5
    out = {"image_rms_fit_face": masked_rms(result.image[0], target, weight),
           "final_loss": result.final_loss, "timings": result.timings}
    if truth is not None:
        fv = truth["face_vertices"]
        out.update({
            "shape_rms_mm": shape_error(result.vertices[0], truth["vertices"], fv),
            "texture_rms": albedo_error(result.albedo[0], truth["albedo"], fv),
            "illumination_rms": sphere_light_error(result.light[0], truth["light"]),
            "image_rms": masked_rms(result.image[0], target, truth["face_pixels"]),
        })
    return out


def write_layers(out_dir: str | Path, result, model, target: torch.Tensor, *, transfer=None,
                 layers: Mapping[str, Any] | None = None, albedo: Mapping[str, Any] | None = None,
                 full_prt: Mapping[str, Any] | None = None,
                 image_regions: Sequence[str] | None = None) -> dict:
    """The layers of one fit (``out_dir/layers/``, each as linear EXR and sRGB PNG), the de-lit albedo, and
    the meshes ``mesh.obj`` (UVs + packed albedo texture when the model has UVs) and ``mesh.ply`` (sRGB
    vertex colours + per-vertex ``ao``).

    Args:
        result: a single-image :class:`~momoprt_torch.fitting.FitResult`.
        transfer: the TransferRegression of a ``momo_prt`` fit.
        layers: ``enabled``, ``envmap_height``, ``sphere_size``, ``texture_size`` (px per UDIM tile),
            ``ao_rays`` (embree rays per vertex for the PLY's AO; 0 = none).
        albedo: de-lit albedo options: ``delight`` (bool), ``regions``, ``smoothness``, ``prior_weight``,
            ``mirror``, ``mirror_weight`` (see :func:`~momoprt_torch.fitting.albedo.delit_albedo`).
        full_prt: bake options of a ``full_prt`` fit's transfer (the fitter's).

    Returns:
        ``{"delit": bool, "delit_pixels": int, "seen_vertices": int, "albedo": (V, 3) used for the meshes,
        "delit_albedo": (V, 3) | None, "ao": (V,) | None}`` (tensors are not written to JSON).
    """
    lo = dict(layers or {})
    ao_opts = dict(albedo or {})
    out = Path(out_dir)
    ldir = out / "layers"
    ldir.mkdir(parents=True, exist_ok=True)
    verts, alb, light = result.vertices[:1], result.albedo[:1], result.light[0]
    t = fit_transfer(model, result.shape[:1], result.expression[:1], result.shading, transfer, verts,
                     full_prt)
    lay = shading_layers(verts, model.faces, alb, light, result.camera, t)
    info: dict[str, Any] = {"delit": False, "delit_albedo": None}
    if ao_opts.get("delight", True):
        regions = ao_opts.get("regions") or image_regions
        r = delit_albedo(target.to(verts.dtype), verts[0], model.faces, result.camera, light, t,
                         vertex_weight=None if not regions
                         else model.region_mask(list(regions)).to(verts.dtype),
                         smoothness=float(ao_opts.get("smoothness", 0.3)),
                         prior_weight=float(ao_opts.get("prior_weight", 0.01)),
                         mirror=mirror_vertices(model.mean) if ao_opts.get("mirror", True) else None,
                         mirror_weight=float(ao_opts.get("mirror_weight", 1.0)))
        delit = r["albedo"]
        dl = shading_layers(verts, model.faces, delit, light, result.camera, t)
        lay["albedo_delit"], lay["render_delit"] = dl["albedo"], dl["render"]
        info.update(delit=True, delit_pixels=int(r["pixels"]),
                    seen_vertices=int((r["confidence"] > 0.5).sum()), delit_albedo=delit)
    for name, img in lay.items():
        if name == "mask":
            continue
        write_image(ldir / f"{name}.png", img[0])
        write_image(ldir / f"{name}.exr", img[0])
    sphere = light_sphere(light, int(lo.get("sphere_size", 128)))
    env = light_envmap(light, int(lo.get("envmap_height", 64)))
    for name, img in (("light_sphere", sphere), ("light_envmap", env)):
        write_image(ldir / f"{name}.png", img)
        write_image(ldir / f"{name}.exr", img)
    mesh_albedo = info["delit_albedo"] if info["delit"] else alb[0]
    ao = vertex_ao(verts[0], model.faces, int(lo["ao_rays"])) if int(lo.get("ao_rays", 256)) > 0 else None
    write_ply(out / "mesh.ply", verts[0], model.faces, mesh_albedo, ao, vertex_normals(verts, model.faces)[0])
    has_uv = model.uv.shape[0] > 0 and bool((model.face_uv >= 0).all())
    if has_uv:
        tex, packed, tiles = albedo_texture(mesh_albedo, model.faces, model.uv, model.face_uv,
                                            int(lo.get("texture_size", 512)))
        write_obj(out / "mesh.obj", verts[0], model.faces, packed, model.face_uv, tex)
        info["texture_tiles"] = tiles
    else:
        write_obj(out / "mesh.obj", verts[0], model.faces, albedo=mesh_albedo)
    info.update(albedo=mesh_albedo, ao=ao)
    return info


def write_fit_outputs(result, model, target: torch.Tensor, out_dir: str | Path, *,
                      target_landmarks: torch.Tensor | None = None, truth: Mapping[str, Any] | None = None,
                      title: str = "", transfer=None, layers: Mapping[str, Any] | None = None,
                      albedo: Mapping[str, Any] | None = None, full_prt: Mapping[str, Any] | None = None,
                      image_regions: Sequence[str] | None = None) -> dict:
    """Write every artefact of one fit into ``out_dir``; returns ``(metrics, info)``: the metrics (also in
    ``parameters.json``) and :func:`write_layers`' info (the de-lit albedo, the AO).

    Files: ``parameters.json``, ``reconstruction.png/.exr``, ``overlay.png``, ``error_map.png/.exr``,
    ``mesh.ply`` (vertex colours + ``ao``), ``mesh.obj`` (UVs + ``mesh_albedo.png`` texture, or vertex
    colours), ``loss_curve.png``, ``albedo_mean_shape.png/.exr`` (Fig. 5 view), and ``layers/`` (see
    :func:`write_layers`; skipped with ``layers={"enabled": False}``, then the meshes carry the fitted
    albedo and no AO). The de-lit albedo, when computed, is also shown on the mean shape
    (``albedo_delit_mean_shape.png/.exr``) and is what the meshes carry.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    title = title or result.shading
    img = result.image[0]
    write_image(out / "reconstruction.png", img)
    write_image(out / "reconstruction.exr", img)
    _overlay_plot(target, result, target_landmarks, out / "overlay.png",
                  f"{title}: reconstruction over target")
    err = (img - target.to(img.dtype)).norm(dim=-1)
    valid = result.mask[0] | (truth["face_pixels"] if truth is not None else torch.zeros_like(result.mask[0]))
    _error_plot(err, valid, out / "error_map.png", f"{title}: error (covered pixels)")
    write_image(out / "error_map.exr", torch.where(valid, err, torch.zeros_like(err)).unsqueeze(-1))
    info: dict[str, Any] = {"delit": False, "delit_albedo": None}
    if dict(layers or {}).get("enabled", True):
        info = write_layers(out, result, model, target, transfer=transfer, layers=layers, albedo=albedo,
                            full_prt=full_prt, image_regions=image_regions)
    else:
        write_ply(out / "mesh.ply", result.vertices[0], model.faces, result.albedo[0])
        write_obj(out / "mesh.obj", result.vertices[0], model.faces, albedo=result.albedo[0])
    _loss_plot(result.history, result.stages, out / "loss_curve.png", f"{title}: loss terms")
    view = albedo_view(model, result.albedo[0], target.shape[1], target.shape[0])
    write_image(out / "albedo_mean_shape.png", view)
    write_image(out / "albedo_mean_shape.exr", view)
    if info["delit"]:
        view = albedo_view(model, info["delit_albedo"], target.shape[1], target.shape[0])
        write_image(out / "albedo_delit_mean_shape.png", view)
        write_image(out / "albedo_delit_mean_shape.exr", view)
    metrics = fit_metrics(result, target, truth)
    metrics["landmark_error_px"] = landmark_error(result.landmarks[0], target_landmarks)
    if info["delit"]:
        metrics.update(delit_pixels=info["delit_pixels"], delit_seen_vertices=info["seen_vertices"])
        if truth is not None:
            metrics["delit_texture_rms"] = albedo_error(info["delit_albedo"], truth["albedo"],
                                                        truth["face_vertices"])
    params = {**result.to_dict(), "metrics": metrics}
    (out / "parameters.json").write_text(json.dumps(params, indent=1, default=float))
    return metrics, info


def landmark_error(fitted: torch.Tensor, target: torch.Tensor | None) -> float | None:
    """Mean pixel distance between the fitted model's projected landmarks ``(68, 2)`` and the target's
    (finite pairs only; ``None`` without targets)."""
    if target is None:
        return None
    d = (fitted.detach().cpu().double() - target.detach().cpu().double()).norm(dim=-1)
    d = d[torch.isfinite(d)]
    return float(d.mean()) if d.numel() else None


def comparison_figure(target: torch.Tensor, results: Mapping[str, Any], model, path: str | Path,
                      target_landmarks: torch.Tensor | None = None, title: str = "",
                      delit: Mapping[str, torch.Tensor | None] | None = None) -> Path:
    """The paper's Fig. 4 / 5 side by side: top row the target and each fit (composited over the target
    on the fitted face), second row the landmarks and each fit's albedo on the mean shape (Fig. 5), and,
    given ``delit`` (``{shading: (V, 3)}``), a third row with each fit's de-lit albedo on the mean shape."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    delit = {k: v for k, v in dict(delit or {}).items() if v is not None}
    rows = 3 if delit else 2
    n = 1 + len(results)
    h, w = target.shape[:2]
    fig, axes = plt.subplots(rows, n, figsize=(3.2 * n, rows * 3.2 * h / w + 0.6), squeeze=False)
    axes[0][0].imshow(srgb_array(target))
    axes[0][0].set_title("target", fontsize=9)
    axes[1][0].imshow(srgb_array(target))
    if target_landmarks is not None:
        t = target_landmarks.detach().cpu()
        axes[1][0].scatter(t[:, 0] - 0.5, t[:, 1] - 0.5, s=4, c="lime")
    axes[1][0].set_title("landmarks", fontsize=9)
    for j, (name, res) in enumerate(results.items(), start=1):
        comp = _composite(target, res.image[0], res.image_weight[0])
        axes[0][j].imshow(srgb_array(comp))
        axes[0][j].set_title(f"fit: {SHADING_NAMES.get(name, name)}", fontsize=9)
        axes[1][j].imshow(srgb_array(albedo_view(model, res.albedo[0], w, h)))
        axes[1][j].set_title(f"albedo on mean shape ({SHADING_SHORT.get(name, name)})", fontsize=9)
        if name in delit:
            axes[2][j].imshow(srgb_array(albedo_view(model, delit[name], w, h)))
            axes[2][j].set_title(f"de-lit albedo ({SHADING_SHORT.get(name, name)})", fontsize=9)
    for ax in axes.flat:
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def layers_figure(run_dir: str | Path, shadings: Sequence[str], path: str | Path, title: str = "") -> Path:
    """One row per fit of a run dir: the fit over the target, the layers (albedo, shading without and
    with self-shadowing, self-shadowing, de-lit albedo in the image and on the mean shape), the light
    (sphere, environment map) and, for shadowing models, their de-lit albedo over the local model's (on
    the mean shape: above 1 where the local model left shadow in the albedo), read from the written
    ``<shading>/layers/*.exr``. Shading and light share one exposure per row (printed in the titles)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run_dir)
    cols = [("render", "fit (render)"), ("albedo_delit", "de-lit albedo"),
            ("shading_unshadowed", "shading, unshadowed"),
            ("shadowing", "self-shadowing"), ("shading", "shading (shadowed)"),
            ("../albedo_delit_mean_shape", "de-lit albedo, mean shape"), ("light_sphere", "light (sphere)"),
            ("light_envmap", "light (env map)")]
    target = read_image(run / "target.exr")
    exposed = ("shading_unshadowed", "shading", "light_sphere", "light_envmap")
    fig, axes = plt.subplots(len(shadings), len(cols) + 2,
                             figsize=(2.1 * (len(cols) + 2), 2.3 * len(shadings) + 0.4), squeeze=False)
    for i, sh_name in enumerate(shadings):
        axes[i][0].imshow(srgb_array(target))
        axes[i][0].set_title("target", fontsize=8)
        axes[i][0].text(-0.08, 0.5, SHADING_SHORT.get(sh_name, sh_name), transform=axes[i][0].transAxes,
                        rotation=90, va="center", ha="right", fontsize=10)
        # shading above 1 would clip in sRGB: both shading columns share one exposure per row (the 99th
        # percentile of the unshadowed shading maps to 1), so their ratio stays visible
        ref = run / sh_name / "layers" / "shading_unshadowed.exr"
        exposure = 1.0
        if ref.is_file():
            e = read_image(ref)[..., :3].mean(-1)
            e = e[e > 0]
            exposure = 1.0 / max(float(torch.quantile(e, 0.99)), 1e-6) if e.numel() else 1.0
        for j, (name, label) in enumerate(cols, start=1):
            f = run / sh_name / "layers" / f"{name}.exr"
            if f.is_file():
                img = read_image(f)[..., :3]
                if name == "shadowing":
                    axes[i][j].imshow(img[..., 0].clamp(0, 1).numpy(), cmap="gray", vmin=0, vmax=1)
                else:
                    axes[i][j].imshow(srgb_array(img * exposure if name in exposed else img))
            axes[i][j].set_title(label + (f" (x{exposure:.2f})" if name in exposed else ""), fontsize=8)
        # where this model's de-lit albedo differs from the local model's: shadows the local one kept
        ratio_ax = axes[i][len(cols) + 1]
        mine, local = (run / sh_name / "albedo_delit_mean_shape.exr",
                       run / "local" / "albedo_delit_mean_shape.exr")
        if sh_name != "local" and mine.is_file() and local.is_file():
            a, b = read_image(mine)[..., :3].mean(-1), read_image(local)[..., :3].mean(-1)
            r = torch.where(b > 1e-4, a / b.clamp_min(1e-4), torch.ones_like(a))
            im = ratio_ax.imshow(r.numpy(), cmap="RdBu_r", vmin=0.7, vmax=1.3)
            fig.colorbar(im, ax=ratio_ax, fraction=0.046, pad=0.02).ax.tick_params(labelsize=6)
            ratio_ax.set_title(f"de-lit albedo {SHADING_SHORT.get(sh_name, sh_name)} / local", fontsize=8)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
        for sp in ax.spines.values():
            sp.set_visible(False)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


# --------------------------------------------------------------------------------------------- run
def photo_camera(model, width: int, height: int, camera: Mapping[str, Any] | None = None):
    """The initial camera for a photograph: on the model's ``+z`` axis, ``distance`` (600 mm) from the
    centre of the mean shape, with ``fov_degrees`` or ``field_of_view_mm`` (default 300 mm)."""
    ccfg = {k: v for k, v in dict(camera or {}).items() if v is not None}
    fov = ({"fov_degrees": float(ccfg["fov_degrees"])} if "fov_degrees" in ccfg else
           {"field_of_view_mm": float(ccfg.get("field_of_view_mm", 300.0))})
    return face_camera(width, height, target=((model.mean.amin(0) + model.mean.amax(0)) / 2).tolist(),
                       dtype=model.dtype, distance=float(ccfg.get("distance", 600.0)), **fov)


def _read_photo_target(tcfg: Mapping[str, Any], width: int | None) -> dict | None:
    """The photograph of ``target`` (``name`` or ``image``), its landmarks read or detected, cropped and
    resized; ``None`` for a synthetic target."""
    photo = None
    if tcfg.get("name") == "astronaut":
        photo = astronaut_target()
    elif tcfg.get("name"):
        raise ValueError(f"target.name: expected 'astronaut' or null, got {tcfg['name']!r}")
    elif tcfg.get("image"):
        lm_file = None if tcfg.get("landmarks") == "detect" else tcfg.get("landmarks")
        photo = load_photo(tcfg["image"], lm_file, tcfg.get("linear"))
    if photo is None:
        return None
    if tcfg.get("landmarks") == "detect":
        photo = {**photo, "landmarks": None, "visible": None}
    return prepare_photo(photo, width=width, crop=tcfg.get("crop"),
                         crop_margin=float(tcfg.get("crop_margin", 0.6)), face=tcfg.get("face"),
                         detector=str(tcfg.get("detector", "hog")), upsample=int(tcfg.get("upsample", 1)))


def _synthetic_fit_target(model, cam, tcfg: Mapping[str, Any], transfer, image_regions) -> dict:
    """:func:`synthetic_target` from the ``target`` options."""
    return synthetic_target(model, cam, seed=int(tcfg.get("seed", 1)), sigma=float(tcfg.get("sigma", 1.0)),
                            shading=str(tcfg.get("shading", "full_prt")), light=tcfg.get("light", "side"),
                            num_rays=int(tcfg.get("num_rays", 1024)), kind=str(tcfg.get("kind", "matrix")),
                            transfer=transfer, noise=float(tcfg.get("noise", 0.0)), pose=tcfg.get("pose"),
                            face_regions=list(image_regions or ["face"]))


def _fit_figures(out: Path, image, results, model, lms, delit, shadings, layers, figure, *, name: str,
                 detected: bool) -> None:
    """``comparison.png`` and ``layers.png`` of a run (and their copies to ``figure`` / ``layers.figure``)."""
    comp = comparison_figure(image, results, model, out / "comparison.png", lms, delit=delit,
                             title=f"{name}: target, fits, and albedo on the mean shape")
    if dict(layers or {}).get("enabled", True):
        lay_fig = layers_figure(out, shadings, out / "layers.png", title=f"{name}: layers of each fit"
                                + (" (landmarks detected)" if detected else ""))
        if dict(layers or {}).get("figure"):
            Path(layers["figure"]).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(lay_fig, layers["figure"])
    if figure:
        Path(figure).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(comp, figure)


def run_fit(
    model,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    target: Mapping[str, Any] | None = None,
    shadings: Sequence[str] = ("momo_prt",),
    momo_prt: Mapping[str, Any] | None = None,
    schedule=None,
    loss=None,
    width: int | None = 256,
    camera: Mapping[str, Any] | None = None,
    fitter: Mapping[str, Any] | None = None,
    init_pose: str = "auto",
    optimizer: str | None = None,
    seed: int = 0,
    progress: bool = True,
    figure: str | Path | None = None,
    layers: Mapping[str, Any] | None = None,
    albedo: Mapping[str, Any] | None = None,
) -> dict:
    """Load or render the target, fit it with every shading mode, write all artefacts; return metrics.

    Args:
        model: the morphable model.
        output_dir: artefacts (Hydra's run dir): ``target.png``, ``comparison.png``, ``metrics.json``,
            and one folder per shading mode (see :func:`write_fit_outputs`).
        cache_dir: training-set cache (in-process MoMo-PRT training).
        target: ``name`` (``"astronaut"``), or ``image`` (+ ``landmarks``: detected when absent, see
            :func:`prepare_photo` for ``face``, ``detector``, ``upsample``; ``linear``; ``crop``: ``"auto"``
            (a square around the landmarks, ``crop_margin``) or ``[x0, y0, x1, y1]``), or neither for a
            synthetic target (``seed``, ``sigma``, ``shading``, ``light``, ``num_rays``, ``kind``,
            ``noise``, ``pose``, ``use_landmarks``); ``mask``: the target pixels of the image loss,
            ``"landmarks"`` (:func:`~momoprt_torch.fitting.landmarks.landmark_face_mask`, reaching
            ``mask_forehead`` x the face height above the brows; needs landmarks) or ``None`` (the fit's own
            face region).
        shadings: fits to run (``local``, ``momo_prt``, ``full_prt``).
        momo_prt: ``checkpoint`` (or ``train`` options, see
            :func:`~momoprt_torch.experiments.training.ensure_transfer`).
        schedule, loss: fitting schedule and :class:`~momoprt_torch.fitting.FitLoss`.
        width: fitting resolution (photographs are resized; synthetic targets are rendered at it).
        camera: ``distance``, ``fov_degrees`` / ``field_of_view_mm`` of the (initial) camera.
        fitter: further :class:`~momoprt_torch.fitting.Fitter` options.
        init_pose: ``auto`` / ``landmarks`` / ``none`` (see :func:`~momoprt_torch.fitting.fit`); a
            synthetic target with ``init_pose="truth"`` starts at its true pose.
        optimizer: overrides the schedule's optimiser.
        seed: passed to :func:`~momoprt_torch.fitting.fit`.
        progress: progress bars.
        figure: also copy ``comparison.png`` there (e.g. for a README).
        layers, albedo: per-fit layers and de-lit albedo options (:func:`write_layers`).

    Returns:
        ``{"target": ..., "fits": {shading: metrics}, "outputs": [...]}``.
    """
    t0 = time.perf_counter()
    width = check_number(width, "width", minimum=1, integer=True, allow_none=True)  # before any bake or fit
    out = Path(output_dir)
    tcfg = dict(target or {})
    ccfg = {k: v for k, v in dict(camera or {}).items() if v is not None}
    fitter = dict(fitter or {})
    shadings = list(shadings)
    unknown = [s for s in shadings if s not in SHADING_MODES]
    if unknown or not shadings:
        raise ValueError(f"shadings: expected a non-empty list of {SHADING_MODES}, got {shadings}")
    if tcfg.get("mask") not in (None, "landmarks"):
        raise ValueError(f"target.mask: expected 'landmarks' or null, got {tcfg.get('mask')!r}")
    # A photograph is read, detected and cropped before anything is trained or written: a bad image
    # (unreadable, no face) fails here and leaves no half-written outputs.
    photo = _read_photo_target(tcfg, width)
    transfer, transfer_info, truth, init = None, None, None, {}
    tgt = photo
    if tgt is not None:
        image, lms, visible = tgt["image"], tgt["landmarks"], tgt["visible"]
        cam = photo_camera(model, image.shape[1], image.shape[0], ccfg)
        if lms is not None:  # bad landmarks fail here, before any training or fitting
            check_landmarks(lms, tuple(image.shape[:2]), visible)
    out.mkdir(parents=True, exist_ok=True)
    if "momo_prt" in shadings or (tgt is None and tcfg.get("shading") == "momo_prt"):
        mp = dict(momo_prt or {})
        transfer, transfer_info = ensure_transfer(model, mp.get("checkpoint"), out, cache_dir,
                                                  mp.get("train"), progress)
    if tgt is None:
        cam = default_camera(model, int(width or 256), **{k: float(v) for k, v in ccfg.items()})
        tgt = _synthetic_fit_target(model, cam, tcfg, transfer, fitter.get("image_regions"))
        image, truth = tgt["image"], tgt["truth"]
        lms = tgt["landmarks"] if tcfg.get("use_landmarks", True) else None
        visible = tgt["visible"] if lms is not None else None
        if init_pose == "truth":
            init = {"axis_angle": truth["pose"]["axis_angle"], "translation": truth["pose"]["translation"]}
    write_image(out / "target.png", image)
    write_image(out / "target.exr", image)
    pixel_mask = None
    if tcfg.get("mask") == "landmarks" and lms is not None:
        pixel_mask = landmark_face_mask(lms, visible, image.shape[0], image.shape[1],
                                        forehead=float(tcfg.get("mask_forehead", 0.0)))
        write_image(out / "loss_mask.png", pixel_mask.float(), linear=False)
    pose_mode = "none" if init_pose == "truth" else init_pose
    results, fits, delit = {}, {}, {}
    for shading in shadings:
        log.info("fitting %s with %s shading", tgt["name"], shading)
        res = fit(image, model, cam, lms, visible, shading=shading,
                  transfer=transfer if shading == "momo_prt" else None,
                  schedule=schedule, loss=loss, optimizer=optimizer, init=init, init_pose=pose_mode,
                  progress=progress, seed=seed, pixel_mask=pixel_mask, **fitter)
        res.check()  # a fit that lost the face raises here instead of writing a black image
        results[shading] = res
        fits[shading], info = write_fit_outputs(
            res, model, image, out / shading, target_landmarks=lms, truth=truth,
            title=f"{tgt['name']}: {shading}",
            transfer=transfer if shading == "momo_prt" else None, layers=layers, albedo=albedo,
            full_prt=fitter.get("full_prt"), image_regions=fitter.get("image_regions"))
        delit[shading] = info["delit_albedo"]
        log.info("%s: %s", shading,
                 {k: round(v, 5) for k, v in fits[shading].items() if isinstance(v, float)})
    _fit_figures(out, image, results, model, lms, delit, shadings, layers, figure,
                 name=f"{tgt['name']} ({model.name})", detected=bool(photo and photo["detected"]))
    metrics = {"target": {"name": tgt["name"], "size": list(image.shape[:2]),
                          "landmarks": None if lms is None else int(torch.isfinite(lms).all(-1).sum()),
                          **({k: tgt[k] for k in ("detected", "box", "crop", "scale")} if photo else {})},
               "model": model.summary(), "transfer": transfer_info, "fits": fits,
               "seconds": time.perf_counter() - t0,
               "outputs": sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    return metrics
