"""A fast, batched, pure-PyTorch triangle rasterizer with differentiable barycentrics.

The work is split in two:

1. **Visibility** (:func:`rasterize_triangle_ids`, no gradients): which triangle is nearest at every
   pixel centre. Every triangle's box of candidate pixel centres becomes a window of
   ``2^a x 2^b`` slots (boxes wider than 32 px are cut into 32 x 32 tiles first); windows are sorted by
   shape (one ``argsort`` that also drops culled and empty triangles) and, per shape, the three edge
   functions and the depth plane of all windows are evaluated at all slots by one batched GEMM. The
   nearest candidate per pixel wins through ``scatter_reduce_(..., "amin")`` on int64 keys that pack
   the float32 depth bits (high word) with the triangle index (low word). Per-triangle data are kept as
   1-D columns (gathers and elementwise ops on them are far faster than on short rows), and every group
   is processed in chunks of at most ``chunk_size`` slots, so memory stays bounded at any resolution.
2. **Barycentrics** (:func:`pixel_barycentrics`, differentiable): for the winning triangle of every
   covered pixel, perspective-correct barycentrics and depth are recomputed from the camera-space
   vertices, so gradients reach vertex positions and every camera parameter.

Rules (all documented behaviour, all tested):

* **Exact edge tests.** Projected vertices are snapped to a 1/256-pixel grid and edge functions are
  evaluated relative to a vertex, which is exact in float32 for small triangles and in float64 for the
  others (for coordinates within +-2^15 px of the image origin).
* **Tie rule** (top-left): a pixel centre exactly on an edge belongs to the triangle whose interior lies
  at larger ``u`` from that edge, or, for a horizontal edge, at larger ``v`` (below it). Equivalently, the
  sample point is nudged to ``(u + 0.5 + eps, v + 0.5 + eps^2)``. Two triangles sharing an edge therefore
  never both cover, and never both miss, a pixel centre on that edge; at a shared vertex exactly one
  triangle of a closed fan covers it.
* **Depth** is camera ``z`` (not the distance along the ray); the nearest fragment wins, exact depth
  ties go to the smaller triangle index.
* **Near plane.** Fragments with ``z < near`` are discarded. Triangles entirely in front are rasterized
  as above; triangles crossing the near plane (and the rare ones with projected coordinates beyond
  +-2^15 px) are tested per pixel by a float64 ray/triangle test against the part in front of the near
  plane (an exact clip, not a cull); on their edges ties are inclusive. Triangles wholly behind are
  skipped.
* **Back-face culling** (optional): a triangle whose vertices appear clockwise on the image (the
  counter-clockwise-outward mesh shows its back) is dropped; so are zero-area (degenerate) triangles.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import torch

from ..checks import ShapeError, check_shape, check_tensor
from ..mesh import check_faces
from .camera import Camera

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "SUBPIXEL_BITS",
    "TILE",
    "Fragments",
    "pixel_barycentrics",
    "rasterize",
    "rasterize_triangle_ids",
    "vertices_to_camera",
]

SUBPIXEL_BITS = 8
TILE = 32
_SNAP = float(2**SUBPIXEL_BITS)
_TIE_BIAS = 2.0 ** (-2 * SUBPIXEL_BITS - 1)  # half the smallest non-zero edge value
_EXACT_RANGE = 2.0**15  # |snapped coordinate| limit for exact float64 edge functions
DEFAULT_CHUNK_SIZE = 1 << 20  # pixels x triangles per rasterizer block


@dataclass
class Fragments:
    """Per-pixel rasterization result.

    The dense ``bary`` and ``depth`` images are built on first access from the compact per-covered-pixel
    tensors, which is what the shaders use (so a render pays only for what it reads).

    Attributes:
        triangle_id: ``(B, H, W)`` int64 face index, ``-1`` on background.
        bary: ``(B, H, W, 3)`` perspective-correct barycentrics (zero on background), differentiable.
        depth: ``(B, H, W)`` camera ``z`` (zero on background), differentiable.
        pixel_index: ``(P,)`` flat indices into ``B * H * W`` of the covered pixels.
        pixel_bary: ``(P, 3)`` barycentrics of the covered pixels (the same values as ``bary``).
        pixel_faces: ``(P,)`` face index of the covered pixels.
        pixel_batch: ``(P,)`` batch index of the covered pixels.
        pixel_vertices: ``(P, 3)`` vertex indices of the covered pixels' triangles.
        pixel_depth: ``(P,)`` depth of the covered pixels.
    """

    triangle_id: torch.Tensor
    pixel_index: torch.Tensor
    pixel_bary: torch.Tensor
    pixel_faces: torch.Tensor
    pixel_batch: torch.Tensor
    pixel_vertices: torch.Tensor
    pixel_depth: torch.Tensor

    def _dense(self, values: torch.Tensor) -> torch.Tensor:
        b, h, w = self.triangle_id.shape
        out = values.new_zeros(b * h * w, *values.shape[1:])
        return out.index_copy(0, self.pixel_index, values).view(b, h, w, *values.shape[1:])

    @functools.cached_property
    def bary(self) -> torch.Tensor:
        """``(B, H, W, 3)`` barycentrics, zero on background."""
        return self._dense(self.pixel_bary)

    @functools.cached_property
    def depth(self) -> torch.Tensor:
        """``(B, H, W)`` camera depth, zero on background."""
        return self._dense(self.pixel_depth)

    @property
    def mask(self) -> torch.Tensor:
        """``(B, H, W)`` bool: pixels covered by a triangle."""
        return self.triangle_id >= 0

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(B, H, W)``."""
        return tuple(self.triangle_id.shape)  # type: ignore[return-value]

    @property
    def num_covered(self) -> int:
        return int(self.pixel_index.numel())

    def select(self, index: torch.Tensor) -> Fragments:
        """The same fragments restricted to some covered pixels: ``index`` (bool ``(P,)`` or positions into
        the per-pixel tensors). ``triangle_id`` is kept whole (it still describes the full image)."""
        return dataclasses.replace(
            self, pixel_index=self.pixel_index[index], pixel_bary=self.pixel_bary[index],
            pixel_faces=self.pixel_faces[index], pixel_batch=self.pixel_batch[index],
            pixel_vertices=self.pixel_vertices[index], pixel_depth=self.pixel_depth[index])

    @property
    def is_empty(self) -> bool:
        """True when no triangle covers any pixel."""
        return self.num_covered == 0


# ---------------------------------------------------------------------------------------------------
# visibility

_INF_BITS = 0x7F800000
_SHAPES = 6  # window sides 2^0 .. 2^5 (TILE = 32)
_F32_GROUPS = _SHAPES * _SHAPES
_DEAD = 2 * _F32_GROUPS + 1  # sort key of culled / empty triangles
_LARGE = 2 * _F32_GROUPS  # sort key of triangles to cut into tiles


def _tile_size(height: int, width: int) -> int:
    """Largest window side: a power of two no larger than ``TILE`` or the image."""
    side = min(TILE, height, width)
    return 1 << (side.bit_length() - 1)


def _split_tiles(x0, y0, nx, ny, tile: int):
    """Cut pixel boxes into at most ``tile x tile`` pieces. Returns ``(entry, x0, y0, nx, ny)`` per
    piece; the pieces of an entry cover its box exactly."""
    ntx = torch.div(nx + tile - 1, tile, rounding_mode="floor")
    nty = torch.div(ny + tile - 1, tile, rounding_mode="floor")
    count = ntx * nty
    entry = torch.repeat_interleave(torch.arange(count.numel(), device=count.device), count)
    start = torch.cumsum(count, 0) - count
    j = torch.arange(entry.numel(), device=count.device) - start[entry]
    ntx_e = ntx[entry]
    jy = torch.div(j, ntx_e, rounding_mode="floor")
    jx = j - jy * ntx_e
    tx = x0[entry] + jx * tile
    ty = y0[entry] + jy * tile
    tnx = torch.minimum(torch.full_like(tx, tile), x0[entry] + nx[entry] - tx)
    tny = torch.minimum(torch.full_like(ty, tile), y0[entry] + ny[entry] - ty)
    return entry, tx, ty, tnx, tny


_WINDOWS: dict = {}


def _window_offsets(lsx: int, lsy: int, width: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(A, 3)`` rows ``[1, dx, dy]`` and ``(A, 1)`` int64 pixel offsets of a ``2^lsx x 2^lsy`` window."""
    key = (lsx, lsy, width, dtype, str(device))
    hit = _WINDOWS.get(key)
    if hit is None:
        sx, sy = 1 << lsx, 1 << lsy
        dy, dx = torch.meshgrid(torch.arange(sy, device=device), torch.arange(sx, device=device),
                                indexing="ij")
        dx, dy = dx.reshape(-1, 1), dy.reshape(-1, 1)
        rows = torch.cat([torch.ones_like(dx), dx, dy], 1).to(dtype)
        if len(_WINDOWS) > 512:
            _WINDOWS.clear()
        hit = _WINDOWS[key] = (rows, dy * width + dx)
    return hit


def _scatter_window_group(
    zbuf: torch.Tensor, coeffs: torch.Tensor, base: torch.Tensor, face: torch.Tensor,
    rows: torch.Tensor, offsets: torch.Tensor, perspective: bool,
) -> None:
    """Test every slot of a group of same-shape windows and fold the hits into the z-buffer.

    ``coeffs`` is ``(4, 3, N)``: for the three oriented edge functions and then the depth plane
    (``1/z`` or ``z``) of ``N`` windows, ``[value at the window origin; d/du; d/dv]``. One batched GEMM
    with the window's ``(A, 3)`` slot rows evaluates them at all slots; edge values are exact (see the
    module notes), so ``>= 0`` is an exact inside test.
    """
    val = torch.matmul(rows, coeffs)  # (4, A, N)
    inside = torch.minimum(torch.minimum(val[0], val[1]), val[2]) >= 0
    if perspective:
        # nearer = larger 1/z: negate the (non-negative) float bits so that amin picks it
        hi = torch.where(inside, val[3], 0.0).to(torch.float32).view(torch.int32).neg_()
    else:
        hi = torch.where(inside, val[3].clamp_min(0.0),
                         float("inf")).to(torch.float32).view(torch.int32) - _INF_BITS
    key = torch.add(face, hi.to(torch.int64), alpha=1 << 32)
    zbuf.scatter_reduce_(0, (offsets + base).view(-1), key.view(-1), "amin")


def _min3(a, b, c):
    return torch.minimum(torch.minimum(a, b), c)


def _max3(a, b, c):
    return torch.maximum(torch.maximum(a, b), c)


@torch.no_grad()
def _snapped_vertices(vertices_camera: torch.Tensor, cam: Camera):
    """Project and snap per vertex: flat ``(B*V,)`` columns ``x, y`` (pixels), ``z`` and whether the
    vertex is usable (in front of the near plane, inside the exact range). Snapped coordinates are
    multiples of 2^-8 below 2^15 in magnitude, so float32 holds them, and their differences, exactly.
    Per-vertex and per-triangle data are 1-D columns: gathers and elementwise ops on them are much faster
    than on rows of 3 or 4."""
    vf = vertices_camera.detach().to(torch.float32)
    focal = cam.focal.detach().to(torch.float32)
    principal = cam.principal.detach().to(torch.float32)
    z = vf[..., 2]
    if not cam.orthographic:
        inv = torch.where(z > 0, z, torch.ones_like(z)).reciprocal()
        sx = vf[..., 0] * inv * focal[:, 0:1] + principal[:, 0:1]
        sy = vf[..., 1] * inv * focal[:, 1:2] + principal[:, 1:2]
    else:
        sx = vf[..., 0] * focal[:, 0:1] + principal[:, 0:1]
        sy = vf[..., 1] * focal[:, 1:2] + principal[:, 1:2]
    sx = torch.round(sx * _SNAP).div_(_SNAP).view(-1)
    sy = torch.round(sy * _SNAP).div_(_SNAP).view(-1)
    zv = z.reshape(-1)
    okv = (sx.abs() <= _EXACT_RANGE) & (sy.abs() <= _EXACT_RANGE) & (zv >= float(cam.near))
    return sx, sy, zv, okv


def rasterize_triangle_ids(
    vertices_camera: torch.Tensor,
    faces: torch.Tensor,
    camera: Camera,
    *,
    cull_backfaces: bool = False,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> torch.Tensor:
    """Nearest triangle per pixel centre (no gradients).

    Args:
        vertices_camera: ``(B, V, 3)`` camera-space vertices.
        faces: ``(F, 3)`` int64 vertex indices.
        camera: ``B`` cameras (or one, broadcast); only intrinsics, image size, projection and near
            plane are used.
        cull_backfaces: drop triangles seen from behind (clockwise on the image).
        chunk_size: upper bound on candidate (triangle, pixel) slots evaluated at once (about 80 bytes
            each), which bounds memory at any resolution.

    Returns:
        ``(B, H, W)`` int64 face index, ``-1`` where no triangle is visible.
    """
    check_shape(vertices_camera, (None, None, 3), "vertices_camera")
    bsz, nv, _ = vertices_camera.shape
    cam = camera.expand(bsz) if camera.batch_size != bsz else camera
    if cam.batch_size != bsz:
        raise ShapeError(f"camera: expected 1 or {bsz} cameras, got {camera.batch_size}")
    h, w = cam.height, cam.width
    dev = vertices_camera.device
    perspective = not cam.orthographic
    near = float(cam.near)
    nf = faces.shape[0]
    # Valid keys are negative; 0 means "no fragment".
    zbuf = torch.zeros(bsz * h * w, dtype=torch.int64, device=dev)
    if nf == 0 or nv == 0:
        return torch.full((bsz, h, w), -1, dtype=torch.int64, device=dev)

    sx, sy, zv, okv = _snapped_vertices(vertices_camera, cam)
    offset = (torch.arange(bsz, device=dev) * nv).view(-1, 1)
    vids = [(faces[:, i].view(1, -1) + offset).view(-1) for i in range(3)]
    U = [sx.index_select(0, i) for i in vids]
    V = [sy.index_select(0, i) for i in vids]
    ok = okv.index_select(0, vids[0]) & okv.index_select(0, vids[1]) & okv.index_select(0, vids[2])
    umin, umax = _min3(*U), _max3(*U)
    vmin, vmax = _min3(*V), _max3(*V)
    x0 = torch.ceil(umin - 0.5).clamp_min_(0)
    y0 = torch.ceil(vmin - 0.5).clamp_min_(0)
    nx = torch.floor(umax - 0.5).clamp_max_(w - 1) - x0 + 1  # pixel centres covered by the box
    ny = torch.floor(vmax - 0.5).clamp_max_(h - 1) - y0 + 1
    eu, ev = umax - umin, vmax - vmin
    alive = ok & (nx >= 1) & (ny >= 1)
    if cull_backfaces:
        # drop the clearly back-facing (the float32 area is exact to ~1e-7 of ext^2); the exact
        # signed area decides the rest later
        area = torch.addcmul((U[1] - U[0]) * (V[2] - V[0]), V[1] - V[0], U[2] - U[0], value=-1.0)
        alive &= area <= 1e-6 * (eu + ev + 1) ** 2
    group = _group_keys(nx, ny, eu, ev, alive, h, w)
    order = torch.argsort(group.to(torch.int16))
    counts = torch.bincount(group.to(torch.int64), minlength=_DEAD + 1).tolist()
    n_alive = order.numel() - counts[_DEAD]
    if n_alive:
        order = order[:n_alive]
        cols = {
            "idx": order,
            "u": [t.index_select(0, order) for t in U],
            "v": [t.index_select(0, order) for t in V],
            "z": [zv.index_select(0, vids[i].index_select(0, order)) for i in range(3)],
            "x0": x0.index_select(0, order),
            "y0": y0.index_select(0, order),
            "nx": nx.index_select(0, order),
            "ny": ny.index_select(0, order),
        }
        _rasterize_windows(zbuf, cols, counts, nf, h, w, perspective, cull_backfaces, chunk_size)

    clip = ~ok
    if bool(clip.any()):
        zmax = _max3(*[zv.index_select(0, i) for i in vids])
        clip &= zmax >= near
        if bool(clip.any()):
            f64 = torch.float64
            _rasterize_clipped(zbuf, vertices_camera.detach().to(f64), faces, clip.view(bsz, nf), cam,
                               cam.focal.detach().to(f64), cam.principal.detach().to(f64), cull_backfaces,
                               chunk_size)

    tid = zbuf & 0xFFFFFFFF
    return torch.where(zbuf < 0, tid, torch.full_like(tid, -1)).view(bsz, h, w)


def _group_keys(nx, ny, eu, ev, alive, h, w) -> torch.Tensor:
    """Sort key per triangle: window shape ``lsx * 6 + lsy`` (+36 for float64), ``_LARGE`` for boxes
    wider than a tile, ``_DEAD`` for triangles with nothing to test."""
    tile = float(_tile_size(h, w))
    lsx = torch.log2(nx.clamp(1, tile)).ceil_()
    lsy = torch.log2(ny.clamp(1, tile)).ceil_()
    sx, sy = torch.exp2(lsx), torch.exp2(lsy)
    # Edge-function magnitudes over the window are below 2 eu ev + 2 (ev sx + eu sy) px^2; float32 is
    # exact below 2^7 (multiples of 2^-17). eu, ev <= 11 keeps the signed area and the owner test exact.
    bound = 2.0 * torch.addcmul(eu * ev, ev, sx) + 2.0 * eu * sy
    f64 = ((bound >= 100.0) | (eu > 11.0) | (ev > 11.0)).to(torch.float32)
    key = lsx * _SHAPES + lsy + f64 * _F32_GROUPS
    key = torch.where((nx > tile) | (ny > tile), float(_LARGE), key)
    return torch.where(alive, key, float(_DEAD))


def _take(cols: dict, sel: torch.Tensor | slice) -> dict:
    if isinstance(sel, slice):
        return {k: (c[sel] if torch.is_tensor(c) else [t[sel] for t in c]) for k, c in cols.items()}
    return {k: (c.index_select(0, sel) if torch.is_tensor(c) else [t.index_select(0, sel) for t in c])
            for k, c in cols.items()}


def _cat(parts: list[dict]) -> dict:
    return {k: (torch.cat([p[k] for p in parts]) if torch.is_tensor(parts[0][k])
                else [torch.cat([p[k][i] for p in parts]) for i in range(3)]) for k in parts[0]}


def _rasterize_windows(zbuf, cols, counts, nf, h, w, perspective, cull_backfaces, chunk_size) -> None:
    """Triangles wholly in front of the near plane, sorted by group key (see :func:`_group_keys`)."""
    n32 = sum(counts[:_F32_GROUPS])
    n64 = sum(counts[_F32_GROUPS:_LARGE])
    nlarge = counts[_LARGE]
    parts = []
    if n32:
        fails = _window_pass(zbuf, _take(cols, slice(0, n32)), counts[:_F32_GROUPS], torch.float32, nf, h, w,
                             perspective, cull_backfaces, chunk_size)
        if fails.numel():
            parts.append(_take(cols, fails))
    if nlarge:
        big = _take(cols, slice(n32 + n64, n32 + n64 + nlarge))
        tile = _tile_size(h, w)
        entry, tx, ty, tnx, tny = _split_tiles(*(big[k].to(torch.int64) for k in ("x0", "y0", "nx", "ny")),
                                               tile)
        big = _take(big, entry)
        big.update(x0=tx.to(torch.float32), y0=ty.to(torch.float32), nx=tnx.to(torch.float32),
                   ny=tny.to(torch.float32))
        parts.append(big)
    if not parts:
        if n64:
            _window_pass(zbuf, _take(cols, slice(n32, n32 + n64)), counts[_F32_GROUPS:_LARGE], torch.float64,
                         nf, h, w, perspective, cull_backfaces, chunk_size)
        return
    rest = _cat([_take(cols, slice(n32, n32 + n64)), *parts])
    g = torch.log2(rest["nx"]).ceil_() * _SHAPES + torch.log2(rest["ny"]).ceil_()
    order = torch.argsort(g.to(torch.int16))
    _window_pass(zbuf, _take(rest, order), torch.bincount(g.to(torch.int64), minlength=_F32_GROUPS).tolist(),
                 torch.float64, nf, h, w, perspective, cull_backfaces, chunk_size)


def _window_pass(zbuf, cols, counts, dtype, nf, h, w, perspective, cull_backfaces,
                 chunk_size) -> torch.Tensor:
    """Evaluate windows sorted by shape (``counts[g]`` windows of ``2^(g // 6) x 2^(g % 6)`` slots).

    Coordinates are taken relative to each window's first pixel centre: multiples of 2^-8, so the
    edge-function terms are multiples of 2^-16, exact in float64 always and in float32 for the windows
    :func:`_group_keys` sends there. Edge ``i`` runs from corner ``i + 1`` to ``i + 2`` (opposite corner
    ``i``), so its oriented edge function is proportional to corner ``i``'s barycentric coordinate.
    Returns the positions of float32 windows whose depth plane would lose precision (skipped here).
    """
    dev = zbuf.device
    lsx = torch.cat([torch.full((c,), g // _SHAPES, dtype=dtype, device=dev) for g, c in enumerate(counts)])
    lsy = torch.cat([torch.full((c,), g % _SHAPES, dtype=dtype, device=dev) for g, c in enumerate(counts)])
    sx1 = torch.exp2(lsx) - 1
    sy1 = torch.exp2(lsy) - 1
    # keep the power-of-two window inside the image so that no slot wraps to another row; slots
    # outside the triangle's box fail the exact edge test anyway
    x0 = torch.minimum(cols["x0"].to(dtype), (w - 1) - sx1)
    y0 = torch.minimum(cols["y0"].to(dtype), (h - 1) - sy1)
    ur = [u.to(dtype) - (x0 + 0.5) for u in cols["u"]]
    vr = [t.to(dtype) - (y0 + 0.5) for t in cols["v"]]
    du = [ur[(i + 2) % 3] - ur[(i + 1) % 3] for i in range(3)]
    dv = [vr[(i + 2) % 3] - vr[(i + 1) % 3] for i in range(3)]
    area2 = torch.addcmul(dv[2] * du[1], du[2], dv[1], value=-1.0)  # twice the signed area, exact
    sgn = torch.sign(area2)
    if cull_backfaces:
        sgn = sgn.clamp_max(0.0)  # culled and degenerate triangles get all-zero edges: never inside
    zc = [t.to(dtype) for t in cols["z"]]
    inv_area = area2.abs().clamp_min(1e-30).reciprocal()
    wz = [(t.reciprocal() if perspective else t) * inv_area for t in zc]
    owner_scale = 4096.0 if dtype == torch.float32 else 2.0**24
    rows, depth = [], []
    for i in range(3):
        a = (i + 1) % 3
        ax = (sgn * dv[i]).neg_()  # interior has e >= 0
        by = sgn * du[i]
        c0 = torch.addcmul(ax * ur[a], by, vr[a]).neg_()
        for j, t in enumerate((c0, ax, by)):
            depth.append(t * wz[0]) if i == 0 else depth.__setitem__(j, torch.addcmul(depth[j], t, wz[i]))
        # Top-left rule: the edge owns pixel centres on it iff ax > 0 or (ax == 0 and by > 0), i.e.
        # iff ax * scale + by > 0 (|by| < scale * 2^-8); otherwise e must be > 0: subtract half a step.
        owns = torch.addcmul(by, ax,
                             torch.tensor(owner_scale, dtype=dtype, device=dev)).mul_(256.0).clamp_(0.0, 1.0)
        rows += [torch.addcmul(c0 - _TIE_BIAS, owns, torch.tensor(_TIE_BIAS, dtype=dtype, device=dev)), ax,
                 by]
    fails = torch.zeros(0, dtype=torch.int64, device=dev)
    if dtype == torch.float32:
        dbound = torch.addcmul(torch.addcmul(depth[0].abs(), depth[1].abs(), sx1), depth[2].abs(), sy1)
        zmin = _min3(*zc)
        floor = zmin.reciprocal() if perspective else zmin + 1.0
        bad = (dbound >= 16.0 * floor) & (sgn != 0)
        if bool(bad.any()):
            fails = bad.nonzero().squeeze(1)
            keep = (~bad).to(dtype)
            rows[0] = torch.where(bad, -1.0, rows[0])
            rows[1] = rows[1] * keep
            rows[2] = rows[2] * keep
    coeffs = torch.stack(rows + depth).view(4, 3, -1)
    idx = cols["idx"]
    b = torch.div(idx, nf, rounding_mode="floor")
    base = (b * (h * w) + y0.to(torch.int64) * w + x0.to(torch.int64)).view(1, -1)
    face = (idx - b * nf).view(1, -1)
    start = 0
    for g, cnt in enumerate(counts):
        if cnt:
            srows, offs = _window_offsets(g // _SHAPES, g % _SHAPES, w, dtype, dev)
            step = max(1, chunk_size // srows.shape[0])
            for c in range(start, start + cnt, step):
                e = min(start + cnt, c + step)
                _scatter_window_group(zbuf, coeffs[:, :, c:e], base[:, c:e], face[:, c:e], srows, offs,
                                      perspective)
        start += cnt
    return fails


def _rasterize_clipped(zbuf, v, faces, clip, cam: Camera, focal, principal, cull_backfaces,
                       chunk_size) -> None:
    """Triangles crossing the near plane (or projecting beyond the exact range): float64 ray tests on
    the pixel box of their part in front of the near plane."""
    nf = clip.shape[1]
    h, w = cam.height, cam.width
    perspective = not cam.orthographic
    near = float(cam.near)
    idx = clip.reshape(-1).nonzero().squeeze(1)
    b = torch.div(idx, nf, rounding_mode="floor")
    f = idx - b * nf
    p = v[b.unsqueeze(1), faces[f]]  # (N, 3, 3)
    nrm = torch.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], dim=-1)
    facing = (nrm * p[:, 0]).sum(-1) if perspective else nrm[:, 2]
    keep = facing < 0 if cull_backfaces else facing != 0
    # The part in front of the near plane: vertices in front and edge/near-plane intersections.
    z = p[..., 2]
    pts = [p[:, i] for i in range(3)]
    ok = [z[:, i] >= near for i in range(3)]
    for i in range(3):
        j = (i + 1) % 3
        za, zb = z[:, i], z[:, j]
        crossing = (za - near) * (zb - near) < 0
        tt = ((near - za) / torch.where(crossing, zb - za, torch.ones_like(za))).unsqueeze(1)
        pts.append(p[:, i] + tt * (p[:, j] - p[:, i]))
        ok.append(crossing)
    pts_t = torch.stack(pts, 1)  # (N, 6, 3)
    ok_t = torch.stack(ok, 1)
    fb = focal[b].unsqueeze(1)
    cb = principal[b].unsqueeze(1)
    if perspective:
        sc = pts_t[..., :2] / pts_t[..., 2:3].clamp_min(near) * fb + cb
    else:
        sc = pts_t[..., :2] * fb + cb
    inf = torch.tensor(float("inf"), dtype=sc.dtype, device=sc.device)
    lim = float(max(h, w)) + 1
    lo = torch.where(ok_t.unsqueeze(-1), sc, inf).amin(1).clamp(-1.0, lim)
    hi = torch.where(ok_t.unsqueeze(-1), sc, -inf).amax(1).clamp(-1.0, lim)
    x0 = torch.ceil(lo[:, 0] - 0.5).clamp(0, w)
    x1 = torch.floor(hi[:, 0] - 0.5).clamp(-1, w - 1)
    y0 = torch.ceil(lo[:, 1] - 0.5).clamp(0, h)
    y1 = torch.floor(hi[:, 1] - 0.5).clamp(-1, h - 1)
    keep &= (x1 >= x0) & (y1 >= y0) & ok_t.any(1)
    if not bool(keep.any()):
        return
    k = keep.nonzero().squeeze(1)
    x0, y0 = x0[k].long(), y0[k].long()
    nx, ny = (x1[k].long() - x0 + 1), (y1[k].long() - y0 + 1)
    tile = _tile_size(h, w)
    entry, tx, ty, tnx, tny = _split_tiles(x0, y0, nx, ny, tile)
    kb = k[entry]
    table = torch.cat(
        [p[kb].reshape(-1, 9), focal[b[kb]], principal[b[kb]],
         torch.stack([tx, ty, tnx, tny], 1).to(torch.float64)], 1
    )
    base = b[kb] * (h * w) + ty * w + tx
    face = f[kb]
    step = max(1, chunk_size // (tile * tile))
    for c0 in range(0, table.shape[0], step):
        _clip_kernel(zbuf, table[c0 : c0 + step], base[c0 : c0 + step], face[c0 : c0 + step], tile, w,
                     perspective, near)


def _clip_kernel(zbuf, table, base, face, tile: int, width: int, perspective: bool, near: float) -> None:
    """Float64 ray/triangle test on ``tile x tile`` windows; inclusive on edges.

    ``table`` columns: x0 y0 z0 x1 y1 z1 x2 y2 z2 fx fy cx cy u0 v0 nx ny (u0, v0: window origin pixel).
    """
    col = lambda i: table[:, i : i + 1]
    dyi, dxi = torch.meshgrid(torch.arange(tile, device=table.device),
                              torch.arange(tile, device=table.device), indexing="ij")
    dx = dxi.reshape(1, -1).to(torch.float64)
    dy = dyi.reshape(1, -1).to(torch.float64)
    rx = (col(13) + dx + 0.5 - col(11)) / col(9)
    ry = (col(14) + dy + 0.5 - col(12)) / col(10)
    d = []
    for i in range(3):
        x, y, z = col(3 * i), col(3 * i + 1), col(3 * i + 2)
        d.append((x - z * rx, y - z * ry) if perspective else (x - rx, y - ry))
    e = [d[(i + 1) % 3][0] * d[(i + 2) % 3][1] - d[(i + 1) % 3][1] * d[(i + 2) % 3][0] for i in range(3)]
    s = e[0] + e[1] + e[2]
    sign = torch.sign(s)
    inside = (e[0] * sign >= 0) & (e[1] * sign >= 0) & (e[2] * sign >= 0) & (s != 0)
    inside &= (dx < col(15)) & (dy < col(16))
    depth = (e[0] * col(2) + e[1] * col(5) + e[2] * col(8)) / torch.where(s != 0, s, torch.ones_like(s))
    inside &= depth >= near
    if perspective:
        hi = torch.where(inside, depth.clamp_min(near).reciprocal(),
                         0.0).to(torch.float32).view(torch.int32).neg_()
    else:
        hi = torch.where(inside, depth, float("inf")).to(torch.float32).view(torch.int32) - _INF_BITS
    key = torch.add(face.unsqueeze(1), hi.to(torch.int64), alpha=1 << 32)
    pix = base.unsqueeze(1) + (dyi.reshape(1, -1) * width + dxi.reshape(1, -1))
    pix = torch.where(inside, pix, base.unsqueeze(1))  # slots past the window edge must not wrap
    zbuf.scatter_reduce_(0, pix.reshape(-1), key.reshape(-1), "amin")


# ---------------------------------------------------------------------------------------------------
# differentiable barycentrics


#: how far outside [0, 1] a barycentric coordinate may be before it is clamped to the triangle: what a pixel
#: centre 1/256 px (the snap) outside a triangle 0.08 px high gives; thinner ones are slivers
BARY_SLACK = 0.05


def _bounded_barycentrics(bary: torch.Tensor) -> torch.Tensor:
    """``(P, 3)`` barycentrics with the rows that leave ``[-BARY_SLACK, 1 + BARY_SLACK]`` replaced by their
    clamped and renormalised values (the nearest point of the triangle, roughly); the others untouched, so
    their gradients stay smooth."""
    wild = ((bary < -BARY_SLACK) | (bary > 1 + BARY_SLACK)).any(1, keepdim=True)
    if not bool(wild.any()):
        return bary
    clamped = bary.clamp(0.0, 1.0)
    clamped = clamped / clamped.sum(1, keepdim=True).clamp_min(1e-12)
    return torch.where(wild, clamped, bary)


def pixel_barycentrics(
    vertices_camera: torch.Tensor,
    faces: torch.Tensor,
    triangle_id: torch.Tensor,
    camera: Camera,
) -> Fragments:
    """Perspective-correct barycentrics and depth of the given triangle at every covered pixel centre.

    Uses the ray formulation ``d_i = (x_i - z_i r_x, y_i - z_i r_y)`` with the pixel ray
    ``r = ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy)`` (orthographic: ``d_i = (x_i, y_i) - r``) and
    ``b_i ~ d_j x d_k``: well conditioned, valid for triangles crossing the near plane, and
    differentiable with respect to the vertices and to ``fx, fy, cx, cy, R, t`` (through the vertices).
    Pixels whose centre falls outside the exact (unsnapped) triangle by less than the 1/256 px snap get
    slightly negative coordinates; they are not clamped, so gradients stay smooth. On a sliver (an edge-on
    triangle thinner than the snap) that distance is a large fraction of the triangle's height and the
    coordinates explode (measured: -2900 x the albedo at a silhouette pixel of a fit); coordinates beyond
    ``BARY_SLACK`` outside ``[0, 1]`` are clamped to the triangle and renormalised instead.

    Args:
        vertices_camera: ``(B, V, 3)``.
        faces: ``(F, 3)``.
        triangle_id: ``(B, H, W)`` from :func:`rasterize_triangle_ids`.
        camera: the cameras used for rasterization.

    Returns:
        :class:`Fragments`.
    """
    bsz, nv, _ = vertices_camera.shape
    _, h, w = triangle_id.shape
    cam = camera.expand(bsz) if camera.batch_size != bsz else camera
    dt = vertices_camera.dtype
    flat = triangle_id.reshape(-1)
    pix = (flat >= 0).nonzero().squeeze(1)
    fid = flat.index_select(0, pix)
    bidx = torch.div(pix, h * w, rounding_mode="floor")
    rem = pix - bidx * (h * w)
    row = torch.div(rem, w, rounding_mode="floor")
    colm = rem - row * w
    pverts = faces.index_select(0, fid)  # (P, 3)
    vflat = vertices_camera.reshape(-1, 3)
    offs = bidx * nv
    f = cam.focal.to(dt).index_select(0, bidx)
    c = cam.principal.to(dt).index_select(0, bidx)
    rx = (colm.to(dt) + 0.5 - c[:, 0]) / f[:, 0]
    ry = (row.to(dt) + 0.5 - c[:, 1]) / f[:, 1]
    d, zs = [], []
    for i in range(3):
        p = vflat.index_select(0, pverts[:, i] + offs)  # (P, 3)
        x, y, z = p.unbind(1)
        d.append((x - rx, y - ry) if cam.orthographic else (x - z * rx, y - z * ry))
        zs.append(z)
    e = [d[(i + 1) % 3][0] * d[(i + 2) % 3][1] - d[(i + 1) % 3][1] * d[(i + 2) % 3][0] for i in range(3)]
    s = e[0] + e[1] + e[2]
    s = torch.where(s != 0, s, torch.ones_like(s))
    bary_p = _bounded_barycentrics(torch.stack(e, 1) / s.unsqueeze(1))
    depth_p = (bary_p * torch.stack(zs, 1)).sum(1)
    return Fragments(
        triangle_id=triangle_id,
        pixel_index=pix,
        pixel_bary=bary_p,
        pixel_faces=fid,
        pixel_batch=bidx,
        pixel_vertices=pverts,
        pixel_depth=depth_p,
    )


def vertices_to_camera(vertices: torch.Tensor, faces: torch.Tensor,
                       camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Validated camera-space vertices ``(B, V, 3)`` (broadcast to the cameras' batch) and int64 faces:
    the common first step of :func:`rasterize` and :func:`~.reference.rasterize_reference`."""
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a momoprt_torch.rendering.Camera, got {type(camera).__name__}")
    if vertices.dim() == 2:
        vertices = vertices.unsqueeze(0)
    check_tensor(vertices, (None, None, 3), "vertices")
    check_faces(faces, vertices.shape[1])
    faces = faces.to(device=vertices.device, dtype=torch.int64)
    bsz = max(vertices.shape[0], camera.batch_size)
    if vertices.shape[0] not in (1, bsz) or camera.batch_size not in (1, bsz):
        raise ShapeError(
            f"vertices: expected shape (B, V, 3) with B = 1 or the {camera.batch_size} cameras, got "
            f"{tuple(vertices.shape)}"
        )
    v_cam = camera.world_to_camera(vertices)
    if v_cam.shape[0] != bsz:
        v_cam = v_cam.expand(bsz, -1, -1)
    return v_cam, faces


def rasterize(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    camera: Camera,
    *,
    cull_backfaces: bool = False,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> Fragments:
    """Rasterize a batch of meshes: nearest triangle, barycentrics and depth per pixel centre.

    Args:
        vertices: ``(B, V, 3)`` or ``(V, 3)`` world-space vertices (one mesh topology for the batch).
        faces: ``(F, 3)`` int64, counter-clockwise seen from outside.
        camera: ``B`` cameras or one (broadcast against the vertices' batch).
        cull_backfaces: skip triangles seen from behind.
        chunk_size: bound on candidate (triangle, pixel) pairs held in memory at once.

    Returns:
        :class:`Fragments`; ``bary`` and ``depth`` are differentiable with respect to ``vertices`` and
        the camera's tensors.

    Example:
        >>> cam = Camera.create(100.0, width=8, height=8, translation=torch.tensor([0.0, 0.0, 5.0]))
        >>> v = torch.tensor([[-1.0, -1, 0], [1, -1, 0], [0, 1, 0]])
        >>> frags = rasterize(v, torch.tensor([[0, 1, 2]]), cam)
        >>> frags.triangle_id.shape, bool(frags.mask.any())
        (torch.Size([1, 8, 8]), True)
    """
    v_cam, faces = vertices_to_camera(vertices, faces, camera)
    ids = rasterize_triangle_ids(v_cam, faces, camera, cull_backfaces=cull_backfaces, chunk_size=chunk_size)
    return pixel_barycentrics(v_cam, faces, ids, camera)
