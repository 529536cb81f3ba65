"""The full differentiable renderer: camera -> rasterize -> interpolate -> shade -> (antialias) -> image."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import nn

from ..checks import ShapeError, check_finite, check_tensor, check_unit_vectors
from ..io import linear_to_srgb
from ..mesh import check_faces, safe_normalize, vertex_normals
from ..radiance import cosine_lobe, vecmat
from .antialias import antialias as antialias_image
from .antialias import edge_neighbours
from .camera import Camera
from .interpolation import interpolate_pixels, interpolate_rows, scatter_pixels
from .rasterizer import DEFAULT_CHUNK_SIZE, Fragments, rasterize
from .shading import (
    SHADING_MODES,
    TransferLike,
    batch_light,
    irradiance_from_transferred,
    lambertian,
    resolve_transfer,
    transfer_kind,
    transferred_light,
    unshadowed_transfer,
    vertex_irradiance,
)

__all__ = ["RenderOutput", "Renderer", "expand_transfer", "render", "shade_fragments"]


@dataclass
class RenderOutput:
    """What :func:`render` returns.

    Attributes:
        image: ``(B, H, W, 3)`` linear RGB (sRGB-encoded if ``srgb=True`` was asked).
        mask: ``(B, H, W)`` bool, pixels covered by the mesh.
        fragments: the rasterization result.
        pixel_irradiance: ``(P, 3)`` irradiance ``E`` of the covered pixels (per-pixel mode), else ``None``.
        irradiance: ``(B, H, W, 3)`` the same as an image (zero elsewhere), built on first access.
    """

    image: torch.Tensor
    mask: torch.Tensor
    fragments: Fragments
    pixel_irradiance: torch.Tensor | None = None

    @functools.cached_property
    def irradiance(self) -> torch.Tensor | None:
        e = self.pixel_irradiance
        return None if e is None else scatter_pixels(e, self.fragments)


def shade_fragments(
    fragments: Fragments,
    normals: torch.Tensor,
    albedo: torch.Tensor,
    light: torch.Tensor,
    transfer: torch.Tensor | None = None,
    per_pixel: bool = True,
    transfer_vertices: torch.Tensor | None = None,
    transferred: torch.Tensor | None = None,
    shadow_per_pixel: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Radiance of the covered pixels ``(P, 3)`` (and their irradiance ``(P, 3)`` in per-pixel mode).

    Per vertex (Gouraud): shade the vertices, interpolate the colours. Per pixel (the paper's choice):
    interpolate the normals (renormalised), albedo and transfer (``T l`` for matrices, ``t . l`` for
    vectors, which is the same as interpolating ``t`` by linearity), then shade every pixel.

    A matrix transfer of some vertices only (``transfer_vertices``, the others unshadowed: ``T = I``), or its
    ``T l`` (``transferred`` ``(B, S, K, 3)``, e.g. from :meth:`TransferRegression.transferred_light`), is
    shaded as the local model plus the shadow term ``A_l Y(n)^T (T - I) l``, evaluated only at the pixels
    whose triangle touches a transferred vertex: the same numbers as expanding the transfer to every vertex
    (``shadow_per_pixel=True``), or, cheaper, with the shadow term evaluated at the vertices and interpolated
    (``shadow_per_pixel=False``; the unshadowed part stays per pixel).
    """
    bsz = fragments.triangle_id.shape[0]
    light = batch_light(light, bsz)
    nv = normals.shape[1]
    partial = transfer is not None and transfer_vertices is not None
    if partial and (not per_pixel or transfer_kind(transfer, transfer_vertices.numel(),
                                                   light.shape[1]) == "vector"):
        transfer = expand_transfer(transfer, transfer_vertices, normals)
        transfer_vertices = None
    if not per_pixel:
        if transferred is not None:
            raise ValueError("transferred: per-pixel shading only (pass the transfer itself for "
                             "per_pixel=False)")
        e_v = vertex_irradiance(normals, light, transfer)
        return interpolate_pixels(lambertian(albedo, e_v), fragments), None
    alb = interpolate_pixels(albedo, fragments)
    pb = fragments.pixel_batch
    bands = math.isqrt(light.shape[1])
    if transfer_vertices is not None and (transferred is not None or transfer is not None):
        if transferred is None:
            t = transfer if transfer.dim() == 4 else transfer.unsqueeze(0)
            transferred = transferred_light(t.expand(bsz, -1, -1, -1).to(normals.dtype), light)
        e = _pixel_shadow_residual(fragments, normals, light, transferred, transfer_vertices, bands,
                                   shadow_per_pixel)
    elif transfer is None:
        n = safe_normalize(interpolate_pixels(normals, fragments))
        e = _pixel_local(n, light, pb, bands)
    elif transfer_kind(transfer, nv, light.shape[1]) == "vector":
        t = transfer if transfer.dim() == 3 else transfer.unsqueeze(0)
        e = interpolate_pixels(torch.matmul(t.to(normals.dtype), light.to(normals.dtype)), fragments)
    else:
        t = transfer if transfer.dim() == 4 else transfer.unsqueeze(0)
        tl = transferred_light(t.expand(bsz, -1, -1, -1).to(normals.dtype), light)  # (B, V, K, 3)
        k = tl.shape[2]
        tl_p = interpolate_pixels(tl.reshape(bsz, nv, k * 3), fragments).view(-1, k, 3)
        n = safe_normalize(interpolate_pixels(normals, fragments))
        e = irradiance_from_transferred(n, tl_p)
    return lambertian(alb, e), e


def _pixel_shadow_residual(fragments: Fragments, normals: torch.Tensor, light: torch.Tensor, tl: torch.Tensor,
                           index: torch.Tensor, bands: int, per_pixel: bool = True) -> torch.Tensor:
    """Per-pixel irradiance ``(P, 3)`` with ``T l`` ``(B, S, K, 3)`` on the rows ``index`` and ``T = I``
    elsewhere. Where most pixels touch those rows, ``T l`` is interpolated everywhere (as for a full
    transfer); otherwise the image is shaded as local plus the shadow term on the touched pixels alone."""
    bsz, nv = normals.shape[:2]
    if tl.dim() != 4 or tl.shape[1] != index.numel() or tl.shape[0] not in (1, bsz):
        raise ShapeError(f"transferred: expected shape (B, {index.numel()}, K, 3) for the transfer rows, got "
                         f"{tuple(tl.shape)}")
    lt = light.to(normals.dtype)
    tl = tl.to(normals.dtype).expand(bsz, -1, -1, -1)
    k = tl.shape[2]
    n = safe_normalize(interpolate_pixels(normals, fragments))
    carries = torch.zeros(nv, dtype=torch.bool, device=normals.device)
    carries[index] = True
    touched = torch.nonzero(carries[fragments.pixel_vertices].any(1)).squeeze(1)
    if per_pixel and touched.numel() > 0.75 * n.shape[0]:  # most pixels: one pass over T l
        full = lt[:, None].expand(bsz, nv, k, 3).reshape(bsz, nv, k * 3).contiguous()
        full = full.index_copy(1, index, tl.reshape(bsz, -1, k * 3))
        return irradiance_from_transferred(n, interpolate_pixels(full, fragments).view(-1, k, 3))
    lobe = cosine_lobe(n, bands)  # (P, K), shared by both terms
    e = _lobe_times_light(lobe, lt, fragments.pixel_batch)
    if touched.numel() == 0:
        return e
    residual = tl - lt[:, None]  # (B, S, K, 3): the shadow, zero where unoccluded
    sub = fragments.select(touched)
    if per_pixel:
        r = interpolate_rows(residual.reshape(bsz, -1, k * 3), index, nv, sub).view(-1, k, 3)
        shadow = vecmat(lobe.index_select(0, touched), r)
    else:  # the shadow term at the vertices (their own normals), interpolated like a colour
        n_rows = normals.index_select(1, index)
        lobe_v = cosine_lobe(n_rows, bands)  # (B, S, K)
        shadow_v = vecmat(lobe_v, residual)  # (B, S, 3)
        shadow = interpolate_rows(shadow_v, index, nv, sub)
    return e.index_add(0, touched, shadow)


def _lobe_times_light(lobe: torch.Tensor, light: torch.Tensor, pixel_batch: torch.Tensor) -> torch.Tensor:
    """``sum_k lobe_pk l_k`` ``(P, 3)`` with one light ``(1, K, 3)`` or one per batch element ``(B, K,
    3)``."""
    if light.shape[0] == 1:
        return lobe @ light[0]
    return torch.bmm(lobe.unsqueeze(1), light.index_select(0, pixel_batch)).squeeze(1)


def _pixel_local(n: torch.Tensor, light: torch.Tensor, pixel_batch: torch.Tensor, bands: int) -> torch.Tensor:
    lobe = cosine_lobe(n, bands)
    return _lobe_times_light(lobe, light.to(n.dtype), pixel_batch)


def render(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    albedo: torch.Tensor,
    light: torch.Tensor,
    camera: Camera,
    *,
    shading: str = "local",
    transfer: TransferLike | None = None,
    theta: torch.Tensor | None = None,
    normals: torch.Tensor | None = None,
    per_pixel: bool = True,
    antialias: bool = False,
    cull_backfaces: bool = False,
    background: float | torch.Tensor = 0.0,
    srgb: bool = False,
    neighbours: torch.Tensor | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    transfer_vertices: torch.Tensor | None = None,
    shadow_per_pixel: bool = True,
) -> RenderOutput:
    """Render shaded meshes.

    Args:
        vertices: ``(B, V, 3)`` or ``(V, 3)`` vertices in the frame of the light (model space for PRT
            transfer, which is baked in model space; use ``camera.with_pose`` to pose the head).
        faces: ``(F, 3)`` int64.
        albedo: ``(B, V, 3)`` or ``(V, 3)`` linear RGB reflectance.
        light: ``(K, 3)`` or ``(B, K, 3)`` SH light.
        camera: ``B`` cameras or one.
        shading: ``"local"`` (unshadowed), ``"momo_prt"`` or ``"full_prt"`` (both shade with the given
            transfer; they differ in where it comes from).
        transfer: for the PRT modes: vector ``(B, V, K)`` or matrix ``(B, V, K, K)`` transfer (or
            without ``B``), or a callable returning one, called as ``transfer(theta)`` (e.g. a
            ``TransferRegression``) or ``transfer()``.
        theta: argument for a callable ``transfer``.
        normals: ``(B, V, 3)`` unit vertex normals (computed from the vertices if not given).
        per_pixel: shade per pixel (interpolated normals and transfer) or per vertex (Gouraud).
        antialias: analytic silhouette antialiasing (gives gradients along the outline).
        cull_backfaces: skip back-facing triangles.
        background: scalar or ``(3,)`` linear background colour.
        srgb: return an sRGB-encoded image instead of linear.
        neighbours: cached ``edge_neighbours(faces)`` for ``antialias``.
        chunk_size: rasterizer memory bound.
        transfer_vertices: ``(V_t,)`` mesh vertex ids of the transfer rows when the transfer covers
            only some vertices (default: a callable's ``vertex_index`` if its rows are fewer than the
            mesh's); the other vertices are shaded unshadowed (local), and shadows cost only where the
            image touches the rows (a matrix :class:`~momoprt_torch.TransferRegression` also forms ``T l``
            directly, the light contracted into its basis once for a given light).
        shadow_per_pixel: per-pixel shading evaluates the shadow term ``A_l Y(n)^T (T - I) l`` per pixel
            (exact, the paper) or at the vertices, interpolated (cheaper; error:
            ``scripts/transfer_limit.py``).

    Returns:
        :class:`RenderOutput`.

    Example:
        >>> import torch
        >>> from momoprt_torch.rendering import face_camera, render
        >>> from momoprt_torch.sh import ambient_light
        >>> v = torch.tensor([[-50.0, -50, 0], [50, -50, 0], [0, 50, 0]])
        >>> out = render(v, torch.tensor([[0, 1, 2]]), torch.full((3, 3), 0.5), ambient_light(),
        ...              face_camera(32))
        >>> out.image.shape, round(float(out.image[0, 16, 16, 0]), 3)
        (torch.Size([1, 32, 32, 3]), 0.5)
    """
    if shading not in SHADING_MODES:
        raise ValueError(f"shading: expected one of {SHADING_MODES}, got {shading!r}")
    if vertices.dim() == 2:
        vertices = vertices.unsqueeze(0)
    check_tensor(vertices, (None, None, 3), "vertices")
    if vertices.shape[0] == 0:
        raise ShapeError(f"vertices: expected at least one mesh (B >= 1), got {tuple(vertices.shape)}")
    check_faces(faces, vertices.shape[1])
    faces = faces.to(device=vertices.device, dtype=torch.int64)
    bsz = max(vertices.shape[0], camera.batch_size)
    if albedo.dim() == 2:
        albedo = albedo.unsqueeze(0)
    check_tensor(albedo, (None, vertices.shape[1], 3), "albedo")
    if albedo.shape[0] not in (1, bsz):
        raise ShapeError(f"albedo: expected batch 1 or {bsz}, got {tuple(albedo.shape)}")
    t = tl = None
    if shading != "local":
        if transfer is None:
            raise ValueError(
                f"shading={shading!r} needs transfer: a (B, V, K) or (B, V, K, K) tensor or a callable "
                "(TransferRegression for momo_prt, a bake for full_prt)"
            )
        index = None if isinstance(transfer, torch.Tensor) else getattr(transfer, "vertex_index", None)
        if transfer_vertices is None and isinstance(index,
                                                    torch.Tensor) and index.numel() != vertices.shape[1]:
            transfer_vertices = index
        if per_pixel and getattr(transfer, "kind", None) == "matrix" and hasattr(transfer,
                                                                                 "transferred_light"):
            if theta is None:
                raise ValueError("theta: a TransferRegression transfer needs its driving coefficients (B, P)")
            tl = transfer.transferred_light(theta, light)
            check_finite(tl, "transfer")
            transfer_vertices = index if transfer_vertices is None else transfer_vertices
            tb = tl.shape[0]
        else:
            t = resolve_transfer(transfer, theta)
            check_finite(t, "transfer")  # one reduction; NaN transfer would render NaN pixels
            rows = vertices.shape[1] if transfer_vertices is None else transfer_vertices.numel()
            matrix = t.dim() == 4 or (t.dim() == 3 and t.shape[-1] == t.shape[-2] and t.shape[0] == rows)
            tb = t.shape[0] if t.dim() == (4 if matrix else 3) else 1
        if tb not in (1, bsz):
            raise ShapeError(f"transfer: got a batch of {tb} transfers (e.g. {tb} thetas) for {bsz} "
                             "mesh(es) and "
                             f"camera(s); pass one theta per mesh, or expand the vertices to the batch")
    if normals is None:
        normals = vertex_normals(vertices, faces)
    else:
        check_unit_vectors(normals, "normals")  # zero / NaN normals would silently shade as +z
    if normals.dim() == 2:
        normals = normals.unsqueeze(0)
    normals = normals.expand(bsz, -1, -1)
    if transfer_vertices is not None:
        transfer_vertices = transfer_vertices.to(device=vertices.device, dtype=torch.int64)
        nv = vertices.shape[1]
        if transfer_vertices.numel() and (int(transfer_vertices.min()) < 0
                                          or int(transfer_vertices.max()) >= nv):
            raise ShapeError(f"transfer_vertices: expected mesh vertex ids in [0, {nv}), got range "
                             f"[{int(transfer_vertices.min())}, {int(transfer_vertices.max())}]")
    frags = rasterize(vertices, faces, camera, cull_backfaces=cull_backfaces, chunk_size=chunk_size)
    radiance, e = shade_fragments(frags, normals, albedo.expand(bsz, -1, -1), light, t, per_pixel,
                                  transfer_vertices, transferred=tl, shadow_per_pixel=shadow_per_pixel)
    image = scatter_pixels(radiance, frags, background)
    if antialias:
        image = antialias_image(image, frags, vertices, faces, camera, neighbours)
    if srgb:
        image = linear_to_srgb(image)
    return RenderOutput(image=image, mask=frags.mask, fragments=frags, pixel_irradiance=e)


def expand_transfer(t: torch.Tensor, index: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """Transfer of a vertex subset (a baked or regressed region) -> transfer of every vertex, the others
    unshadowed (``A_l Y(n)`` / identity), so that a scene pays for shadows only where it needs them.

    Args:
        t: vector ``(S, K)`` / ``(B, S, K)`` or matrix ``(S, K, K)`` / ``(B, S, K, K)`` transfer of the
            ``S`` vertices in ``index``.
        index: ``(S,)`` int64 vertex indices of the rows of ``t``.
        normals: ``(B, V, 3)`` unit normals of the current shape (for the unshadowed rows).

    Returns:
        ``(B, V, K)`` or ``(B, V, K, K)``; differentiable in ``t`` and ``normals``.

    Example:
        >>> n = torch.nn.functional.normalize(torch.randn(1, 5, 3), dim=-1)
        >>> expand_transfer(torch.zeros(2, 9), torch.tensor([0, 3]), n).shape
        torch.Size([1, 5, 9])
    """
    bsz = normals.shape[0]
    matrix = t.dim() == 4 or (t.dim() == 3 and t.shape[-1] == t.shape[-2] and t.shape[0] == index.numel())
    if t.dim() == (3 if matrix else 2):
        t = t.unsqueeze(0)
    if t.shape[1] != index.numel():
        raise ShapeError(f"transfer: expected {index.numel()} rows for transfer_vertices, got "
                         f"{tuple(t.shape)}")
    nv = normals.shape[1]
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= nv):
        raise ShapeError(f"transfer_vertices: expected mesh vertex ids in [0, {nv}), got range "
                         f"[{int(index.min())}, {int(index.max())}]")
    k = t.shape[2]
    bands = math.isqrt(k)
    full = unshadowed_transfer(normals.to(t.dtype), bands, "matrix" if matrix else "vector")
    full = full.expand(max(bsz, t.shape[0]), *full.shape[1:]).contiguous()
    return full.index_copy(1, index, t.expand(full.shape[0], *t.shape[1:]))


class Renderer(nn.Module):
    """A renderer for one mesh topology: holds the faces (and edge adjacency for antialiasing) as
    buffers and the shading configuration; ``forward`` is :func:`render`.

    Args:
        faces: ``(F, 3)`` int64.
        shading: ``"local"``, ``"momo_prt"`` or ``"full_prt"``.
        per_pixel: per-pixel (paper) or per-vertex (Gouraud) shading.
        antialias: analytic silhouette antialiasing.
        cull_backfaces: skip back-facing triangles.
        background: linear background colour (scalar or 3 values).
        srgb: output sRGB instead of linear.
        transfer: default transfer source for the PRT modes (a tensor, or a module/callable such as
            ``TransferRegression``; a module is registered as a submodule).

    Example:
        >>> import torch
        >>> from momoprt_torch.rendering import Renderer, face_camera
        >>> from momoprt_torch.sh import ambient_light
        >>> r = Renderer(torch.tensor([[0, 1, 2]]))
        >>> v = torch.tensor([[[-50.0, -50, 0], [50, -50, 0], [0, 50, 0]]])
        >>> r(v, torch.full((1, 3, 3), 0.5), ambient_light(), face_camera(16)).image.shape
        torch.Size([1, 16, 16, 3])
    """

    def __init__(
        self,
        faces: torch.Tensor,
        shading: str = "local",
        per_pixel: bool = True,
        antialias: bool = False,
        cull_backfaces: bool = False,
        background=0.0,
        srgb: bool = False,
        transfer: TransferLike | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> None:
        super().__init__()
        if shading not in SHADING_MODES:
            raise ValueError(f"shading: expected one of {SHADING_MODES}, got {shading!r}")
        faces = torch.as_tensor(faces, dtype=torch.int64)
        check_faces(faces, int(faces.max()) + 1 if faces.numel() else 0)
        self.register_buffer("faces", faces.contiguous())
        self.register_buffer("neighbours",
                             edge_neighbours(faces) if antialias else torch.zeros(0, 3, dtype=torch.int64))
        bg = torch.as_tensor(background, dtype=torch.float32).reshape(-1)
        if bg.numel() not in (1, 3):
            raise ShapeError(f"background: expected a scalar or 3 values, got {tuple(bg.shape)}")
        self.register_buffer("background", bg.expand(3).clone())
        self.shading = shading
        self.per_pixel = per_pixel
        self.antialias = antialias
        self.cull_backfaces = cull_backfaces
        self.srgb = srgb
        self.chunk_size = chunk_size
        if isinstance(transfer, nn.Module):
            self.transfer = transfer
        else:
            self._transfer = transfer

    def _default_transfer(self):
        if "transfer" in self._modules:
            return self._modules["transfer"]
        return getattr(self, "_transfer", None)

    def forward(
        self,
        vertices: torch.Tensor,
        albedo: torch.Tensor,
        light: torch.Tensor,
        camera: Camera,
        *,
        transfer: TransferLike | None = None,
        theta: torch.Tensor | None = None,
        normals: torch.Tensor | None = None,
    ) -> RenderOutput:
        """Render; see :func:`render` for the arguments."""
        bg = self.background
        return render(
            vertices, self.faces, albedo, light, camera,
            shading=self.shading,
            transfer=transfer if transfer is not None else self._default_transfer(),
            theta=theta, normals=normals, per_pixel=self.per_pixel, antialias=self.antialias,
            cull_backfaces=self.cull_backfaces, background=bg, srgb=self.srgb,
            neighbours=self.neighbours if self.antialias else None, chunk_size=self.chunk_size,
        )

    def extra_repr(self) -> str:
        return (f"faces={self.faces.shape[0]}, shading={self.shading!r}, per_pixel={self.per_pixel}, "
                f"antialias={self.antialias}, cull_backfaces={self.cull_backfaces}")
