"""Per-vertex radiance transfer by ray casting with embree ("full PRT").

Definitions (``Y_k`` real SH, ``V_i(w) = 1`` when the ray from vertex ``i`` in direction ``w`` escapes the
mesh; any hit, front or back face, occludes):

* ``kind="vector"``: ``t_i[k] = int V_i(w) max(0, n_i . w) Y_k(w) dw``; shadowed irradiance
  ``E_i = t_i . l``.
* ``kind="matrix"``: ``T_i[j, k] = int V_i(w) Y_j(w) Y_k(w) dw``; ``E_i = sum_j A_l(j) Y_j(n_i) (T_i l)_j``.
  Directions below the tangent plane (``n_i . w <= 0``) count as visible: the surface itself always blocks
  them and the clamped cosine of the shading removes them, and this is what makes an unoccluded vertex
  give exactly ``T = I`` (the local model) instead of a matrix that darkens every vertex by the ringing
  of the band-limited clamped cosine below the horizon.
* ambient occlusion ``ao_i = 1/pi int V_i(w) max(0, n_i . w) dw`` (1 = unoccluded).

Estimator: the unoccluded integrals are known in closed form (``A_l Y(n)``, ``I``, 1), so the bake
estimates only the *occluded* part and subtracts it (a control variate with coefficient 1)::

    t_i = A_l Y(n_i) - pi / N        sum_{s occluded} Y(w_s)           (cosine-weighted lattice)
    T_i = I          - 2 pi / N      sum_{s occluded} Y(w_s) Y(w_s)^T  (uniform hemisphere lattice)
    ao_i = 1 - 1 / N sum_{s occluded} 1            (vector)   or   1 - 2 / N sum_{s occluded} cos(theta_s)

Unoccluded vertices are therefore exact, and noise comes only from occluded directions. Directions are
a Fibonacci lattice in the vertex's frame under a random rotation about the normal
(:mod:`momoprt_torch.prt.sampling`); as the lattice is fixed in the local frame, ``sum Y(w_s)`` is
accumulated against the SH basis of the *local* directions (one matrix product per chunk, in float64) and
rotated to world space with the vertex's ``K x K`` SH rotation.

Ray origins are moved along the normal by ``offset`` (default ``offset_scale`` x the bounding-box diagonal of
the vertices the triangles use) so that rays do not hit the triangles around their own vertex. Work is
split in chunks of vertices (bounded memory at any mesh size and ray count) and, with ``workers > 1``,
spread over processes (embreex holds the GIL, so threads would not help); results do not depend on the
number of processes.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
import uuid
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from functools import lru_cache
from multiprocessing import get_context
from multiprocessing import process as mp_process
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm.auto import tqdm

from ..checks import check_shape, vertex_mask_indices
from ..mesh import check_faces
from ..radiance import transfer_irradiance
from ..sh import lambert_coefficients, num_coeffs, sphere_quadrature
from . import trace
from .sampling import KINDS, local_directions, vertex_rotations_np

if TYPE_CHECKING:
    from typing_extensions import Self

__all__ = [
    "DEFAULT_NUM_RAYS",
    "DEFAULT_OFFSET_SCALE",
    "ESTIMATOR",
    "BakePool",
    "BakeResult",
    "BakeSettings",
    "bake_transfer",
    "check_spawnable_main",
    "resolve_workers",
    "transfer_irradiance",
]

# Measured on the ICT-FaceKit face and the synthetic head (see scripts/benchmark_bake.py and the README):
# 1024 rays keep the shadowed irradiance under the side and the ambient light within 1 % relative RMS of a
# 65536-ray bake for both kinds.
DEFAULT_NUM_RAYS = 1024
DEFAULT_OFFSET_SCALE = 1e-4
# Names the estimator; part of the settings so that sets baked by a changed estimator are not mixed.
ESTIMATOR = "hemisphere-fibonacci-lattice/azimuth-rotation/occluded-control-variate/v1"
# Rays traced per block (bounds memory to ~100 MB per process whatever the mesh size and ray count).
MAX_RAYS_PER_BLOCK = 1 << 20


def resolve_workers(workers: int | None) -> int:
    """``None``, 0 or a negative number mean all cores; otherwise the number itself."""
    if workers is None or (isinstance(workers, int) and workers <= 0):
        return max(1, os.cpu_count() or 1)
    if not isinstance(workers, (int, np.integer)) or isinstance(workers, bool):
        raise TypeError(f"workers: expected an int, got {workers!r}")
    return int(workers)


@dataclass(frozen=True)
class BakeSettings:
    """Everything that determines a bake's numbers (recorded with every baked training set)."""

    bands: int
    kind: str
    num_rays: int
    seed: int
    offset: float
    offset_scale: float | None
    chunk_size: int
    robust: bool = True
    estimator: str = ESTIMATOR

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class BakeResult:
    """The output of :func:`bake_transfer`.

    Attributes:
        transfer: ``(M, K)`` (vector) or ``(M, K, K)`` (matrix) float32, one row per baked vertex.
        ao: ``(M,)`` float32 ambient occlusion (1 = unoccluded), or ``None``.
        vertex_index: ``(M,)`` int64 indices of the baked vertices (all vertices without a mask).
        normals: ``(M, 3)`` float32 unit normals used (the matrix kind shades with them).
        settings: the :class:`BakeSettings` used.
        num_rays_traced: total rays cast.
        seconds: wall time.
    """

    transfer: torch.Tensor
    ao: torch.Tensor | None
    vertex_index: torch.Tensor
    normals: torch.Tensor
    settings: BakeSettings
    num_rays_traced: int = 0
    seconds: float = 0.0

    @property
    def kind(self) -> str:
        return self.settings.kind

    def irradiance(self, light: torch.Tensor) -> torch.Tensor:
        """Shadowed irradiance ``(M, C)`` under an SH light ``(K, C)``."""
        return transfer_irradiance(self.transfer, light, self.kind, self.normals)


@contextlib.contextmanager
def _single_threaded_children():
    """Child processes inherit these at spawn: one BLAS/OpenMP thread each (the processes are the
    parallelism; spinning BLAS threads would steal cores from embree)."""
    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    old = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: "1" for k in keys})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def check_spawnable_main(workers: int) -> None:
    """Raise ``RuntimeError`` when worker processes cannot start: the spawn start method re-imports the
    main script in every worker, and a script read from stdin (``python -``) cannot be re-imported (the
    workers died at start and the bake failed with ``BrokenProcessPool``)."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if getattr(getattr(main, "__spec__", None), "name", None) is not None or path is None:
        return  # python -m / an interactive session / a notebook: nothing to re-import by path
    if not os.path.isfile(os.path.join(mp_process.ORIGINAL_DIR or "", path)):
        raise RuntimeError(
            f"workers={workers}: bake worker processes are started with 'spawn', which re-imports the main "
            f"script, but __main__ is {path!r} (e.g. code piped into 'python -'), which cannot be "
            "re-imported. "
            "Save the code to a file, put the work under 'if __name__ == \"__main__\":' and run the file, "
            "or use workers=1.")


class BakePool:
    """A pool of bake worker processes, reusable across :func:`bake_transfer` calls.

    Workers are started eagerly (spawn start method, one BLAS thread each). Each worker keeps the embree
    scene of the current mesh and rebuilds it when a new mesh arrives.

    Example:
        >>> with BakePool(2) as pool:  # doctest: +SKIP
        ...     a = bake_transfer(v1, f, pool=pool)
        ...     b = bake_transfer(v2, f, pool=pool)
    """

    def __init__(self, workers: int) -> None:
        self.workers = resolve_workers(workers)
        self._executor: ProcessPoolExecutor | None = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        if self._executor is not None:
            return
        check_spawnable_main(self.workers)
        with _single_threaded_children():
            # watch_parent: workers exit when this process dies, even by SIGKILL
            self._executor = ProcessPoolExecutor(max_workers=self.workers, mp_context=get_context("spawn"),
                                                 initializer=trace.watch_parent, initargs=(os.getpid(),))
            # Submitting one no-op per worker spawns them all now, while the environment is set.
            list(self._executor.map(trace.ping, range(self.workers)))

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def worker_pids(self) -> list[int]:
        """Process ids of the running workers (none before :meth:`start` or after :meth:`close`)."""
        if self._executor is None:
            return []
        return list(self._executor._processes)  # the one place that reads the executor's private table

    def submit(self, *args):
        if self._executor is None:
            self.start()
        return self._executor.submit(trace.worker_bake_chunk, *args)


def _check_finite_np(x: np.ndarray, name: str) -> None:
    """Like :func:`momoprt_torch.checks.check_finite`, on a numpy array."""
    bad = ~np.isfinite(x)
    if bad.any():
        raise ValueError(f"{name}: expected finite values, found {int(bad.sum())} NaN/inf entries")


def vertex_normals_np(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """:func:`momoprt_torch.mesh.vertex_normals` for one float64 mesh in numpy (area-weighted, zero-area
    triangles add nothing, isolated vertices get ``+z``), single-threaded and reproducible (``bincount``
    sums in a fixed order). Checked against the shared torch version in the tests."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fn = np.cross(b - a, c - a)
    nv = vertices.shape[0]
    acc = np.stack([sum(np.bincount(faces[:, corner], weights=fn[:, d], minlength=nv) for corner in range(3))
                    for d in range(3)], axis=-1)
    sq = (acc * acc).sum(-1, keepdims=True)
    # the same relative threshold as the torch version: tiny against the mesh scale means isolated
    scale = max(float(np.abs(vertices).max()) ** 2, 1e-30) if nv else 1.0
    eps = math.sqrt(scale) * 1e-12
    ok = sq > eps * eps
    fallback = np.zeros_like(acc)
    fallback[:, 2] = 1.0
    return np.where(ok, acc / np.sqrt(np.where(ok, sq, 1.0)), fallback)


def _fixed_point(basis: np.ndarray, rays_per_block: int) -> np.ndarray:
    """Round ``basis`` to a multiple of ``2**-e`` so that every partial sum of up to ``rays_per_block``
    entries is exact in float64: the accumulation then gives the same bits in any summation order, so a
    bake does not depend on BLAS threading (which differs between a process and its workers). The
    rounding error (``< 2**-31`` for a million rays) is far below float32 resolution."""
    bound = max(float(np.abs(basis).max()), 1e-300) * max(1, rays_per_block)
    e = min(60, 52 - math.ceil(math.log2(bound)))
    return np.ldexp(np.round(np.ldexp(basis, e)), -e)


def _local_basis(local_dirs: np.ndarray, bands: int, kind: str, rays_per_block: int):
    """Functions of the local direction accumulated over occluded rays: ``(N, P)`` float64 (fixed point),
    plus the upper-triangle indices for the matrix kind."""
    y = trace.sh_basis_np(local_dirs, bands)
    if kind == "vector":
        basis, iu = np.concatenate([y, np.ones_like(y[:, :1])], axis=1), None
    else:
        k = y.shape[1]
        iu = np.triu_indices(k)
        basis = np.concatenate([y[:, iu[0]] * y[:, iu[1]], local_dirs[:, 2:3]], axis=1)
    return _fixed_point(basis, rays_per_block), iu


@lru_cache(maxsize=16)
def rotation_quadrature(bands: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes ``(S, 3)`` and weighted basis ``w_s Y(q_s)`` ``(S, K)`` of the exact product rule used by
    :func:`~momoprt_torch.prt.trace.sh_rotations_np` (Gauss-Legendre with ``bands`` nodes x ``2 bands``
    azimuths is exact for products of two band-limited SH)."""
    dirs, w = sphere_quadrature(bands, torch.float64)
    dirs, w = dirs.numpy(), w.numpy()
    return dirs, trace.sh_basis_np(dirs, bands) * w[:, None]


def sh_rotations_np(rotations: np.ndarray, bands: int) -> np.ndarray:
    """SH rotation matrices ``M`` with ``Y(R w) = M Y(w)``: ``(C, 3, 3) -> (C, K, K)`` float64 (numpy einsum
    only: bit-for-bit reproducible in any process). Equal to :func:`momoprt_torch.sh.sh_rotation_matrix`."""
    q, yw = rotation_quadrature(bands)
    return trace.sh_rotations_np(rotations, bands, q, yw)


def _checked_counts(num_rays, seed, chunk_size) -> tuple[int, int]:
    """``(num_rays, chunk_size)`` as ints after checking them and ``seed`` (``chunk_size`` ``None``: as many
    vertices as fill a ray block)."""
    if not isinstance(num_rays, (int, np.integer)) or isinstance(num_rays, bool) or num_rays < 1:
        raise ValueError(f"num_rays: expected a positive int, got {num_rays!r}")
    num_rays = int(num_rays)
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
    if chunk_size is None:
        chunk_size = max(1, MAX_RAYS_PER_BLOCK // num_rays)
    if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size: expected a positive int, got {chunk_size!r}")
    return num_rays, int(chunk_size)


def _unit_normals_np(normals: torch.Tensor) -> np.ndarray:
    """Given normals ``(V, 3)`` as unit float64 vectors; zero or non-finite ones are an error."""
    nrm_np = normals.detach().cpu().to(torch.float64).numpy()
    _check_finite_np(nrm_np, "normals")
    length = np.sqrt((nrm_np * nrm_np).sum(-1))
    bad = length < 1e-12
    if bad.any():
        raise ValueError(f"normals: expected non-zero vectors, found {int(bad.sum())} zero normals "
                         f"(first at vertex {int(np.flatnonzero(bad)[0])})")
    return nrm_np / length[:, None]


def _ray_offset(offset, offset_scale: float, pos_np: np.ndarray, faces_np: np.ndarray,
                index: torch.Tensor) -> tuple[float, float | None]:
    """``(offset used, offset_scale or None)``: the given ``offset``, else ``offset_scale`` times the scene's
    diagonal."""
    if offset is not None:
        offset = float(offset)
        if not (math.isfinite(offset) and offset >= 0):
            raise ValueError(f"offset: expected a finite non-negative number, got {offset!r}")
        return offset, None
    if not (math.isfinite(offset_scale) and offset_scale >= 0):
        raise ValueError(f"offset_scale: expected a finite non-negative number, got {offset_scale!r}")
    # The scene's scale is that of its triangles (else the baked vertices): one stray unreferenced vertex far
    # away must not move every ray origin.
    used = np.unique(faces_np) if faces_np.size else index.numpy()
    diag = float(np.linalg.norm(pos_np[used].max(0) - pos_np[used].min(0))) if used.size else 0.0
    return offset_scale * (diag if diag > 0 else 1.0), offset_scale


def _checked_mesh_np(vertices: torch.Tensor, faces, normals: torch.Tensor | None):
    """Validated float64 positions ``(V, 3)``, int64 faces ``(F, 3)`` and unit normals ``(V, 3)`` (the
    area-weighted vertex normals when ``normals`` is None) as numpy arrays, with clear errors first."""
    sizes = check_shape(vertices, ("V", 3), "vertices")
    if not vertices.is_floating_point():
        raise TypeError(f"vertices: expected a floating point tensor, got dtype {vertices.dtype}")
    pos_np = vertices.detach().cpu().to(torch.float64).numpy()
    _check_finite_np(pos_np, "vertices")
    faces = torch.as_tensor(faces)
    check_faces(faces, sizes["V"])
    faces_np = faces.detach().cpu().numpy().astype(np.int64)
    if normals is None:
        return pos_np, faces_np, vertex_normals_np(pos_np, faces_np)
    check_shape(normals, ("V", 3), "normals", sizes)
    return pos_np, faces_np, _unit_normals_np(normals)


def bake_transfer(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    normals: torch.Tensor | None = None,
    bands: int = 3,
    kind: str = "vector",
    num_rays: int = DEFAULT_NUM_RAYS,
    vertex_mask: torch.Tensor | None = None,
    seed: int = 0,
    workers: int = 1,
    offset: float | None = None,
    chunk_size: int | None = None,
    progress: bool = True,
    return_ao: bool = True,
    *,
    offset_scale: float = DEFAULT_OFFSET_SCALE,
    robust: bool = True,
    pool: BakePool | None = None,
    timing: dict | None = None,
) -> BakeResult:
    """Bake per-vertex radiance transfer (and ambient occlusion) of a triangle mesh with embree.

    Args:
        vertices: ``(V, 3)`` positions (any floating dtype; traced in float32, integrated in float64).
        faces: ``(F, 3)`` int triangle indices; every triangle occludes (front and back), zero-area ones
            are ignored.
        normals: ``(V, 3)`` normals (normalised here); default area-weighted vertex normals.
        bands: SH bands (``K = bands**2``).
        kind: ``"vector"`` (``(V, K)``, ``E = t . l``) or ``"matrix"`` (``(V, K, K)``).
        num_rays: rays per vertex over the hemisphere above it.
        vertex_mask: bake only these vertices (bool ``(V,)`` or int indices); all triangles still occlude.
        seed: seeds the per-vertex lattice rotations (a vertex's rays depend only on ``(seed, index)``).
        workers: processes (1 = in this process; 0/-1 = all cores).
        offset: ray origin offset along the normal in mesh units; default ``offset_scale`` x the
            bounding-box diagonal of the vertices the triangles use.
        chunk_size: vertices per work item; default ``max(1, 2**20 // num_rays)`` (bounded memory).
        progress: show a tqdm progress bar.
        return_ao: also return ambient occlusion.
        offset_scale: relative offset used when ``offset`` is None.
        robust: watertight embree traversal.
        pool: a :class:`BakePool` to reuse (then ``workers`` is ignored).
        timing: if given (in-process bakes only), ``timing["trace"]`` accumulates the seconds spent
            inside embree and ``timing["total"]`` the wall time (for benchmarks).

    Returns:
        :class:`BakeResult` with ``transfer`` float32 ``(M, K)`` or ``(M, K, K)``, ``ao`` ``(M,)``,
        ``vertex_index`` ``(M,)`` (M = number of baked vertices), ``normals`` and ``settings``, on the
        device of ``vertices`` (the bake itself runs on the CPU).

    Example:
        >>> import trimesh
        >>> s = trimesh.creation.icosphere(subdivisions=2)
        >>> res = bake_transfer(torch.tensor(s.vertices), torch.tensor(s.faces), num_rays=64, progress=False)
        >>> res.transfer.shape, float(res.ao.min())  # a convex shape is unoccluded
        (torch.Size([162, 9]), 1.0)
    """
    t_start = time.perf_counter()
    # Bookkeeping runs in float64 numpy: single-threaded (processes are the parallelism; small
    # multi-threaded torch kernels stall on a busy machine) and reproducible bit for bit.
    pos_np, faces_np, nrm_np = _checked_mesh_np(vertices, faces, normals)
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    k = num_coeffs(bands)
    num_rays, chunk_size = _checked_counts(num_rays, seed, chunk_size)
    index = vertex_mask_indices(vertex_mask, pos_np.shape[0])
    offset_used, offset_scale = _ray_offset(offset, offset_scale, pos_np, faces_np, index)

    m = index.numel()
    settings = BakeSettings(bands=bands, kind=kind, num_rays=num_rays, seed=int(seed), offset=offset_used,
                            offset_scale=offset_scale, chunk_size=chunk_size, robust=bool(robust))

    rays_per_block = min(num_rays, MAX_RAYS_PER_BLOCK)
    local_np = local_directions(num_rays, kind)
    basis_np, _ = _local_basis(local_np, bands, kind, rays_per_block)
    verts_np = pos_np.astype(np.float32)
    faces_np = faces_np.astype(np.int32)
    index_np = index.numpy()

    chunks = [index_np[s:s + chunk_size] for s in range(0, m, chunk_size)]
    rotations = [vertex_rotations_np(nrm_np[c], int(seed), c) for c in chunks]

    own_pool = None
    workers = resolve_workers(workers) if pool is None else pool.workers
    if pool is None and workers > 1 and len(chunks) > 1:
        own_pool = pool = BakePool(workers)

    transfer = np.empty((m, k) if kind == "vector" else (m, k, k), dtype=np.float32)
    ao = np.empty(m, dtype=np.float32)
    quadrature = rotation_quadrature(bands)
    lambert = lambert_coefficients(bands, torch.float64).numpy()
    # positions, rotations and normals of each chunk; then what every chunk shares
    per_chunk = [(pos_np[c], r, nrm_np[c]) for c, r in zip(chunks, rotations)]
    shared = (offset_used, local_np, basis_np, MAX_RAYS_PER_BLOCK, bands, kind, num_rays, quadrature, lambert)
    try:
        if pool is not None and chunks:
            key = uuid.uuid4().hex
            futures = [pool.submit(key, verts_np, faces_np, bool(robust), *args,
                                   *shared) for args in per_chunk]
            results = (f.result() for f in futures)
        else:
            scene = trace.build_scene(verts_np, faces_np, bool(robust))
            results = (trace.bake_chunk(scene, *args, *shared, timing) for args in per_chunk)
        row = 0
        with tqdm(total=m, desc=f"bake {kind} ({num_rays} rays)", unit="vtx", disable=not progress,
                  leave=False, dynamic_ncols=True) as bar, trace.single_threaded_blas():
            for c, (t, a) in zip(chunks, results):
                transfer[row:row + c.size] = t
                ao[row:row + c.size] = a
                row += c.size
                bar.update(c.size)
    finally:
        if own_pool is not None:
            own_pool.close()

    if timing is not None:
        timing["total"] = timing.get("total", 0.0) + time.perf_counter() - t_start
    if faces_np.shape[0] == 0 and m:
        warnings.warn("bake_transfer: the mesh has no triangles; every vertex is unoccluded", stacklevel=2)
    dev = vertices.device  # computed on the CPU, returned where the input lives
    return BakeResult(
        transfer=torch.from_numpy(transfer).to(dev),
        ao=torch.from_numpy(ao).to(dev) if return_ao else None,
        vertex_index=index.to(dev),
        normals=torch.from_numpy(nrm_np[index_np]).to(device=dev, dtype=torch.float32),
        settings=settings,
        num_rays_traced=m * num_rays,
        seconds=time.perf_counter() - t_start,
    )
