"""A slow, obvious rasterizer for tiny meshes: the reference the fast one is tested against.

Every pixel is tested against every triangle in one dense float64 ``(B, H*W, F)`` computation with the
textbook pipeline: clip triangles against the near plane in 3D (Sutherland-Hodgman, a triangle becomes
at most two), project, test pixel centres with 2D edge functions and the same top-left tie rule, keep the
nearest, then intersect the pixel ray with the winning triangle's plane (Cramer's rule) for barycentrics
and depth. Nothing is binned, tiled or packed. Memory grows as ``B * H * W * F``: use it only for tiny
meshes and images.
"""

from __future__ import annotations

import torch

from ..checks import ShapeError
from .camera import Camera
from .rasterizer import SUBPIXEL_BITS, Fragments, vertices_to_camera

__all__ = ["rasterize_reference"]

_MAX_PAIRS = 50_000_000


def _near_crossing(a: torch.Tensor, b: torch.Tensor, near: float) -> torch.Tensor:
    """The point of each segment ``a -> b`` (``(..., 3)``) at ``z = near``."""
    dz = torch.where(b[..., 2] != a[..., 2], b[..., 2] - a[..., 2], torch.ones_like(a[..., 2]))
    return a + ((near - a[..., 2]) / dz).unsqueeze(-1) * (b - a)


def _clip_near(p: torch.Tensor, near: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Clip ``(B, F, 3, 3)`` camera-space triangles to ``z >= near``.

    Returns sub-triangles ``(B, 2F, 3, 3)``, their source face ``(2F,)`` and validity ``(B, 2F)``.
    """
    bsz, nf = p.shape[:2]
    z = p[..., 2]
    inside = z >= near
    count = inside.sum(-1)

    # Rotate corners so that the lone vertex (the only one in front, or the only one behind) is corner 0:
    # rotation keeps the winding.
    lone = torch.where(count == 1, inside.to(torch.int64).argmax(-1), (~inside).to(torch.int64).argmax(-1))
    order = (lone.unsqueeze(-1) + torch.arange(3, device=p.device)) % 3
    q = torch.gather(p, 2, order.unsqueeze(-1).expand(bsz, nf, 3, 3))
    a, b, c = q[:, :, 0], q[:, :, 1], q[:, :, 2]
    ab, ca = _near_crossing(a, b, near), _near_crossing(c, a, near)
    # one vertex in front: (a, ab, ca); two in front (a behind): (ab, b, c) and (ab, c, ca)
    one = torch.stack([a, ab, ca], 2)
    two_1 = torch.stack([ab, b, c], 2)
    two_2 = torch.stack([ab, c, ca], 2)
    full = count.eq(3).view(bsz, nf, 1, 1)
    first = torch.where(full, p, torch.where(count.eq(1).view(bsz, nf, 1, 1), one, two_1))
    second = torch.where(count.eq(2).view(bsz, nf, 1, 1), two_2, p)
    tris = torch.cat([first, second], 1)
    src = torch.cat([torch.arange(nf, device=p.device)] * 2)
    valid = torch.cat([count > 0, count == 2], 1)
    return tris, src, valid


def rasterize_reference(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    camera: Camera,
    *,
    cull_backfaces: bool = False,
    snap: bool = True,
) -> Fragments:
    """Brute-force rasterization with the conventions of :func:`~momoprt_torch.rendering.rasterize`.

    Args:
        vertices: ``(B, V, 3)`` or ``(V, 3)`` world vertices.
        faces: ``(F, 3)``.
        camera: ``B`` cameras or one.
        cull_backfaces: drop triangles appearing clockwise on the image.
        snap: snap projected vertices to the rasterizer's 1/256-pixel grid for coverage (as the fast
            rasterizer does), so that coverage agrees exactly; barycentrics and depth always use the
            exact geometry.

    Returns:
        :class:`Fragments` (barycentrics and depth differentiable).
    """
    v_cam, faces = vertices_to_camera(vertices, faces, camera)
    bsz = v_cam.shape[0]
    cam = camera.expand(bsz) if camera.batch_size != bsz else camera
    h, w = cam.height, cam.width
    nf = faces.shape[0]
    if bsz * h * w * 2 * max(nf, 1) > _MAX_PAIRS:
        raise ShapeError(f"rasterize_reference: {bsz}x{h}x{w} pixels x {nf} faces is too large for the "
                         "dense reference")
    tris, src, valid = _clip_near(v_cam.detach().to(torch.float64)[:, faces], float(cam.near))  # (B, T, 3, 3)
    scr, invz = _screen(tris, cam, snap)
    tri_id = _nearest_triangle(scr, invz, src, valid, cam, nf, cull_backfaces)
    pix, fid, bidx, bary_p, depth_p = _ray_barycentrics(v_cam, faces, cam, tri_id)
    return Fragments(tri_id, pix, bary_p, fid, bidx, faces.index_select(0, fid), depth_p)


def _screen(tris: torch.Tensor, cam: Camera, snap: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-space triangles ``(B, T, 3, 3)`` -> pixel coordinates ``(B, T, 3, 2)`` (snapped to the
    rasterizer's subpixel grid when ``snap``) and the per-corner ``1/z`` (``z``, orthographic)."""
    f = cam.focal.detach().to(torch.float64)[:, None, None, :]
    c = cam.principal.detach().to(torch.float64)[:, None, None, :]
    if cam.orthographic:
        scr, invz = tris[..., :2] * f + c, tris[..., 2]
    else:
        zt = torch.where(tris[..., 2] > 0, tris[..., 2], torch.ones_like(tris[..., 2]))
        scr, invz = tris[..., :2] / zt.unsqueeze(-1) * f + c, 1.0 / zt
    if snap:
        s = float(2**SUBPIXEL_BITS)
        scr = torch.round(scr * s) / s
    return scr, invz


def _nearest_triangle(scr: torch.Tensor, invz: torch.Tensor, src: torch.Tensor, valid: torch.Tensor,
                      cam: Camera, nf: int, cull_backfaces: bool) -> torch.Tensor:
    """Every pixel against every (clipped) triangle: the top-left rule for coverage, the nearest depth,
    then the smallest source face among exact ties. ``(B, H, W)`` face ids, -1 for background."""
    bsz, h, w, near = scr.shape[0], cam.height, cam.width, float(cam.near)
    X, Y = scr[..., 0], scr[..., 1]  # (B, T, 3)
    area2 = (X[..., 1] - X[..., 0]) * (Y[..., 2] - Y[..., 0]) - (Y[..., 1] - Y[..., 0]) * (
        X[..., 2] - X[..., 0]
    )
    valid = valid & (area2 != 0)
    if cull_backfaces:
        valid = valid & (area2 < 0)
    sgn = torch.sign(area2)
    vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    px = (uu.reshape(1, -1, 1) + 0.5).to(X.device)
    py = (vv.reshape(1, -1, 1) + 0.5).to(X.device)
    covered = valid.unsqueeze(1).expand(bsz, h * w, -1).clone()
    ebary = []
    for i in range(3):
        a, b = (i + 1) % 3, (i + 2) % 3
        ax = (-(Y[..., b] - Y[..., a]) * sgn).unsqueeze(1)
        by = ((X[..., b] - X[..., a]) * sgn).unsqueeze(1)
        e = ax * (px - X[..., a].unsqueeze(1)) + by * (py - Y[..., a].unsqueeze(1))
        # e(p + (eps, eps^2)) = e(p) + ax eps + by eps^2: the sign of the first non-zero term decides.
        covered &= (e > 0) | ((e == 0) & ((ax > 0) | ((ax == 0) & (by > 0))))
        ebary.append(e)
    # perspective-correct depth of every candidate, through interpolated 1/z (or z, orthographic)
    etot = ebary[0] + ebary[1] + ebary[2]
    etot = torch.where(etot != 0, etot, torch.ones_like(etot))
    q = sum(ebary[i] * invz[..., i].unsqueeze(1) for i in range(3)) / etot
    depth = q if cam.orthographic else 1.0 / q
    covered &= depth >= near
    big = torch.tensor(float("inf"), dtype=torch.float64, device=X.device)
    dmat = torch.where(covered, depth, big)
    best = dmat.amin(-1, keepdim=True)
    cand = covered & (dmat == best)
    src_b = src.view(1, 1, -1).expand_as(cand)
    face = torch.where(cand, src_b, torch.full_like(src_b, nf)).amin(-1)
    return torch.where(face < nf, face, torch.full_like(face, -1)).reshape(bsz, h, w)


def _ray_barycentrics(v_cam: torch.Tensor, faces: torch.Tensor, cam: Camera, tri_id: torch.Tensor):
    """Barycentrics of the winning original triangle, by intersecting each covered pixel's ray with its
    plane (differentiable in the vertices): ``(pixel_index, face, batch, bary, depth)``."""
    h, w = cam.height, cam.width
    flat = tri_id.reshape(-1)
    pix = (flat >= 0).nonzero().squeeze(1)
    fid = flat[pix]
    bidx = torch.div(pix, h * w, rounding_mode="floor")
    rem = pix - bidx * h * w
    row = torch.div(rem, w, rounding_mode="floor")
    col = rem - row * w
    dt = v_cam.dtype
    tri = v_cam[bidx.unsqueeze(1), faces[fid]]  # (P, 3, 3)
    fx, fy = cam.focal.to(dt)[bidx].unbind(-1)
    cx, cy = cam.principal.to(dt)[bidx].unbind(-1)
    rx = (col.to(dt) + 0.5 - cx) / fx
    ry = (row.to(dt) + 0.5 - cy) / fy
    if cam.orthographic:
        origin = torch.stack([rx, ry, torch.zeros_like(rx)], -1)
        direction = torch.stack([torch.zeros_like(rx), torch.zeros_like(rx), torch.ones_like(rx)], -1)
    else:
        origin = torch.zeros(rx.shape[0], 3, dtype=dt, device=rx.device)
        direction = torch.stack([rx, ry, torch.ones_like(rx)], -1)
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    # Solve origin + t * direction = p0 + b1 e1 + b2 e2 by Cramer's rule.
    cols = [direction, -e1, -e2]
    rhs = tri[:, 0] - origin
    det = torch.linalg.det(torch.stack(cols, -1))
    det = torch.where(det != 0, det, torch.ones_like(det))
    t, b1, b2 = (torch.linalg.det(torch.stack(cols[:k] + [rhs] + cols[k + 1:], -1)) / det for k in range(3))
    bary_p = torch.stack([1 - b1 - b2, b1, b2], -1)
    depth_p = origin[:, 2] + t * direction[:, 2]
    return pix, fid, bidx, bary_p, depth_p
