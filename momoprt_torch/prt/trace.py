"""The worker side of the bake: embree occlusion queries, the local-frame SH accumulation and the
conversion to transfer (numpy only: every step runs the same in this process and in worker processes).

Only numpy and embreex are imported here (no torch), so that spawned worker processes start quickly.
Everything is vectorised over (vertices x rays) blocks whose size is bounded by ``max_rays``.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import threading
import time
from functools import cache

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

__all__ = [
    "bake_chunk", "build_scene", "chunk_rays", "finish_chunk", "occluded", "ping", "sh_basis_np",
    "sh_rotations_np", "trace_chunk", "watch_parent", "worker_bake_chunk",
]

# Bytes of working memory per ray in trace_chunk: origins + directions (float32 x 3 each), the embree
# result (int32), the occlusion mask as float64 for the accumulation, plus temporaries.
BYTES_PER_RAY = 64


def build_scene(vertices: np.ndarray, faces: np.ndarray, robust: bool = True):
    """An embree scene of one triangle mesh (float32 vertices ``(V, 3)``, int32 faces ``(F, 3)``).

    ``robust=True`` asks embree for watertight traversal, so rays through shared edges cannot slip
    between two triangles.
    """
    scene = rtcore_scene.EmbreeScene(robust=robust)
    verts = np.ascontiguousarray(vertices, dtype=np.float32)
    tris = np.ascontiguousarray(faces, dtype=np.int32)
    if tris.shape[0]:
        TriangleMesh(scene, verts, tris)
    return scene


def occluded(scene, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Embree's any-hit ``occluded`` query: bool ``(n,)``, True where the ray hits any triangle.

    Rays start exactly at ``origins`` (embreex fixes ``tnear = 0``; the caller offsets the origins).
    """
    if origins.shape[0] == 0 or scene is None:
        return np.zeros(origins.shape[0], dtype=bool)
    res = scene.run(origins, directions, query="OCCLUDED")
    return res != -1


def chunk_rays(num_rays: int, max_rays: int) -> list[tuple[int, int]]:
    """Split the ``num_rays`` lattice into consecutive blocks of at most ``max_rays`` rays."""
    step = max(1, min(num_rays, max_rays))
    return [(s, min(s + step, num_rays)) for s in range(0, num_rays, step)]


def trace_chunk(
    scene,
    positions: np.ndarray,
    rotations: np.ndarray,
    offset: float,
    local_dirs: np.ndarray,
    basis: np.ndarray,
    max_rays: int,
    timing: dict | None = None,
) -> np.ndarray:
    """Trace the lattice of every vertex of a chunk and accumulate ``sum_s occluded_s * basis_s``.

    Args:
        scene: from :func:`build_scene`.
        positions: ``(C, 3)`` float64 vertex positions.
        rotations: ``(C, 3, 3)`` float64 local-to-world rotations (third column = normal).
        offset: distance the ray origins are moved along the normal.
        local_dirs: ``(N, 3)`` local-frame lattice.
        basis: ``(N, P)`` float64 functions of the local direction to accumulate over occluded rays.
        max_rays: bound on rays traced at once (memory).
        timing: if given, ``timing["trace"]`` accumulates the seconds spent inside embree.

    Returns:
        ``(C, P)`` float64 sums over the occluded rays of each vertex.
    """
    c = positions.shape[0]
    n = local_dirs.shape[0]
    out = np.zeros((c, basis.shape[1]), dtype=np.float64)
    if c == 0:
        return out
    rot_t = np.ascontiguousarray(rotations.astype(np.float32).transpose(0, 2, 1))
    origins = (positions + offset * rotations[:, :, 2]).astype(np.float32)
    local = np.ascontiguousarray(local_dirs, dtype=np.float32)
    verts_per_block = max(1, max_rays // n)
    for v0 in range(0, c, verts_per_block):
        v1 = min(c, v0 + verts_per_block)
        for s0, s1 in chunk_rays(n, max_rays):
            # world direction = R @ local for every (vertex, ray): (c, s, 3). A batched (s, 3) @ (3, 3)
            # product: bit-identical whatever the BLAS thread count (checked in the tests).
            dirs = np.matmul(local[None, s0:s1], rot_t[v0:v1]).reshape(-1, 3)
            orig = np.repeat(origins[v0:v1], s1 - s0, axis=0)
            t0 = time.perf_counter()
            occ = occluded(scene, orig, dirs)
            if timing is not None:
                timing["trace"] = timing.get("trace", 0.0) + time.perf_counter() - t0
            occ = occ.reshape(v1 - v0, s1 - s0)
            # Unoccluded vertices add nothing: skip them (on a face most vertices see the whole
            # hemisphere). basis is fixed point (see bake._fixed_point), so this float64 product is exact
            # and independent of the summation order.
            rows = np.flatnonzero(occ.any(axis=1))
            if rows.size:
                out[v0 + rows] += occ[rows].astype(np.float64) @ basis[s0:s1]
    return out


# ---------------------------------------------------------------- BLAS threads
_OPENBLAS_SYMBOLS = (
    ("openblas_get_num_threads", "openblas_set_num_threads"),
    ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
)


@cache
def _openblas_controls() -> tuple:
    """(get, set) thread-count functions of every OpenBLAS loaded in this process (Linux; else none)."""
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line}
    except OSError:
        return ()
    controls = []
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, put in _OPENBLAS_SYMBOLS:
            if hasattr(lib, get) and hasattr(lib, put):
                controls.append((getattr(lib, get), getattr(lib, put)))
                break
    return tuple(controls)


@contextlib.contextmanager
def single_threaded_blas():
    """Run numpy's OpenBLAS single-threaded inside the block (restored afterwards).

    The bake's matrix products are small and interleaved with embree calls; multi-threaded OpenBLAS
    then spins helper threads that steal a core from the ray casting (measured: 20-35 % slower bakes on
    a busy 2-core machine). Results do not change: the products are exact (fixed-point basis).
    """
    restore = []
    for get, put in _openblas_controls():
        n = int(get())
        if n != 1:
            put(1)
            restore.append((put, n))
    try:
        yield
    finally:
        for put, n in restore:
            put(n)


# ---------------------------------------------------------------- process-pool entry points
_SCENES: dict[str, object] = {}


def worker_bake_chunk(key: str, vertices, faces, robust, *chunk_args):
    """Entry point in a worker process: build (once per mesh ``key``) the scene, bake one chunk
    (``chunk_args`` as in :func:`bake_chunk` after the scene)."""
    scene = _SCENES.get(key)
    if scene is None:
        _SCENES.clear()  # one mesh at a time: bounded memory
        scene = build_scene(vertices, faces, robust)
        _SCENES[key] = scene
    return bake_chunk(scene, *chunk_args)


def ping(_: int) -> int:
    """No-op task used to start the worker processes eagerly."""
    return os.getpid()


def _exit_when_orphaned(parent_pid: int, interval: float) -> None:
    while os.getppid() == parent_pid:
        time.sleep(interval)
    os._exit(1)


def watch_parent(parent_pid: int, interval: float = 0.2) -> None:
    """Worker initializer: exit when the parent process is gone (even SIGKILLed, which runs no cleanup).

    A worker blocked on the task queue never sees EOF (it holds a write end of that pipe itself), so it
    would live on as an orphan; a daemon thread polls the parent id instead (portable, and unlike
    ``PR_SET_PDEATHSIG`` not tied to the thread that started the pool).
    """
    if os.getppid() != parent_pid:
        os._exit(1)
    threading.Thread(target=_exit_when_orphaned, args=(parent_pid, interval), name="bake-parent-watch",
                     daemon=True).start()


# ---------------------------------------------------------------- SH bookkeeping (numpy, torch-free)
@cache
def _sh_norm(l: int, m: int) -> float:
    """Real-SH normalisation with the sqrt(2) of m != 0 folded in (as in momoprt_torch.sh)."""
    am = abs(m)
    k = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - am) / math.factorial(l + am))
    return k * (math.sqrt(2.0) if m != 0 else 1.0)


def sh_basis_np(directions: np.ndarray, bands: int) -> np.ndarray:
    """:func:`momoprt_torch.sh.sh_basis` in float64 numpy (same recurrence, same ``k = l(l+1)+m`` order).

    The bake's bookkeeping runs in numpy: single-threaded per process (the processes are the
    parallelism, and tiny multi-threaded torch kernels stall on a busy machine), available in the
    torch-free worker processes and reproducible bit for bit. Checked against the shared torch
    implementation in the tests.
    """
    x, y, z = directions[..., 0], directions[..., 1], directions[..., 2]
    out = np.empty((*directions.shape[:-1], bands * bands), dtype=np.float64)
    re, im = np.ones_like(x), np.zeros_like(x)
    q_mm = np.ones_like(z)
    for m in range(bands):
        if m > 0:
            re, im = re * x - im * y, re * y + im * x
            q_mm = q_mm * (2 * m - 1)
        q_prev2, q_prev = None, q_mm
        for l in range(m, bands):
            if l == m:
                q = q_mm
            elif l == m + 1:
                q = z * (2 * m + 1) * q_mm
            else:
                q = ((2 * l - 1) * z * q_prev - (l + m - 1) * q_prev2) / (l - m)
            if l > m:
                q_prev2, q_prev = q_prev, q
            if m == 0:
                out[..., l * (l + 1)] = _sh_norm(l, 0) * q
            else:
                nq = _sh_norm(l, m) * q
                out[..., l * (l + 1) + m] = nq * re
                out[..., l * (l + 1) - m] = nq * im
    return out


def sh_rotations_np(rotations: np.ndarray, bands: int, nodes: np.ndarray,
                    weighted_basis: np.ndarray) -> np.ndarray:
    """SH rotation matrices ``M = int Y(R w) Y(w)^T dw`` (so ``Y(R w) = M Y(w)``) by an exact product rule
    (``nodes`` ``(S, 3)``, ``weighted_basis`` ``(S, K)``): ``(C, 3, 3) -> (C, K, K)``, einsum only."""
    rq = np.einsum("cij,qj->cqi", rotations, nodes)
    return np.einsum("cqk,qj->ckj", sh_basis_np(rq, bands), weighted_basis)


def finish_chunk(p: np.ndarray, rotations: np.ndarray, normals: np.ndarray, bands: int, kind: str,
                 num_rays: int, quadrature: tuple[np.ndarray, np.ndarray],
                 lambert: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Turn the occluded-ray sums ``p`` of a chunk into float32 transfer and AO (see ``bake.py``).

    Rows without any occluded ray are the closed-form local model (no rotation needed).
    """
    k = bands * bands
    hit = np.flatnonzero(np.any(p != 0, axis=1))
    if kind == "vector":
        t = sh_basis_np(normals, bands) * lambert
        if hit.size:
            m = sh_rotations_np(rotations[hit], bands, *quadrature)
            t[hit] -= np.einsum("cjk,ck->cj", m, p[hit, :k] * (math.pi / num_rays))
        ao = 1.0 - p[:, k] / num_rays
    else:
        t = np.repeat(np.eye(k)[None], p.shape[0], axis=0)
        if hit.size:
            iu = np.triu_indices(k)
            m = sh_rotations_np(rotations[hit], bands, *quadrature)
            q = np.zeros((hit.size, k, k))
            q[:, iu[0], iu[1]] = p[hit, :-1]
            q[:, iu[1], iu[0]] = p[hit, :-1]
            mq = np.einsum("cij,cjk->cik", m, q)
            t[hit] -= (2.0 * math.pi / num_rays) * np.einsum("cik,clk->cil", mq, m)
        ao = 1.0 - 2.0 * p[:, -1] / num_rays
    return t.astype(np.float32), ao.astype(np.float32)


def bake_chunk(scene, positions, rotations, normals, offset, local_dirs, basis, max_rays, bands, kind,
               num_rays, quadrature, lambert, timing: dict | None = None):
    """Trace and finish one chunk: ``(transfer (C, K) or (C, K, K) float32, ao (C,) float32)``; ``timing``
    as in :func:`trace_chunk`."""
    p = trace_chunk(scene, positions, rotations, offset, local_dirs, basis, max_rays, timing)
    return finish_chunk(p, rotations, normals, bands, kind, num_rays, quadrature, lambert)
