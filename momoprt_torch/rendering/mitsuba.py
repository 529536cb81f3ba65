"""Optional Mitsuba 3 backend: the same scene rendered by the path tracer a user would otherwise pick.

:func:`mitsuba_scene` turns what our renderer takes (vertices, faces, per-vertex albedo, an SH light in
model space, an OpenCV :class:`~momoprt_torch.rendering.Camera`) into a Mitsuba 3 scene dictionary: an
in-memory ``mi.Mesh`` with our vertex normals and a ``vertex_color`` attribute read by a ``diffuse`` BSDF
through a ``mesh_attribute`` texture, an ``envmap`` emitter rasterised from the SH light, a ``perspective``
sensor with exactly our intrinsics and extrinsics, and the ``direct`` integrator (direct light only,
emitter and BSDF sampling combined by MIS, emitters hidden so the background is black).
:func:`render_mitsuba` returns linear radiance ``(H, W, 3)`` as a torch tensor. Mitsuba's diffuse BSDF
shows ``albedo / pi * E``, our Lambertian convention, so the images are directly comparable.

Mitsuba is an optional dependency (``pip install "momoprt-torch[mitsuba]"``); it is imported lazily by
:func:`import_mitsuba`. Its CPU (LLVM) variant JIT-compiles kernels with a recent LLVM (17+): on Debian or
Ubuntu ``apt install libllvm19``. When ``DRJIT_LIBLLVM_PATH`` is unset it is pointed at the first
``libLLVM-19/18/17`` found in the usual library folders before Mitsuba is imported.

Conventions checked numerically by ``tests/test_mitsuba.py``:

* Env map: Mitsuba's lat-long lookup is ``u = atan2(x, -z) / 2 pi``, ``v = acos(y) / pi`` with bilinear
  interpolation between texels whose columns sit at ``u = (j + 0.5) / W`` and whose rows sit at
  ``v = i / (H - 1)`` (the first and last rows are the poles). Our maps
  (:func:`momoprt_torch.sh.envmap_directions`)
  have the same columns mirrored (column ``j`` of ours is column ``W - 1 - j`` of Mitsuba's) and
  cell-centred rows, so :func:`mitsuba_envmap` evaluates the SH light at Mitsuba's own texel directions
  (:func:`mitsuba_envmap_directions`) instead of resampling one of our maps.
* Camera: Mitsuba's camera looks along local ``+z`` with ``+x`` to the image left and ``+y`` up, i.e.
  local ``= (-x_c, -y_c, z_c)`` of OpenCV; the field of view spans the image width
  (``2 atan(W / 2 f_x)``); the principal point offsets are ``0.5 - c_x / W`` and ``0.5 - c_y / H``
  (fractions of the image size). Square pixels only (``f_x = f_y``).
* Pixels: our rasterizer point-samples pixel centres; :func:`render_mitsuba` does the same by default
  (``pixel_sampling="center"``: every sample's primary ray goes through the pixel centre, the Monte Carlo
  noise is that of the lighting integral only); ``pixel_sampling="box"`` is Mitsuba's own ``mi.render``
  with a box pixel filter (anti-aliased).

Example:
    >>> import torch
    >>> from momoprt_torch.rendering import face_camera
    >>> from momoprt_torch.sh import ambient_light
    >>> v = torch.tensor([[-50.0, -50, 0], [50, -50, 0], [0, 50, 0]])
    >>> scene = mitsuba_scene(v, torch.tensor([[0, 1, 2]]), torch.full((3, 3), 0.5), face_camera(32),
    ...                       ambient_light())                            # doctest: +SKIP
    >>> image = render_mitsuba(scene, spp=64, seed=0)                     # doctest: +SKIP
    >>> image.shape                                                       # doctest: +SKIP
    torch.Size([32, 32, 3])
"""

from __future__ import annotations

import glob
import importlib
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..checks import check_shape, check_tensor
from ..mesh import check_faces, vertex_normals
from ..sh import (
    bands_from_coeffs,
    envmap_solid_angles,
    irradiance,
    light_preset,
    project_envmap,
    project_function,
    sh_basis,
    sh_to_envmap,
)
from .camera import Camera
from .path_tracing import PathTracedScene

__all__ = [
    "DEFAULT_VARIANT",
    "LLVM_ENV_VAR",
    "MitsubaScene",
    "MitsubaUnavailableError",
    "camera_to_sensor",
    "clamped_light",
    "comparison_light",
    "find_libllvm",
    "import_mitsuba",
    "jit_statistics",
    "load_scene",
    "lobe_light",
    "mitsuba_available",
    "mitsuba_envmap",
    "mitsuba_envmap_directions",
    "mitsuba_mask",
    "mitsuba_points_visible",
    "mitsuba_primitives",
    "mitsuba_scene",
    "negative_radiance",
    "render_mitsuba",
    "update_mesh",
]

LLVM_ENV_VAR = "DRJIT_LIBLLVM_PATH"
DEFAULT_VARIANT = "llvm_ad_rgb"
#: LLVM versions Dr.Jit's LLVM backend is known to work with here, newest first.
LLVM_VERSIONS = (19, 18, 17)
_LLVM_DIRS = (
    "/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib",
    "/usr/lib/llvm-{v}/lib", "/opt/homebrew/opt/llvm@{v}/lib", "/usr/local/opt/llvm@{v}/lib",
)
_MESH_KEY = "face"
_INSTALL_HINT = (
    "install the optional extra with `pip install \"momoprt-torch[mitsuba]\"` (or `pip install "
    "mitsuba`) and a "
    f"recent LLVM for its CPU backend (Debian/Ubuntu: `apt install libllvm19`), or point {LLVM_ENV_VAR} at a "
    "libLLVM-17/18/19 shared library"
)


class MitsubaUnavailableError(ImportError):
    """Mitsuba 3 or the LLVM library its CPU backend needs is missing (the message says how to install)."""


# --------------------------------------------------------------------------------------------- import
def find_libllvm(versions=LLVM_VERSIONS) -> str | None:
    """The first existing ``libLLVM`` of ``versions`` (newest first) in the usual library folders, or None."""
    for v in versions:
        for d in dict.fromkeys(x.format(v=v) for x in _LLVM_DIRS):
            for pattern in (f"libLLVM-{v}.so", f"libLLVM.so.{v}*", f"libLLVM-{v}.so.*", f"libLLVM.{v}*.dylib",
                            "libLLVM.dylib" if f"llvm@{v}" in d else None):
                hits = sorted(glob.glob(os.path.join(d, pattern))) if pattern else []
                if hits:
                    return hits[0]
    return None


_MODULES: dict[str, Any] = {}


def import_mitsuba(variant: str = DEFAULT_VARIANT, threads: int | None = None):
    """Import Mitsuba 3 lazily, select ``variant`` and optionally set Dr.Jit's thread count.

    Sets ``DRJIT_LIBLLVM_PATH`` to :func:`find_libllvm` first when it is unset (LLVM variants only).

    Args:
        variant: a Mitsuba variant, by default ``llvm_ad_rgb`` (CPU, JIT-compiled with LLVM).
        threads: Dr.Jit worker threads for the LLVM backend (None: leave Dr.Jit's default, all cores).

    Returns:
        The ``mitsuba`` module with ``variant`` set.

    Raises:
        MitsubaUnavailableError: Mitsuba is not installed, no suitable LLVM was found, or the variant
            cannot be set; the message names ``DRJIT_LIBLLVM_PATH`` and ``apt install libllvm19``.
    """
    if variant.startswith("llvm"):
        path = os.environ.get(LLVM_ENV_VAR)
        if path:
            if not Path(path).exists():
                raise MitsubaUnavailableError(f"{LLVM_ENV_VAR}={path} does not exist; {_INSTALL_HINT}")
        else:
            found = find_libllvm()
            if found is None:
                raise MitsubaUnavailableError(
                    f"no libLLVM-{'/'.join(map(str, LLVM_VERSIONS))} found and {LLVM_ENV_VAR} is unset; "
                    f"{_INSTALL_HINT}")
            os.environ[LLVM_ENV_VAR] = found
    try:
        mi = importlib.import_module("mitsuba")
        dr = importlib.import_module("drjit")
    except ImportError as exc:
        raise MitsubaUnavailableError(f"mitsuba is not installed ({exc}); {_INSTALL_HINT}") from exc
    try:
        if mi.variant() != variant:
            mi.set_variant(variant)
    except Exception as exc:  # unknown variant, or the LLVM backend failed to initialise
        raise MitsubaUnavailableError(
            f"cannot use the Mitsuba variant {variant!r} (available: {mi.variants()}): {exc}; {_INSTALL_HINT}"
        ) from exc
    if threads is not None:
        if int(threads) < 1:
            raise ValueError(f"threads: expected >= 1, got {threads}")
        dr.set_thread_count(int(threads))
    _MODULES["mi"], _MODULES["dr"] = mi, dr
    return mi


def mitsuba_available(variant: str = DEFAULT_VARIANT) -> tuple[bool, str]:
    """``(True, "")`` when Mitsuba renders with ``variant`` here, else ``(False, reason)``.

    Renders a tiny scene so that a broken LLVM (which only fails when the first kernel is compiled) is
    caught too.
    """
    try:
        mi = import_mitsuba(variant)
        dr = _MODULES["dr"]
        scene = mi.load_dict({"type": "scene", "integrator": {"type": "direct"}, "sphere": {"type": "sphere"},
                              "light": {"type": "constant"},
                              "sensor": {"type": "perspective",
                                         "film": {"type": "hdrfilm", "width": 4, "height": 4}}})
        img = mi.render(scene, spp=1)
        dr.eval(img)
        if not np.isfinite(np.asarray(img)).all():
            return False, "mitsuba rendered non-finite values on a test scene"
    except MitsubaUnavailableError as exc:
        return False, str(exc)
    # LLVM present but unusable (e.g. too old): the first kernel fails, with any exception
    except Exception as exc:  # noqa: BLE001
        return False, (f"mitsuba failed to render a test scene with {variant!r} "
                       f"({type(exc).__name__}: {exc}); "
                       f"{_INSTALL_HINT}")
    return True, ""


def _mi():
    return _MODULES["mi"] if "mi" in _MODULES else import_mitsuba()


# --------------------------------------------------------------------------------------------- lights
def lobe_light(
    direction=(0.85, 0.35, 0.4),
    bands: int = 3,
    intensity: float = 1.0,
    ambient: float = 0.15,
    color=(1.0, 1.0, 1.0),
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """A light that is non-negative everywhere *and* exactly band-limited: ``(K, 3)``.

    ``L(w) = ambient + s ((1 + d . w) / 2)^(bands - 1)``, a polynomial of degree ``bands - 1`` in ``w``, so
    ``bands**2`` SH coefficients represent it exactly and its lat-long map needs no clamping: a path tracer
    and the SH renderers see the same light. ``s`` makes a surface facing ``d`` receive irradiance
    ``intensity * pi`` from the lobe (as :func:`momoprt_torch.sh.directional_light`). The defaults are the
    direction and ambient of the ``side`` preset, whose band-limited delta lobe is negative on 40 % of the
    sphere.
    """
    dtype = dtype or torch.get_default_dtype()
    if bands < 2:
        raise ValueError(f"bands: a lobe light needs bands >= 2, got {bands}")
    d = torch.as_tensor(direction, dtype=torch.float64)
    check_shape(d, (3,), "direction")
    if float(d.norm()) <= 0:
        raise ValueError("direction: expected a non-zero vector")
    d = d / d.norm()
    c = torch.as_tensor(color, dtype=torch.float64).expand(3)
    p = bands - 1
    lobe = project_function(lambda w: ((1 + w @ d) / 2) ** p, bands, n_theta=2 * bands + 2)  # (K,), exact

    facing = float(irradiance(d[None], lobe[:, None].expand(-1, 3))[0, 0])
    light = lobe[:, None] * (intensity * math.pi / facing) * c[None]
    if ambient:
        light[0] += ambient * c * (2.0 * math.sqrt(math.pi))
    return light.to(dtype)


def comparison_light(name: str = "lobe", bands: int = 3, dtype: torch.dtype | None = None,
                     **kwargs) -> torch.Tensor:
    """A light for the path-tracer comparison by name: ``"lobe"`` (:func:`lobe_light`, non-negative) or any
    :func:`momoprt_torch.sh.light_preset` name (``ambient`` is non-negative; ``side``/``directional`` are
    not)."""
    if name == "lobe":
        return lobe_light(bands=bands, dtype=dtype, **kwargs)

    return light_preset(name, bands=bands, dtype=dtype, **kwargs)


def negative_radiance(light: torch.Tensor, height: int = 128, width: int = 256) -> dict[str, float]:
    """How negative an SH light's radiance gets: ``min`` (relative to the max), the solid-angle ``fraction``
    of the sphere below zero and the ``energy`` fraction ``int max(0, -L) / int |L|`` (mean over RGB)."""
    check_shape(light, (None, None), "light")
    img = sh_to_envmap(light.double(), height, width)
    w = envmap_solid_angles(height, width, torch.float64)[..., None]
    neg = (img < 0).double()
    return {
        "min": float(img.min() / img.max().clamp_min(1e-30)),
        "fraction": float((neg * w).sum() / (w.sum() * img.shape[-1])),
        "energy": float((img.clamp_max(0).abs() * w).sum() / (img.abs() * w).sum().clamp_min(1e-30)),
    }


def clamped_light(light: torch.Tensor, height: int = 256, width: int = 512) -> torch.Tensor:
    """SH projection ``(K, 3)`` of ``max(0, L)``: what the SH renderers should use when the path tracer is
    given the clamped map. (The clamped map has energy above band ``bands - 1`` that the projection drops,
    so the two still differ where visibility selects part of the sphere; prefer a non-negative light.)"""
    check_shape(light, (None, None), "light")
    bands = bands_from_coeffs(light.shape[0])
    img = sh_to_envmap(light.double(), height, width).clamp_min(0)
    return project_envmap(img, bands).to(light.dtype)


def mitsuba_envmap_directions(height: int, width: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Directions of the texels of Mitsuba's lat-long map ``(H, W, 3)`` (model space, ``y`` up).

    Row ``i`` has polar angle ``pi i / (H - 1)`` from ``+y`` (first and last rows at the poles), column ``j``
    azimuth ``phi = 2 pi (j + 0.5) / W`` with direction ``(sin phi sin theta, cos theta, -cos phi sin theta)``
    (Mitsuba's ``envmap`` plugin with an identity ``to_world``).
    """
    if height < 3 or width < 2:
        raise ValueError("envmap_size: Mitsuba needs at least 3 x 2 texels (height x width), got "
                         f"{height} x {width}")
    theta = torch.arange(height, dtype=torch.float64) * (math.pi / (height - 1))
    phi = (torch.arange(width, dtype=torch.float64) + 0.5) * (2 * math.pi / width)
    st, ct = torch.sin(theta)[:, None], torch.cos(theta)[:, None]
    d = torch.stack([st * torch.sin(phi)[None], ct.expand(height, width), -st * torch.cos(phi)[None]], -1)
    return d.to(dtype)


def mitsuba_envmap(light: torch.Tensor, height: int = 128, width: int = 256) -> torch.Tensor:
    """Radiance of an SH light ``(K, C)`` at Mitsuba's texels: an ``(H, W, C)`` float64 map for ``envmap``.

    The same radiance as :func:`momoprt_torch.sh.sh_to_envmap`, laid out for Mitsuba (see
    :func:`mitsuba_envmap_directions`): no resampling, so the only error left is Mitsuba's bilinear
    interpolation between texels (about 1e-4 of the peak at 128 x 256 for 3 bands).
    """
    check_shape(light, (None, None), "light")
    bands = bands_from_coeffs(light.shape[0])
    dirs = mitsuba_envmap_directions(height, width)
    return sh_basis(dirs, bands) @ light.detach().double().cpu()


# --------------------------------------------------------------------------------------------- camera
def camera_to_sensor(camera: Camera, index: int = 0, *, far: float = 1e7, film: dict | None = None,
                     spp: int = 16) -> dict:
    """A Mitsuba ``perspective`` sensor dict that sees exactly what our OpenCV pinhole ``camera[index]`` sees.

    Args:
        camera: a perspective :class:`Camera` with square pixels (``fx == fy``).
        index: which camera of the batch.
        far: far clipping distance (world units).
        film: extra ``hdrfilm`` properties.
        spp: the sampler's default sample count (``render_mitsuba`` sets its own).

    Raises:
        ValueError: an orthographic camera, non-square pixels or an index out of range.
    """
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a momoprt_torch.rendering.Camera, got {type(camera).__name__}")
    if camera.orthographic:
        raise ValueError("camera: the Mitsuba backend supports perspective cameras only (orthographic=False)")
    if not 0 <= index < camera.batch_size:
        raise ValueError(f"index: expected 0 <= index < {camera.batch_size}, got {index}")
    mi = _mi()
    f = camera.focal[index].detach().double().cpu()
    c = camera.principal[index].detach().double().cpu()
    fx, fy = float(f[0]), float(f[1])
    if abs(fx - fy) > 1e-6 * max(fx, fy):
        raise ValueError("camera: Mitsuba's perspective sensor needs square pixels (fx == fy), got "
                         f"fx={fx}, fy={fy}")
    w, h = int(camera.width), int(camera.height)
    rot = camera.rotation[index].detach().double().cpu()
    centre = camera.center[index].detach().double().cpu()
    m = torch.eye(4, dtype=torch.float64)
    # columns: Mitsuba's local x (image left) = -x_c, local y (image up) = -y_c, local z = z_c, origin
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = -rot[0], -rot[1], rot[2], centre
    return {
        "type": "perspective",
        "fov": math.degrees(2.0 * math.atan(w / (2.0 * fx))),
        "fov_axis": "x",
        "principal_point_offset_x": 0.5 - float(c[0]) / w,
        "principal_point_offset_y": 0.5 - float(c[1]) / h,
        "near_clip": float(camera.near),
        "far_clip": float(far),
        "to_world": mi.ScalarTransform4f(m.tolist()),
        "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"},
                 "pixel_format": "rgba", "component_format": "float32", **dict(film or {})},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


# --------------------------------------------------------------------------------------------- scene
def _mesh(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, albedo: np.ndarray):
    mi = _mi()
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "diffuse",
                                  "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}})
    mesh = mi.Mesh(_MESH_KEY, vertices.shape[0], faces.shape[0], props=props, has_vertex_normals=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(vertices.ravel())
    params["vertex_normals"] = mi.Float(normals.ravel())
    params["faces"] = mi.UInt32(faces.ravel())
    mesh.add_attribute("vertex_color", 3, mi.Float(albedo.ravel()))
    params.update()
    return mesh


def _np32(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().to("cpu", torch.float32).numpy())


def mitsuba_scene(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    albedo: torch.Tensor,
    camera: Camera,
    light: torch.Tensor,
    *,
    normals: torch.Tensor | None = None,
    envmap_size: tuple[int, int] = (128, 256),
    negative: str = "error",
    emitter_samples: int = 1,
    bsdf_samples: int = 1,
    camera_index: int = 0,
) -> dict:
    """A Mitsuba 3 scene dict of one mesh under an SH light, seen by our camera (load with
    :func:`load_scene`).

    Args:
        vertices: ``(V, 3)`` in the frame of the light (model space, as for PRT).
        faces: ``(F, 3)`` int64 / int32 triangle indices (both sides are rendered; Mitsuba does not cull).
        albedo: ``(V, 3)`` linear RGB reflectance in ``[0, 1]``.
        camera: a perspective :class:`Camera` with square pixels (``camera_index`` picks one of a batch).
        light: ``(K, 3)`` SH light (radiance ``L(w) = sum_k l_k Y_k(w)``), rasterised to the env map.
        normals: ``(V, 3)`` unit vertex normals used for shading (default:
            :func:`momoprt_torch.mesh.vertex_normals`,
            what our renderer uses).
        envmap_size: ``(height, width)`` of the lat-long map.
        negative: what to do where the SH light's radiance is negative: ``"error"`` (raise), ``"clamp"``
            (clamp to 0 with a warning; shade our side with :func:`clamped_light`) or ``"allow"`` (keep the
            signed map: the direct integrator's BSDF sampling still integrates it without bias, though the
            light is unphysical).
        emitter_samples, bsdf_samples: light and BSDF samples per path sample of the ``direct`` integrator.
        camera_index: which camera of the batch.

    Returns:
        A dict for ``mi.load_dict`` (holds Mitsuba objects: the mesh and the env-map bitmap); the mesh is
        under key ``"face"``, the emitter under ``"light"``.

    Raises:
        MitsubaUnavailableError: Mitsuba (or LLVM) is missing.
        ShapeError / TypeError / ValueError: bad shapes, a non-perspective camera, negative radiance with
            ``negative="error"``.
    """
    if vertices.dim() == 3 and vertices.shape[0] == 1:
        vertices = vertices[0]
    sizes = check_tensor(vertices, ("V", 3), "vertices")
    check_faces(faces, sizes["V"])
    if albedo.dim() == 3 and albedo.shape[0] == 1:
        albedo = albedo[0]
    check_tensor(albedo, ("V", 3), "albedo", sizes)
    check_tensor(light, (None, 3), "light")
    bands_from_coeffs(light.shape[0])
    if normals is None:
        normals = vertex_normals(vertices.detach(), faces.long())
    elif normals.dim() == 3 and normals.shape[0] == 1:
        normals = normals[0]
    check_tensor(normals, ("V", 3), "normals", sizes)
    if negative not in ("error", "clamp", "allow"):
        raise ValueError(f"negative: expected 'error', 'clamp' or 'allow', got {negative!r}")
    if len(envmap_size) != 2:
        raise ValueError(f"envmap_size: expected (height, width), got {envmap_size!r}")
    if emitter_samples < 0 or bsdf_samples < 0 or emitter_samples + bsdf_samples == 0:
        raise ValueError("emitter_samples, bsdf_samples: expected >= 0 with a positive sum, got "
                         f"{emitter_samples}, {bsdf_samples}")
    mi = _mi()
    env = mitsuba_envmap(light, int(envmap_size[0]), int(envmap_size[1]))
    peak = float(env.abs().max())
    if float(env.min()) < -1e-6 * max(peak, 1e-30):
        info = negative_radiance(light)
        msg = (f"light: the SH radiance is negative on {100 * info['fraction']:.1f} % of the sphere (min "
               f"{info['min']:.3f} of the max, {100 * info['energy']:.1f} % of the energy)")
        if negative == "error":
            raise ValueError(f"{msg}; a path tracer cannot emit it. Use a non-negative light "
                             "(comparison_light('lobe'), "
                             "the ambient preset), negative='clamp' (then shade the SH side with "
                             "clamped_light) "
                             "or negative='allow'")
        if negative == "clamp":
            warnings.warn(f"{msg}: clamped to 0 for Mitsuba", stacklevel=2)
            env = env.clamp_min(0)
    v, f = _np32(vertices), np.ascontiguousarray(faces.detach().cpu().numpy().astype(np.uint32))
    mesh = _mesh(v, f, _np32(normals), _np32(albedo))
    # far clip well beyond the mesh as seen from the camera
    centre = camera.center[camera_index].detach().double().cpu().numpy()
    far = 10.0 * float(np.linalg.norm(v.astype(np.float64) - centre, axis=1).max()) + 1.0
    return {
        "type": "scene",
        "integrator": {"type": "direct", "hide_emitters": True, "emitter_samples": int(emitter_samples),
                       "bsdf_samples": int(bsdf_samples)},
        _MESH_KEY: mesh,
        "light": {"type": "envmap",
                  "bitmap": mi.Bitmap(np.ascontiguousarray(env.numpy().astype(np.float32)))},
        "sensor": camera_to_sensor(camera, camera_index, far=far),
    }


def load_scene(scene: dict | Any):
    """``mi.load_dict(scene)`` for a dict from :func:`mitsuba_scene`; a loaded ``mi.Scene`` is returned as
    is."""
    mi = _mi()
    if isinstance(scene, dict):
        return mi.load_dict(scene)
    if not isinstance(scene, mi.Scene):
        raise TypeError("scene: expected a dict from mitsuba_scene or a mitsuba Scene, got "
                        f"{type(scene).__name__}")
    return scene


def update_mesh(scene, vertices: torch.Tensor, normals: torch.Tensor | None = None,
                faces: torch.Tensor | None = None, albedo: torch.Tensor | None = None) -> None:
    """Move the mesh of a loaded scene to a new shape (one frame of a changing face): new positions and
    normals (computed from ``faces`` when not given), optionally a new albedo; rebuilds the BVH."""
    mi = _mi()
    params = mi.traverse(scene)
    key = f"{_MESH_KEY}.vertex_positions"
    n = len(params[key]) // 3
    check_tensor(vertices, (n, 3), "vertices")
    if normals is None:
        if faces is None:
            raise ValueError("update_mesh: pass normals (V, 3) or the faces (F, 3) to compute them")
        normals = vertex_normals(vertices.detach(), faces.long())
    check_tensor(normals, (n, 3), "normals")
    params[key] = mi.Float(_np32(vertices).ravel())
    params[f"{_MESH_KEY}.vertex_normals"] = mi.Float(_np32(normals).ravel())
    if albedo is not None:
        check_tensor(albedo, (n, 3), "albedo")
        params[f"{_MESH_KEY}.vertex_color"] = mi.Float(_np32(albedo).ravel())
    params.update()


def _size(scene) -> tuple[int, int]:
    w, h = scene.sensors()[0].film().crop_size()
    return int(h), int(w)


def _center_rays(scene, n: int, per_pixel, sampler):
    """Primary rays through the centres of the pixels of lane ``i // per_pixel`` (row-major)."""
    mi, dr = _mi(), _MODULES["dr"]
    h, w = _size(scene)
    sensor = scene.sensors()[0]
    pix = dr.arange(mi.UInt32, n) // per_pixel
    u = (mi.Float(pix % w) + 0.5) / w
    v = (mi.Float(pix // w) + 0.5) / h
    ray, _ = sensor.sample_ray(0.0, sampler.next_1d(), mi.Point2f(u, v), mi.Point2f(0.5, 0.5))
    return ray


def mitsuba_mask(scene) -> torch.Tensor:
    """``(H, W)`` bool: whether the ray through each pixel centre hits the mesh (compare with our
    rasterizer's ``mask``)."""
    mi = _mi()
    scene = load_scene(scene)
    h, w = _size(scene)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, h * w)
    si = scene.ray_intersect(_center_rays(scene, h * w, 1, sampler))
    return torch.from_numpy(np.array(si.is_valid(), dtype=bool).reshape(h, w))


def mitsuba_primitives(scene) -> torch.Tensor:
    """``(H, W)`` int64: the triangle (row of the mesh's ``faces``) hit by the ray through each pixel centre,
    ``-1`` where the ray misses (the path tracer's own visibility: e.g. a region mask of the target)."""
    mi = _mi()
    scene = load_scene(scene)
    h, w = _size(scene)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, h * w)
    si = scene.ray_intersect(_center_rays(scene, h * w, 1, sampler))
    prim = np.array(si.prim_index, dtype=np.int64)
    prim[~np.array(si.is_valid(), dtype=bool)] = -1
    return torch.from_numpy(prim.reshape(h, w))


def mitsuba_points_visible(scene, origin: torch.Tensor, points: torch.Tensor,
                           tolerance: float = 1.0) -> torch.Tensor:
    """``(N,)`` bool: whether each point is seen from ``origin`` (no surface of the scene's mesh lies on the
    segment between them, except within ``tolerance`` of the point itself).

    Args:
        scene: a scene from :func:`mitsuba_scene` (dict or loaded).
        origin: ``(3,)`` e.g. the camera centre, in the mesh's frame.
        points: ``(N, 3)`` points on (or near) the mesh, e.g. landmark vertices.
        tolerance: distance (scene units) before the point within which a hit counts as the point itself.
    """
    check_tensor(origin, (3,), "origin")
    check_tensor(points, ("N", 3), "points")
    if not tolerance >= 0:
        raise ValueError(f"tolerance: expected >= 0, got {tolerance}")
    mi = _mi()
    scene = load_scene(scene)
    o = origin.detach().double().cpu()
    d = points.detach().double().cpu() - o
    dist = d.norm(dim=-1)
    if bool((dist <= tolerance).any()):
        raise ValueError("points: every point must be farther than the tolerance from the origin")
    d = (d / dist[:, None]).numpy().astype(np.float32)
    n = points.shape[0]
    oo = np.broadcast_to(o.numpy().astype(np.float32), (n, 3))
    ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.ascontiguousarray(oo[:, i])) for i in range(3)]),
                   mi.Vector3f(*[mi.Float(np.ascontiguousarray(d[:, i])) for i in range(3)]))
    ray.maxt = mi.Float((dist - tolerance).numpy().astype(np.float32))
    hit = np.array(scene.ray_test(ray), dtype=bool)
    return torch.from_numpy(~hit)


def jit_statistics(fn) -> tuple[Any, dict[str, float]]:
    """Run ``fn()`` with Dr.Jit's kernel history on: ``(result, stats)`` with ``kernels`` launched,
    ``compiled`` (LLVM backend runs), ``cache_hits`` (in memory or from Dr.Jit's on-disk kernel cache),
    ``compile_s`` (LLVM backend time) and ``codegen_s`` (IR generation time)."""
    _mi()
    dr = _MODULES["dr"]
    dr.kernel_history()  # drop older entries
    old = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        result = fn()
    finally:
        hist = dr.kernel_history()
        dr.set_flag(dr.JitFlag.KernelHistory, old)
    jit = [k for k in hist if "hash" in k]
    return result, {
        "kernels": len(jit),
        "compiled": sum(1 for k in jit if not k.get("cache_hit")),
        "cache_hits": sum(1 for k in jit if k.get("cache_hit")),
        "compile_s": sum(float(k.get("backend_time", 0.0)) for k in jit) / 1e3,
        "codegen_s": sum(float(k.get("codegen_time", 0.0)) for k in jit) / 1e3,
    }


def _pass_seed(seed: int, i: int) -> int:
    return (int(seed) * 0x9E3779B1 + i * 0x85EBCA77 + 0x165667B1) & 0xFFFFFFFF


def render_mitsuba(scene, spp: int, seed: int = 0, *, pixel_sampling: str = "center",
                   max_lanes: int = 1 << 22) -> torch.Tensor:
    """Render a scene from :func:`mitsuba_scene` with ``spp`` samples per pixel: ``(H, W, 3)`` float32 linear
    radiance (black background).

    Args:
        scene: the dict of :func:`mitsuba_scene` (loaded here: slow, load once with :func:`load_scene` and
            pass the loaded scene to render many frames) or a loaded ``mi.Scene``.
        spp: samples per pixel (each: one primary ray, then the direct integrator's emitter and BSDF
            samples).
        seed: random seed (different seeds give independent noise).
        pixel_sampling: ``"center"`` (primary rays through pixel centres, like our rasterizer; the noise
            is the lighting integral's only) or ``"box"`` (``mi.render`` with a box pixel filter).
        max_lanes: at most this many samples are traced at once (passes with independent seeds), which
            bounds memory at about 32 bytes per lane.

    Raises:
        ValueError: ``spp < 1``, an unknown ``pixel_sampling``.
    """
    if int(spp) < 1:
        raise ValueError(f"spp: expected >= 1, got {spp}")
    if pixel_sampling not in ("center", "box"):
        raise ValueError(f"pixel_sampling: expected 'center' or 'box', got {pixel_sampling!r}")
    mi, dr = _mi(), _MODULES["dr"]
    scene = load_scene(scene)
    h, w = _size(scene)
    spp = int(spp)
    per_pass = max(1, min(spp, int(max_lanes) // (h * w)))
    passes = [per_pass] * (spp // per_pass) + ([spp % per_pass] if spp % per_pass else [])
    total = np.zeros((h * w, 3), dtype=np.float64)
    if pixel_sampling == "box":
        for i, s in enumerate(passes):
            img = np.array(mi.render(scene, spp=s, seed=_pass_seed(seed, i)), dtype=np.float64)
            total += img[..., :3].reshape(h * w, 3) * s
        return torch.from_numpy((total / spp).reshape(h, w, 3).astype(np.float32))
    integrator = scene.integrator()
    sampler = mi.load_dict({"type": "independent"})
    for i, s in enumerate(passes):
        n = h * w * s
        sampler.seed(_pass_seed(seed, i), n)
        s_opaque = dr.opaque(mi.UInt32, s)  # not a literal: one kernel whatever the spp
        ray = _center_rays(scene, n, s_opaque, sampler)
        spec, _, _ = integrator.sample(scene, sampler, ray)
        acc = dr.block_sum(mi.Color3f(spec), s) if s > 1 else mi.Color3f(spec)  # sum the spp of each pixel
        total += np.array(acc, dtype=np.float64).reshape(3, h * w).T  # Color3f -> (3, pixels), channel-major
    return torch.from_numpy((total / spp).reshape(h, w, 3).astype(np.float32))


class MitsubaScene(PathTracedScene):
    """The ``"mitsuba"`` backend of :func:`~momoprt_torch.rendering.path_traced_scene`: the scene of
    :func:`mitsuba_scene`, loaded once (arguments as there)."""

    backend = "mitsuba"

    def __init__(self, vertices, faces, albedo, camera, light, **options) -> None:
        self.faces = faces
        self.scene = load_scene(mitsuba_scene(vertices, faces, albedo, camera, light, **options))
        self.height, self.width = _size(self.scene)

    @staticmethod
    def available() -> tuple[bool, str]:
        return mitsuba_available()

    def render(self, spp: int, seed: int = 0, *, pixel_sampling: str = "center", **options) -> torch.Tensor:
        return render_mitsuba(self.scene, spp, seed, pixel_sampling=pixel_sampling, **options)

    def update(self, vertices, normals=None, albedo=None) -> None:
        update_mesh(self.scene, vertices, normals, faces=self.faces, albedo=albedo)

    def coverage(self) -> torch.Tensor:
        return mitsuba_mask(self.scene)

    def primitives(self) -> torch.Tensor:
        return mitsuba_primitives(self.scene)

    def visible(self, origin, points, tolerance: float = 1.0) -> torch.Tensor:
        return mitsuba_points_visible(self.scene, origin, points, tolerance)
