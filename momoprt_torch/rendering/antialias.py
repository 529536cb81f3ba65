"""Analytic silhouette antialiasing (after nvdiffrast's ``antialias``), so outlines give gradients.

Rasterized images are piecewise constant in the vertex positions along silhouettes: moving an outline
changes which pixel centres are covered, which has zero gradient. Following Laine et al. (2020,
"Modular primitives for high-performance differentiable rendering"), for every pair of horizontally or
vertically adjacent pixels with different triangles, the nearer triangle's silhouette edge that separates
the two pixel centres is located; where it crosses the segment between the centres at fraction ``t``
from the occluder pixel, the colours of the two pixels are blended by ``|t - 1/2|`` (the pixel that the
edge leaves partly covered takes some of the other colour). The blend weight is a differentiable
function of the projected edge vertices, so the silhouette position receives gradients; the blend also
antialiases the image. An edge is a silhouette edge when it is a mesh boundary or its neighbouring
triangle faces the other way (on screen).
"""

from __future__ import annotations

import torch

from ..checks import ShapeError, check_tensor
from .camera import Camera
from .rasterizer import Fragments

__all__ = ["antialias", "edge_neighbours"]


def edge_neighbours(faces: torch.Tensor) -> torch.Tensor:
    """For every face and edge ``k`` (corners ``k -> k + 1``), the face across that edge, or ``-1``.

    ``(F, 3)`` int64. Edges shared by more than two faces pair arbitrarily among them.
    """
    nf = faces.shape[0]
    a = faces
    b = faces.roll(-1, dims=1)
    lo, hi = torch.minimum(a, b).reshape(-1), torch.maximum(a, b).reshape(-1)
    nv = int(faces.max()) + 1 if nf else 1
    key = lo * nv + hi
    order = torch.argsort(key, stable=True)
    ks = key[order]
    run_start = torch.zeros_like(ks, dtype=torch.bool)
    run_start[0] = True
    run_start[1:] = ks[1:] != ks[:-1]
    # rank within a run of equal keys; pairs are ranks (0, 1), (2, 3), ...
    pos = torch.arange(ks.numel(), device=faces.device)
    first = torch.cummax(torch.where(run_start, pos, torch.zeros_like(pos)), 0).values
    rank = pos - first
    partner = torch.where(rank % 2 == 0, pos + 1, pos - 1)
    safe = partner.clamp(0, ks.numel() - 1)
    valid = (partner >= 0) & (partner < ks.numel()) & (ks[safe] == ks)
    nb = torch.full((ks.numel(),), -1, dtype=torch.int64, device=faces.device)
    nb[order[valid]] = order[safe[valid]] // 3
    return nb.view(nf, 3)


def _screen_facing(screen: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Sign of the projected signed area per face ``(B, F)`` (negative: front facing)."""
    p0, p1, p2 = (screen[:, faces[:, i]] for i in range(3))
    d1, d2 = p1 - p0, p2 - p0
    return torch.sign(d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0])


def _axis_coverage(axis: int, ids: torch.Tensor, depth: torch.Tensor, faces: torch.Tensor,
                   neighbours: torch.Tensor, facing: torch.Tensor, screen: torch.Tensor,
                   flat_img: torch.Tensor) -> torch.Tensor | None:
    """The colour change ``(B*H*W, C)`` of the silhouette pixel pairs along one image axis (2: horizontal
    pairs, 1: vertical), ``None`` when no pair straddles a silhouette edge."""
    _, h, w = ids.shape
    nv = screen.shape[1]
    screen_flat = screen.reshape(-1, 2)
    a_ids = ids.narrow(axis, 0, ids.shape[axis] - 1)
    b_ids = ids.narrow(axis, 1, ids.shape[axis] - 1)
    a_dep = depth.narrow(axis, 0, ids.shape[axis] - 1)
    b_dep = depth.narrow(axis, 1, ids.shape[axis] - 1)
    cand = (a_ids != b_ids) & ((a_ids >= 0) | (b_ids >= 0))
    pairs = cand.nonzero()
    if pairs.numel() == 0:
        return None
    bi, yi, xi = pairs.unbind(1)
    ia = a_ids[bi, yi, xi]
    ib = b_ids[bi, yi, xi]
    a_front = (ib < 0) | ((ia >= 0) & (a_dep[bi, yi, xi] <= b_dep[bi, yi, xi]))
    occ = torch.where(a_front, ia, ib)
    other = torch.where(a_front, ib, ia)
    # triangles sharing a vertex are continuous surface: no silhouette between them
    fo = faces.index_select(0, occ)
    ft = faces.index_select(0, other.clamp_min(0))
    touching = (fo.unsqueeze(2) == ft.unsqueeze(1)).flatten(1).any(1) & (other >= 0)
    keep = ~touching
    if not bool(keep.any()):
        return None
    sel = keep.nonzero().squeeze(1)
    bi, yi, xi, occ, a_front = bi[sel], yi[sel], xi[sel], occ[sel], a_front[sel]
    pa = (bi * h + yi) * w + xi
    pb = pa + (1 if axis == 2 else w)
    p_occ = torch.where(a_front, pa, pb)
    p_oth = torch.where(a_front, pb, pa)
    ya = yi.to(screen.dtype) + 0.5
    xa = xi.to(screen.dtype) + 0.5
    step = torch.tensor([1.0, 0.0] if axis == 2 else [0.0, 1.0], dtype=screen.dtype, device=screen.device)
    ca = torch.stack([xa, ya], 1)
    c_occ = torch.where(a_front.unsqueeze(1), ca, ca + step)
    c_oth = torch.where(a_front.unsqueeze(1), ca + step, ca)
    # The silhouette edge may belong to the occluder or, when the occluder's neighbour is a sliver
    # seen edge-on that covers no pixel centre, to one of its neighbours: all 4 candidate triangles x 3
    # edges are tested at once, and the first hit (candidate order, then edge order) is used.
    n = occ.shape[0]
    cands = torch.cat([occ.unsqueeze(1), neighbours.index_select(0, occ)], 1)  # (N, 4)
    tri_c = cands.clamp_min(0)
    b4 = bi.unsqueeze(1)
    tri_facing = facing[b4, tri_c]  # (N, 4)
    usable = (cands >= 0) & (tri_facing == facing[bi, occ].unsqueeze(1))
    corners = faces[tri_c] + (bi * nv).view(-1, 1, 1)  # (N, 4, 3): edge k runs from corner k to k + 1
    va = screen_flat[corners]  # (N, 4, 3, 2)
    e = screen_flat[corners.roll(-1, dims=2)] - va
    f_occ = ((c_occ[:, None, None, 0] - va[..., 0]) * e[..., 1]
             - (c_occ[:, None, None, 1] - va[..., 1]) * e[..., 0])
    f_oth = ((c_oth[:, None, None, 0] - va[..., 0]) * e[..., 1]
             - (c_oth[:, None, None, 1] - va[..., 1]) * e[..., 0])
    nb = neighbours[tri_c]  # (N, 4, 3)
    silhouette = (nb < 0) | (facing[b4.unsqueeze(2), nb.clamp_min(0)] != tri_facing.unsqueeze(2))
    # each edge is handled by the pair direction it is more perpendicular to
    steep = e[..., 1].abs() >= e[..., 0].abs() if axis == 2 else e[..., 0].abs() > e[..., 1].abs()
    crossing = (f_occ.detach() * f_oth.detach() < 0) & silhouette & steep & usable.unsqueeze(2)
    crossing = crossing.reshape(n, 12)
    done = crossing.any(1)
    first = crossing.to(torch.uint8).argmax(1, keepdim=True)  # the first True (ties: the first index)
    fo_hit = f_occ.reshape(n, 12).gather(1, first).squeeze(1)
    ft_hit = f_oth.reshape(n, 12).gather(1, first).squeeze(1)
    denom = torch.where(done, fo_hit - ft_hit, torch.ones_like(fo_hit))
    t = torch.where(done, fo_hit / denom, torch.full_like(fo_hit, 0.5))
    alpha_all = (t - 0.5).clamp(-0.5, 0.5) * done
    if not bool(done.any()):
        return None
    diff = flat_img.index_select(0, p_occ) - flat_img.index_select(0, p_oth)
    # alpha > 0: the other pixel is partly covered by the occluder; alpha < 0: the occluder pixel
    # is partly uncovered and takes some of the other colour
    w_oth = alpha_all.clamp_min(0).unsqueeze(1)
    w_occ = alpha_all.clamp_max(0).unsqueeze(1)
    total = torch.zeros_like(flat_img).index_add(0, p_oth, w_oth * diff).index_add(0, p_occ, w_occ * diff)
    return total


def antialias(
    image: torch.Tensor,
    fragments: Fragments,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    camera: Camera,
    neighbours: torch.Tensor | None = None,
) -> torch.Tensor:
    """Blend colours across silhouette edges by their analytic position (differentiable).

    Args:
        image: ``(B, H, W, C)`` rendered colours (background included).
        fragments: the fragments ``image`` was shaded from.
        vertices: ``(B, V, 3)`` or ``(V, 3)`` world vertices (as passed to ``rasterize``).
        faces: ``(F, 3)``.
        camera: the cameras used for rasterization.
        neighbours: ``edge_neighbours(faces)`` (computed if not given; cache it for repeated calls).

    Returns:
        ``(B, H, W, C)``; equals ``image`` away from silhouettes.
    """
    bsz, h, w = fragments.triangle_id.shape
    check_tensor(image, (bsz, h, w, None), "image")
    if vertices.dim() == 2:
        vertices = vertices.unsqueeze(0)
    if neighbours is None:
        neighbours = edge_neighbours(faces)
    if neighbours.shape != faces.shape:
        raise ShapeError(f"neighbours: expected shape {tuple(faces.shape)}, got {tuple(neighbours.shape)}")
    cam = camera.expand(bsz) if camera.batch_size != bsz else camera
    v_cam = cam.world_to_camera(vertices)
    if v_cam.shape[0] != bsz:
        v_cam = v_cam.expand(bsz, -1, -1)
    if cam.orthographic:
        screen = cam.project(v_cam)
    else:
        # Vertices behind the camera would project through infinity: keep them at the near plane.
        z = v_cam[..., 2:3]
        safe = torch.where(z > cam.near, z, torch.full_like(z, cam.near))
        screen = v_cam[..., :2] / safe * cam.focal.to(v_cam.dtype).unsqueeze(1) + cam.principal.to(
            v_cam.dtype
        ).unsqueeze(1)
    facing = _screen_facing(screen.detach(), faces)  # (B, F)
    ids = fragments.triangle_id
    depth = fragments.depth.detach()
    c = image.shape[-1]
    flat_img = image.reshape(-1, c)
    out = flat_img
    for axis in (2, 1):  # horizontal pairs (along W), then vertical pairs (along H)
        total = _axis_coverage(axis, ids, depth, faces, neighbours, facing, screen, flat_img)
        if total is not None:
            out = out + total
    return out.view(bsz, h, w, c)
