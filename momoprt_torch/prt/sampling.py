"""Ray directions for the PRT bake: low-discrepancy lattices, per-vertex frames, counter-based randomness.

The bake integrates over the hemisphere above each vertex (``n . w > 0``). Directions come from one fixed
Fibonacci lattice in a local frame whose ``z`` axis is the normal, rotated per vertex by a random angle
about the normal:

* ``kind="vector"`` uses a cosine-weighted lattice (Malley's method: the 2-D Fibonacci lattice mapped
  area-uniformly to the unit disk and lifted to the hemisphere), so the clamped cosine is importance
  sampled and every ray carries the same weight ``pi / N``;
* ``kind="matrix"`` uses a uniform hemisphere lattice (weight ``2 pi / N``), since ``Y_j Y_k`` has no
  cosine factor.

Both lattices are stratified in ``z = n . w`` (a midpoint rule), which aligns the strata with the horizon,
where visibility is most often discontinuous. The random azimuth decorrelates the lattice between
neighbouring vertices (so residual error is noise, not a visible pattern) and is a pure function of
``(seed, vertex index)`` through a counter-based hash: results do not depend on chunking, vertex masks,
the number of processes or the order of work.

Because the lattice is fixed in the local frame, the SH basis of the local directions is computed once per
bake and rotated per vertex with a ``K x K`` block-diagonal SH rotation (see :mod:`momoprt_torch.prt.bake`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..checks import check_tensor

__all__ = [
    "KINDS",
    "cosine_hemisphere_lattice",
    "fibonacci_lattice",
    "hash_uniform",
    "local_directions",
    "sample_seed",
    "splitmix64",
    "tangent_frames",
    "uniform_hemisphere_lattice",
    "vertex_rotations",
    "vertex_rotations_np",
]

KINDS = ("vector", "matrix")

_GOLDEN_64 = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0  # 1 / golden ratio


def splitmix64(x: np.ndarray) -> np.ndarray:
    """The SplitMix64 finaliser, elementwise on a ``uint64`` array (a high-quality 64-bit bijection)."""
    x = np.asarray(x, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = x + _GOLDEN_64
        z = (z ^ (z >> np.uint64(30))) * _MIX1
        z = (z ^ (z >> np.uint64(27))) * _MIX2
        return z ^ (z >> np.uint64(31))


def _key(seed: int, stream: int) -> np.ndarray:
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
    s = splitmix64(np.array([int(seed) % (1 << 64)], dtype=np.uint64))
    return splitmix64(s ^ np.array([stream], dtype=np.uint64))


def hash_uniform(seed: int, index: np.ndarray | torch.Tensor, stream: int = 0) -> np.ndarray:
    """Uniform numbers in ``[0, 1)`` that depend only on ``(seed, stream, index)``, ``float64``.

    Args:
        seed: non-negative int.
        index: integer array of any shape (e.g. vertex indices).
        stream: selects an independent stream for the same seed and index.
    """
    idx = np.asarray(index.cpu().numpy() if isinstance(index, torch.Tensor) else index).astype(np.int64)
    z = splitmix64(_key(seed, stream) ^ idx.astype(np.uint64))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def sample_seed(seed: int, index: int) -> int:
    """The seed of training sample ``index`` of a set seeded with ``seed`` (a 62-bit int).

    Depends only on ``(seed, index)``, so a sample bakes the same in any shard, job or order.
    """
    z = splitmix64(_key(seed, 0x5EED) ^ np.array([int(index)], dtype=np.uint64))
    return int(z[0] >> np.uint64(2))


def fibonacci_lattice(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The 2-D Fibonacci lattice ``u_i = (i + 1/2) / n``, ``v_i = frac(i / phi)`` in ``[0, 1)^2``, float64."""
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"num_rays: expected a positive int, got {n!r}")
    i = np.arange(n, dtype=np.float64)
    return (i + 0.5) / n, np.mod(i * _INV_PHI, 1.0)


def cosine_hemisphere_lattice(n: int) -> np.ndarray:
    """``n`` cosine-distributed directions about ``+z`` (pdf ``cos(theta) / pi``), ``(n, 3)`` float64.

    ``z`` takes the values ``sqrt(1 - u_i)`` (never 0: no ray is exactly tangent).
    """
    u, v = fibonacci_lattice(n)
    r = np.sqrt(u)
    phi = 2.0 * math.pi * v
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1.0 - u)], axis=-1)


def uniform_hemisphere_lattice(n: int) -> np.ndarray:
    """``n`` area-uniform directions on the hemisphere ``z > 0`` (pdf ``1 / (2 pi)``), ``(n, 3)`` float64."""
    u, v = fibonacci_lattice(n)
    z = 1.0 - u
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = 2.0 * math.pi * v
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def local_directions(n: int, kind: str) -> np.ndarray:
    """The local-frame lattice used by ``kind`` (``"vector"``: cosine-weighted, ``"matrix"``: uniform)."""
    if kind == "vector":
        return cosine_hemisphere_lattice(n)
    if kind == "matrix":
        return uniform_hemisphere_lattice(n)
    raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")


def _frames_np(normals: np.ndarray) -> np.ndarray:
    x, y, z = normals[:, 0], normals[:, 1], normals[:, 2]
    sign = np.where(z >= 0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    t = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=-1)
    bt = np.stack([b, sign + y * y * a, -y], axis=-1)
    return np.stack([t, bt, normals], axis=-1)


def tangent_frames(normals: torch.Tensor) -> torch.Tensor:
    """Right-handed orthonormal frames ``[t, b, n]`` (as columns) for unit normals ``(V, 3)`` -> ``(V, 3,
    3)``.

    Branchless construction of Duff et al. (2017); exact at the poles. Computed in float64 numpy
    (elementwise only, so bit-for-bit reproducible in any process).
    """
    check_tensor(normals, ("V", 3), "normals")
    out = _frames_np(normals.detach().cpu().to(torch.float64).numpy())
    return torch.from_numpy(out).to(normals.dtype)


def vertex_rotations_np(normals: np.ndarray, seed: int, vertex_index: np.ndarray) -> np.ndarray:
    """:func:`vertex_rotations` on float64 numpy arrays (the bake's internal path)."""
    frames = _frames_np(np.asarray(normals, dtype=np.float64))
    phi = 2.0 * math.pi * hash_uniform(seed, vertex_index)
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    t, b, n = frames[:, :, 0], frames[:, :, 1], frames[:, :, 2]
    return np.stack([c * t + s * b, -s * t + c * b, n], axis=-1)


def vertex_rotations(normals: torch.Tensor, seed: int, vertex_index: torch.Tensor) -> torch.Tensor:
    """Per-vertex rotations ``R_i`` mapping local lattice directions to world: ``w = R_i @ w_local``.

    ``R_i = [t, b, n] @ Rz(phi_i)`` with a uniform azimuth ``phi_i`` drawn from ``(seed, vertex_index[i])``.

    Args:
        normals: unit normals ``(V, 3)``.
        seed: non-negative int.
        vertex_index: ``(V,)`` global vertex indices (the randomness follows them, not the row order).

    Returns:
        ``(V, 3, 3)`` proper rotations in the dtype of ``normals``.

    Example:
        >>> r = vertex_rotations(torch.tensor([[0.0, 0.0, 1.0]]), 0, torch.tensor([0]))
        >>> r[0, :, 2].tolist()  # the third column is the normal
        [0.0, 0.0, 1.0]
    """
    check_tensor(normals, ("V", 3), "normals")
    idx = torch.as_tensor(vertex_index).cpu().numpy()
    out = vertex_rotations_np(normals.detach().cpu().to(torch.float64).numpy(), seed, idx)
    return torch.from_numpy(out).to(device=normals.device, dtype=normals.dtype)
