"""The image layers of a fit: albedo, unshadowed and shadowed shading, self-shadowing, the render, and
the fitted light as a sphere and as a lat-long environment map.

Every layer is linear. With ``E_u`` the unshadowed (local) irradiance and ``E_s`` the shadowed one
(MoMo-PRT or full-PRT transfer; ``E_s = E_u`` for the local model), per pixel:

* ``albedo``: the interpolated albedo;
* ``shading_unshadowed = E_u / pi`` and ``shading = E_s / pi`` (what multiplies the albedo);
* ``shadowing = E_s / E_u`` (1 = unoccluded; 1 where ``E_u`` is ~0);
* ``render = albedo * E_s / pi``, the fitter's rendering (per-pixel shading, as the paper).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

from ..checks import check_tensor
from ..mesh import vertex_normals
from ..prt import bake_transfer
from ..rendering import (
    Camera,
    expand_transfer,
    interpolate_pixels,
    rasterize,
    scatter_pixels,
    shade_fragments,
)
from ..sh import irradiance, sh_to_envmap

__all__ = [
    "LAYER_NAMES",
    "fit_transfer",
    "light_envmap",
    "light_sphere",
    "shading_layers",
    "vertex_ao",
]

LAYER_NAMES = ("albedo", "shading_unshadowed", "shadowing", "shading", "render")


def fit_transfer(model, shape: torch.Tensor, expression: torch.Tensor, shading: str, regression=None,
                 vertices: torch.Tensor | None = None,
                 full_prt: Mapping | None = None) -> torch.Tensor | None:
    """The transfer of a fitted state for all ``V`` model vertices (``None`` for the local model).

    Args:
        shape, expression: ``(B, Ks)``, ``(B, Ke)`` coefficients (a :class:`FitResult`'s).
        shading: ``"local"``, ``"momo_prt"`` (``regression``: a TransferRegression) or ``"full_prt"``
            (a bake of ``vertices``, the fitted shape, with ``full_prt`` options: ``kind``, ``num_rays``,
            ``regions``, ``seed``).
    """
    if shading == "local":
        return None
    if vertices is None:
        vertices = model(shape, expression)
    normals = vertex_normals(vertices, model.faces)
    if shading == "momo_prt":
        if regression is None:
            raise ValueError("fit_transfer: shading='momo_prt' needs the TransferRegression")
        with torch.no_grad():
            t = regression(regression.theta_from_coefficients(shape, expression)).to(vertices.dtype)
        return expand_transfer(t, regression.vertex_index,
                               normals) if regression.num_vertices != model.num_vertices else t
    if shading == "full_prt":
        opts = dict(full_prt or {})
        regions = opts.get("regions") or ["face"]
        index = torch.nonzero(model.region_mask(list(regions)).cpu()).squeeze(1)
        rows = [bake_transfer(v.detach().cpu(), model.faces.cpu(), bands=int(opts.get("bands", 3)),
                              kind=opts.get("kind", "matrix"), num_rays=int(opts.get("num_rays", 256)),
                              vertex_mask=index, seed=int(opts.get("seed", 0)), progress=False,
                              return_ao=False).transfer for v in vertices]
        return expand_transfer(torch.stack(rows).to(vertices.dtype), index, normals)
    raise ValueError(f"shading: expected 'local', 'momo_prt' or 'full_prt', got {shading!r}")


@torch.no_grad()
def shading_layers(vertices: torch.Tensor, faces: torch.Tensor, albedo: torch.Tensor, light: torch.Tensor,
                   camera: Camera, transfer: torch.Tensor | None = None, *, cull_backfaces: bool = True,
                   background: float = 0.0) -> dict[str, torch.Tensor]:
    """The per-pixel layers (module docstring) of one or a batch of fitted faces.

    Args:
        vertices: ``(B, V, 3)`` model space (the camera carries the pose, as :attr:`FitResult.camera`).
        faces: ``(F, 3)``; albedo ``(B, V, 3)`` or ``(V, 3)``; light ``(B, K, 3)`` or ``(K, 3)``.
        transfer: ``(B, V, K[, K])`` for all vertices, or ``None`` (local).

    Returns:
        ``{name: (B, H, W, 3)}`` for :data:`LAYER_NAMES`, and ``mask (B, H, W)`` bool.
    """
    if vertices.dim() == 2:
        vertices = vertices.unsqueeze(0)
    check_tensor(vertices, (None, None, 3), "vertices")
    bsz = vertices.shape[0]
    albedo = albedo if albedo.dim() == 3 else albedo.unsqueeze(0)
    albedo = albedo.to(vertices.dtype).expand(bsz, -1, -1)
    normals = vertex_normals(vertices, faces)
    frags = rasterize(vertices, faces, camera, cull_backfaces=cull_backfaces)
    ones = torch.ones_like(albedo)
    _, e_u = shade_fragments(frags, normals, ones, light, None)
    _, e_s = shade_fragments(frags, normals, ones, light, transfer) if transfer is not None else (None, e_u)
    alb = interpolate_pixels(albedo, frags)
    ratio = torch.where(e_u.abs() > 1e-6, e_s / e_u.where(e_u.abs() > 1e-6, torch.ones_like(e_u)),
                        torch.ones_like(e_u))
    px = {"albedo": alb, "shading_unshadowed": e_u / math.pi, "shadowing": ratio, "shading": e_s / math.pi,
          "render": alb * e_s / math.pi}
    out = {k: scatter_pixels(v, frags, background) for k, v in px.items()}
    out["mask"] = frags.mask
    return out


def light_sphere(light: torch.Tensor, size: int = 128, background: float = 0.0) -> torch.Tensor:
    """A unit-albedo Lambertian sphere under ``(K, 3)`` light, seen frontally (orthographic, from ``+z``,
    image ``y`` down = model ``-y``, as the face camera): ``(size, size, 3)`` linear radiance."""
    check_tensor(light, (None, 3), "light")
    dt = torch.float64
    c = (torch.arange(size, dtype=dt) + 0.5) / size * 2 - 1
    y, x = torch.meshgrid(-c, c, indexing="ij")
    r2 = x * x + y * y
    n = torch.stack([x, y, torch.sqrt((1 - r2).clamp_min(0))], -1)
    img = irradiance(n.reshape(-1, 3), light.to(dt)).reshape(size, size, 3) / math.pi
    return torch.where((r2 < 1)[..., None], img, torch.full_like(img, background)).to(light.dtype)


def light_envmap(light: torch.Tensor, height: int = 64, width: int | None = None) -> torch.Tensor:
    """The fitted light's radiance ``(H, W, 3)`` on the project's lat-long grid (README: row ``v`` at polar
    angle ``pi (v + 0.5) / H`` from ``+y``, column ``u`` at azimuth ``2 pi (u + 0.5) / W - pi`` from
    ``+z`` toward ``+x``). Band-limited SH radiance can be negative; EXR keeps it, PNG clamps it."""
    check_tensor(light, (None, 3), "light")
    return sh_to_envmap(light, int(height), int(width or 2 * height))


def vertex_ao(vertices: torch.Tensor, faces: torch.Tensor, num_rays: int = 256,
              seed: int = 0) -> torch.Tensor:
    """Per-vertex ambient occlusion ``(V,)`` of a mesh (embree bake, 1 = unoccluded): the cosine-weighted
    visible fraction of the hemisphere, ``1/pi int V(w) max(0, n.w) dw``."""
    check_tensor(vertices, (None, 3), "vertices")
    res = bake_transfer(vertices.detach().cpu(), faces.cpu(), bands=1, kind="vector", num_rays=int(num_rays),
                        seed=int(seed), progress=False, return_ao=True)
    ao = torch.ones(vertices.shape[0], dtype=vertices.dtype)
    ao[res.vertex_index] = res.ao.to(vertices.dtype)
    return ao
