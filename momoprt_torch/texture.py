"""Self-occlusion correction of scan textures (paper Sec. 2.3, Eq. 7).

Scan colours captured under ambient light still hold the darkening of self-occlusion (eye sockets,
nostrils, the mouth). A model that renders self-shadowing explicitly would apply it twice, so the
shading due to self-occlusion is removed from the colours first, in linear colour::

    I_corrected = I - (R_shadowed - R_unshadowed)                                    (Eq. 7)

``R`` are per-vertex renders ``albedo / pi * E`` under the capture light with the mesh's own transfer
(shadowed, :func:`momoprt_torch.radiance.transfer_irradiance`) and without it (unshadowed,
:func:`momoprt_torch.radiance.unshadowed_transfer`). The albedo of the renders is estimated from the
colours themselves:

* ``albedo="per_vertex"`` (default): ``a_i = pi I_i / E_s,i`` (the albedo that explains each colour under
  the shadowed render), clamped to ``[0, max_albedo]``. Where the clamp is inactive ``R_shadowed = I``
  and Eq. 7 reduces *exactly* to the ratio ``I * E_unshadowed / E_shadowed``; the clamp bounds the
  correction where the occlusion is nearly total (deep inside the mouth) and the ratio would explode.
* ``albedo="mean"``: one least-squares albedo per channel for the whole scan; Eq. 7 then subtracts the
  shading difference of a uniformly coloured face (the additive reading of the paper, which leaves
  the local texture contrast unscaled).
* a tensor: the albedo to render with, used as given.

``mode="multiplicative"`` is the ratio variant ``I * R_unshadowed / R_shadowed`` (albedo cancels), the
linear map used by :func:`correct_texture_model`. Eq. 7 (``mode="additive"``) is the default.
In every case the shadowed irradiance is floored at ``min_visibility * E_unshadowed``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch

from .checks import ShapeError, check_shape, check_tensor
from .io import linear_to_srgb, srgb_to_linear
from .mesh import check_faces, vertex_normals
from .prt import bake_transfer
from .radiance import transfer_irradiance, unshadowed_transfer
from .sh import ambient_light, bands_from_coeffs

__all__ = ["CORRECTION_MODES", "correct_self_occlusion", "correct_texture_model", "self_occlusion_irradiance"]

CORRECTION_MODES = ("additive", "multiplicative")


def _bake(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    normals: torch.Tensor,
    bands: int,
    kind: str,
    options: Mapping[str, Any] | None,
) -> torch.Tensor:
    out = []
    for s in range(vertices.shape[0]):  # one bake per scan: every scan has its own geometry
        baked = bake_transfer(
            vertices[s], faces, normals=normals[s], bands=bands, kind=kind, **dict(options or {})
        )
        out.append(baked.transfer.to(vertices.dtype))
    return torch.stack(out)


def self_occlusion_irradiance(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    transfer: torch.Tensor | None = None,
    kind: str = "vector",
    normals: torch.Tensor | None = None,
    light: torch.Tensor | None = None,
    bands: int | None = None,
    bake_options: Mapping[str, Any] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Shadowed and unshadowed irradiance of a mesh under the capture light.

    Args:
        vertices: ``(V, 3)`` or ``(S, V, 3)`` (``S`` scans sharing the topology ``faces``).
        faces: ``(F, 3)`` int64, counter-clockwise from outside.
        transfer: the mesh's own transfer, ``(..., V, K)`` (vector) or ``(..., V, K, K)`` (matrix). If
            ``None`` it is baked with :func:`momoprt_torch.prt.bake_transfer` (``bake_options`` passed on).
        kind: ``"vector"`` or ``"matrix"``.
        normals: ``(..., V, 3)`` unit normals; default area-weighted vertex normals.
        light: ``(K, 3)`` capture light; default ambient of radiance 1 (``bands`` bands, default 3).
        bands: SH bands (default from ``transfer`` or ``light``, else 3).

    Returns:
        ``(E_shadowed, E_unshadowed)``, each ``(S, V, 3)`` (``S = 1`` for a single mesh).
    """
    check_tensor(vertices, ("...", "V", 3), "vertices")
    verts = vertices if vertices.dim() == 3 else vertices.unsqueeze(0)
    if verts.dim() != 3:
        raise ShapeError(f"vertices: expected shape (V, 3) or (S, V, 3), got {tuple(vertices.shape)}")
    check_faces(faces, verts.shape[1])
    if normals is None:
        normals = vertex_normals(verts, faces)
    else:
        check_tensor(normals, ("...", verts.shape[1], 3), "normals")
        normals = normals.to(verts.dtype).expand_as(verts)
    if transfer is not None:
        bands_t = bands_from_coeffs(transfer.shape[-1])
        if bands is not None and bands != bands_t:
            raise ShapeError(
                f"transfer: expected K = {bands * bands} for bands={bands}, got {tuple(transfer.shape)}"
            )
        bands = bands_t
    elif light is not None:
        bands = bands_from_coeffs(light.shape[-2])
    bands = bands or 3
    if light is None:
        light = ambient_light(bands, dtype=verts.dtype, device=verts.device)
    check_tensor(light, (bands * bands, 3), "light")
    light = light.to(verts.dtype)
    if transfer is None:
        transfer = _bake(verts, faces, normals, bands, kind, bake_options)
    spec = (
        ("...", verts.shape[1], bands * bands)
        if kind == "vector"
        else ("...", verts.shape[1], bands * bands, bands * bands)
    )
    if kind not in ("vector", "matrix"):
        raise ValueError(f"kind: expected 'vector' or 'matrix', got {kind!r}")
    check_tensor(transfer, spec, "transfer")
    transfer = transfer.to(verts.dtype)
    e_s = transfer_irradiance(transfer, light, kind, normals=normals if kind == "matrix" else None)
    e_u = transfer_irradiance(
        unshadowed_transfer(normals, bands, kind), light, kind, normals=normals if kind == "matrix" else None
    )
    if e_s.dim() == 2:
        e_s = e_s.unsqueeze(0)
    if e_s.dim() != 3:
        raise ShapeError(
            f"transfer: expected (V, ...) or (S, V, ...) with one transfer per scan, got "
            f"{tuple(transfer.shape)}"
        )
    try:
        e_s, e_u = torch.broadcast_tensors(e_s, e_u)
    except RuntimeError:
        raise ShapeError(
            f"transfer: expected one transfer per scan ({verts.shape[0]}), got {tuple(transfer.shape)}"
        ) from None
    return e_s, e_u


def _ratio(e_s: torch.Tensor, e_u: torch.Tensor, min_visibility: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Floored shadowed irradiance and the ratio ``E_u / E_s``; 1 where the unshadowed light is ~0."""
    lit = e_u > 1e-12
    e_s_floor = torch.maximum(e_s, min_visibility * e_u)
    ratio = torch.where(
        lit, e_u / torch.where(lit, e_s_floor, torch.ones_like(e_s_floor)), torch.ones_like(e_u)
    )
    return e_s_floor, ratio


def correct_self_occlusion(
    colors: torch.Tensor,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    transfer: torch.Tensor | None = None,
    kind: str = "vector",
    normals: torch.Tensor | None = None,
    light: torch.Tensor | None = None,
    srgb: bool = False,
    mode: str = "additive",
    albedo: str | torch.Tensor = "per_vertex",
    max_albedo: float = 1.0,
    min_visibility: float = 0.05,
    bands: int | None = None,
    bake_options: Mapping[str, Any] | None = None,
) -> torch.Tensor:
    """Remove self-occlusion shading from per-vertex scan colours (Eq. 7; see the module docstring).

    Args:
        colors: ``(V, 3)`` or ``(S, V, 3)`` colours captured under ``light``.
        vertices: ``(V, 3)`` or ``(S, V, 3)`` scan geometry (registered to one topology).
        faces: ``(F, 3)`` int64.
        transfer: the scans' own transfer (``(..., V, K)`` or ``(..., V, K, K)``); baked if ``None``.
        kind: ``"vector"`` or ``"matrix"``.
        normals: ``(..., V, 3)``; default vertex normals.
        light: ``(K, 3)`` capture light; default ambient of radiance 1.
        srgb: ``colors`` are sRGB-encoded in [0, 1]: decoded before and re-encoded after the correction
            (the output is then clamped to [0, 1]).
        mode: ``"additive"`` (Eq. 7) or ``"multiplicative"`` (``I * R_unshadowed / R_shadowed``).
        albedo: ``"per_vertex"``, ``"mean"`` or a tensor broadcastable to ``(S, V, 3)`` (additive mode).
        max_albedo: upper clamp of estimated albedo (a reflectance cannot exceed 1).
        min_visibility: floor of ``E_shadowed / E_unshadowed``; bounds the correction factor by
            ``1 / min_visibility``.
        bands: SH bands (default from ``transfer`` / ``light``, else 3).
        bake_options: keyword arguments of :func:`momoprt_torch.prt.bake_transfer` when baking.

    Returns:
        Corrected colours with the shape and colour space of ``colors``, non-negative.

    Example:
        >>> import trimesh
        >>> m = trimesh.creation.icosphere(1)
        >>> v, f = torch.tensor(m.vertices), torch.tensor(m.faces)
        >>> n = torch.tensor(m.vertex_normals)
        >>> t = unshadowed_transfer(n, 3, "vector")                # convex: no self-occlusion
        >>> c = torch.full((len(v), 3), 0.4, dtype=torch.float64)
        >>> bool(torch.allclose(correct_self_occlusion(c, v, f, t, normals=n), c))
        True
    """
    if mode not in CORRECTION_MODES:
        raise ValueError(f"mode: expected one of {CORRECTION_MODES}, got {mode!r}")
    if not 0.0 < min_visibility <= 1.0:
        raise ValueError(f"min_visibility: expected a value in (0, 1], got {min_visibility}")
    check_tensor(colors, ("...", "V", 3), "colors")
    if colors.dim() not in (2, 3):
        raise ShapeError(f"colors: expected shape (V, 3) or (S, V, 3), got {tuple(colors.shape)}")
    check_shape(vertices, ("...", colors.shape[-2], 3), "vertices")
    if srgb and bool(((colors < 0) | (colors > 1)).any()):
        raise ValueError("colors: sRGB input must lie in [0, 1]")
    e_s, e_u = self_occlusion_irradiance(vertices, faces, transfer, kind, normals, light, bands, bake_options)
    lin = srgb_to_linear(colors) if srgb else colors
    lin_b = lin.to(e_s.dtype).expand(e_s.shape[0], -1, -1) if lin.dim() == 2 else lin.to(e_s.dtype)
    if lin_b.shape[0] != e_s.shape[0]:
        if e_s.shape[0] == 1:
            e_s, e_u = e_s.expand_as(lin_b), e_u.expand_as(lin_b)
        else:
            raise ShapeError(
                f"colors: expected {e_s.shape[0]} scans to match vertices/transfer, got {lin_b.shape[0]}"
            )
    e_s_floor, ratio = _ratio(e_s, e_u, min_visibility)
    if mode == "multiplicative":
        out = lin_b * ratio
    else:
        if isinstance(albedo, str):
            if albedo == "per_vertex":
                a = math.pi * lin_b / e_s_floor.clamp_min(1e-12)
            elif albedo == "mean":
                # Least squares I ~ a / pi * E_s per channel over the scan.
                a = (
                    math.pi
                    * (lin_b * e_s).sum(-2, keepdim=True)
                    / (e_s * e_s).sum(-2, keepdim=True).clamp_min(1e-12)
                )
            else:
                raise ValueError(f"albedo: expected 'per_vertex', 'mean' or a tensor, got {albedo!r}")
            a = a.clamp(0.0, max_albedo)
        else:
            a = torch.as_tensor(albedo, dtype=lin_b.dtype, device=lin_b.device)
            try:
                a = a.expand_as(lin_b)
            except RuntimeError:
                raise ShapeError(
                    f"albedo: expected a tensor broadcastable to {tuple(lin_b.shape)}, got {tuple(a.shape)}"
                ) from None
        r_shadowed = a / math.pi * e_s_floor
        r_unshadowed = a / math.pi * e_u
        out = lin_b - (r_shadowed - r_unshadowed)
    out = out.clamp_min(0.0)
    if lin.dim() == 2:
        if out.shape[0] != 1:
            raise ShapeError(
                f"colors: a single (V, 3) colour set needs a single mesh, got {out.shape[0]} scans"
            )
        out = out[0]
    out = out.to(colors.dtype)
    return linear_to_srgb(out) if srgb else out


def correct_texture_model(
    mean: torch.Tensor,
    basis: torch.Tensor | None,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    transfer: torch.Tensor | None = None,
    kind: str = "vector",
    normals: torch.Tensor | None = None,
    light: torch.Tensor | None = None,
    min_visibility: float = 0.05,
    bands: int | None = None,
    bake_options: Mapping[str, Any] | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Correct a linear (PCA) albedo model for the self-occlusion of a shape (usually the mean shape).

    A PCA model must stay linear, so this uses the linear form of Eq. 7 with per-vertex albedo: every
    colour of vertex ``i`` is scaled by ``E_unshadowed,i / E_shadowed,i`` (exactly Eq. 7 wherever the
    albedo clamp of :func:`correct_self_occlusion` is inactive). To correct every scan with its own
    geometry before PCA, call :func:`correct_self_occlusion` on the ``(S, V, 3)`` scans instead.

    Args:
        mean: ``(V, 3)`` linear albedo mean.
        basis: ``(V, 3, M)`` linear basis (or ``None``).
        vertices: ``(V, 3)`` the shape whose occlusion is in the colours.
        faces, transfer, kind, normals, light, min_visibility, bands, bake_options: as in
            :func:`correct_self_occlusion`.

    Returns:
        ``(mean', basis')``.
    """
    sizes = check_tensor(mean, ("V", 3), "mean")
    if basis is not None:
        check_tensor(basis, ("V", 3, None), "basis", sizes)
    check_tensor(vertices, ("V", 3), "vertices", sizes)
    e_s, e_u = self_occlusion_irradiance(vertices, faces, transfer, kind, normals, light, bands, bake_options)
    if e_s.shape[0] != 1:
        raise ShapeError(f"transfer: expected the transfer of one shape, got {e_s.shape[0]}")
    _, ratio = _ratio(e_s[0], e_u[0], min_visibility)
    ratio = ratio.to(mean.dtype)
    return mean * ratio, (None if basis is None else basis * ratio.unsqueeze(-1))
