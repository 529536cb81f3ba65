"""A slow, obvious reference bake for tests: plain Monte Carlo with its own ray-triangle test.

Nothing is shared with the fast path except the definitions: directions are i.i.d. uniform on the whole
sphere (no lattice, no rotation, no control variate), visibility comes from a vectorised float64
Moller-Trumbore test against every triangle (no embree), and integrals are plain sample means::

    t[k]    = 4 pi / N  sum_s V(w_s) max(0, n . w_s) Y_k(w_s)
    T[j, k] = 4 pi / N  sum_s V'(w_s) Y_j(w_s) Y_k(w_s)       V' = 1 below the tangent plane, else V
    ao      = 4 / N     sum_s V(w_s) max(0, n . w_s)

It loops over vertices (fine for the handful a test needs) and returns standard errors so that tests can
compare within the sampling error.
"""

from __future__ import annotations

import math

import torch

from ..checks import check_tensor
from ..mesh import check_faces, safe_normalize, vertex_normals
from ..sh import sh_basis
from .bake import DEFAULT_OFFSET_SCALE

__all__ = ["ray_triangle_any_hit", "reference_bake"]


def ray_triangle_any_hit(origins: torch.Tensor, directions: torch.Tensor, triangles: torch.Tensor,
                         max_pairs: int = 1 << 22) -> torch.Tensor:
    """Whether each ray hits any triangle at ``t >= 0`` (Moller-Trumbore, both faces), ``(R,)`` bool.

    ``t = 0`` counts, like embree with ``tnear = 0``: a ray starting on a surface is blocked by it.

    Args:
        origins: ``(R, 3)``.
        directions: ``(R, 3)``.
        triangles: ``(F, 3, 3)`` corner positions.
        max_pairs: ray-triangle pairs tested at once (memory bound).
    """
    r = origins.shape[0]
    hit = torch.zeros(r, dtype=torch.bool, device=origins.device)
    if triangles.shape[0] == 0 or r == 0:
        return hit
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2 = b - a, c - a
    scale = float(triangles.abs().amax()) or 1.0
    # Triangles of zero area have no interior and never occlude.
    valid = torch.linalg.cross(e1, e2).norm(dim=-1) > 1e-14 * scale * scale
    a, e1, e2 = a[valid], e1[valid], e2[valid]
    f = a.shape[0]
    step = max(1, max_pairs // max(f, 1))
    for s in range(0, r, step):
        o, d = origins[s:s + step], directions[s:s + step]
        dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
        # p = d x e2, det = e1 . p, tv = o - a, q = tv x e1; u = tv . p, v = d . q, t = e2 . q (all / det)
        px = dy * e2[:, 2] - dz * e2[:, 1]
        py = dz * e2[:, 0] - dx * e2[:, 2]
        pz = dx * e2[:, 1] - dy * e2[:, 0]
        det = px * e1[:, 0] + py * e1[:, 1] + pz * e1[:, 2]
        tx, ty, tz = o[:, 0:1] - a[:, 0], o[:, 1:2] - a[:, 1], o[:, 2:3] - a[:, 2]
        qx = ty * e1[:, 2] - tz * e1[:, 1]
        qy = tz * e1[:, 0] - tx * e1[:, 2]
        qz = tx * e1[:, 1] - ty * e1[:, 0]
        sign = torch.sign(det)  # compare against |det| instead of dividing by det
        u = (tx * px + ty * py + tz * pz) * sign
        v = (dx * qx + dy * qy + dz * qz) * sign
        t = (qx * e2[:, 0] + qy * e2[:, 1] + qz * e2[:, 2]) * sign
        inside = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= det.abs()) & (t >= 0)
        hit[s:s + step] = inside.any(dim=1)
    return hit
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2 = b - a, c - a
    scale = float(triangles.abs().amax()) or 1.0
    # Triangles of zero area have no interior and never occlude.
    valid = torch.linalg.cross(e1, e2).norm(dim=-1) > 1e-14 * scale * scale
    a, e1, e2 = a[valid], e1[valid], e2[valid]
    f = a.shape[0]
    step = max(1, max_pairs // max(f, 1))
    for s in range(0, r, step):
        o = origins[s:s + step, None, :]
        d = directions[s:s + step, None, :]
        p = torch.linalg.cross(d.expand(-1, f, -1), e2[None].expand(o.shape[0], -1, -1), dim=-1)
        det = (e1[None] * p).sum(-1)
        ok = det.abs() > 1e-300
        inv = 1.0 / torch.where(ok, det, torch.ones_like(det))
        tv = o - a[None]
        u = (tv * p).sum(-1) * inv
        q = torch.linalg.cross(tv, e1[None].expand(o.shape[0], -1, -1), dim=-1)
        v = (d * q).sum(-1) * inv
        t = (e2[None] * q).sum(-1) * inv
        inside = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0)
        hit[s:s + step] = inside.any(dim=1)
    return hit


def reference_bake(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    normals: torch.Tensor | None = None,
    bands: int = 3,
    kind: str = "vector",
    num_rays: int = 4096,
    vertex_index: torch.Tensor | None = None,
    seed: int = 0,
    offset: float | None = None,
    offset_scale: float = DEFAULT_OFFSET_SCALE,
) -> dict[str, torch.Tensor]:
    """Plain Monte Carlo transfer of a few vertices (float64).

    Args:
        vertices, faces, normals, bands, kind, offset, offset_scale: as in
            :func:`~momoprt_torch.prt.bake_transfer`.
        num_rays: i.i.d. uniform directions per vertex over the whole sphere.
        vertex_index: ``(M,)`` vertices to bake (default all: keep meshes tiny).
        seed: seeds ``torch.Generator``.

    Returns:
        ``{"transfer": (M, K) or (M, K, K), "transfer_stderr": same shape, "ao": (M,), "ao_stderr": (M,),
        "vertex_index": (M,)}``, float64.
    """
    sizes = check_tensor(vertices, ("V", 3), "vertices")
    check_faces(faces, sizes["V"])
    v64 = vertices.detach().double()
    faces = faces.long()
    n64 = vertex_normals(v64, faces) if normals is None else safe_normalize(normals.detach().double())
    idx = torch.arange(sizes["V"]) if vertex_index is None else torch.as_tensor(vertex_index).long()
    if offset is None:
        diag = float((v64.amax(0) - v64.amin(0)).norm())
        offset = offset_scale * (diag if diag > 0 else 1.0)
    tris = v64[faces]
    gen = torch.Generator().manual_seed(seed)
    k = bands * bands
    out_t, out_se, out_ao, out_ao_se = [], [], [], []
    for i in idx.tolist():  # slow and obvious on purpose: one vertex at a time
        d = torch.randn(num_rays, 3, generator=gen, dtype=torch.float64)
        d = d / d.norm(dim=-1, keepdim=True)
        n = n64[i]
        cos = d @ n
        origin = (v64[i] + offset * n).expand(num_rays, 3)
        vis = (~ray_triangle_any_hit(origin, d, tris)).double()
        y = sh_basis(d, bands)
        if kind == "vector":
            f = (4.0 * math.pi) * (vis * cos.clamp_min(0))[:, None] * y
        elif kind == "matrix":
            vis_m = torch.where(cos <= 0, torch.ones_like(vis), vis)
            f = (4.0 * math.pi) * (vis_m[:, None, None] * y[:, :, None] * y[:, None, :]).reshape(
                num_rays, k * k
            )
        else:
            raise ValueError(f"kind: expected 'vector' or 'matrix', got {kind!r}")
        a = 4.0 * vis * cos.clamp_min(0)
        out_t.append(f.mean(0))
        out_se.append(f.std(0) / math.sqrt(num_rays))
        out_ao.append(a.mean())
        out_ao_se.append(a.std() / math.sqrt(num_rays))
    shape = (idx.numel(), k) if kind == "vector" else (idx.numel(), k, k)
    return {
        "transfer": torch.stack(out_t).reshape(shape),
        "transfer_stderr": torch.stack(out_se).reshape(shape),
        "ao": torch.stack(out_ao),
        "ao_stderr": torch.stack(out_ao_se),
        "vertex_index": idx,
    }
