"""The MoMo-PRT training set: shapes in the model's parameter space, each baked with embree, in shards.

Samples (Schneider et al. 2017, Sec. 2.2), in this order, deterministic for a seed:

1. the corners of the hypercube spanned by the first ``k_shape`` shape and ``k_expression`` expression
   components at ``+/- corner_sigma`` standard deviations (``k = 3`` gives ``2**6 = 64`` corners). For
   blendshape expression models (``model.expression_range`` set, e.g. ICT-FaceKit's weights in [0, 1]) the
   expression corners are the two ends of the range (``expression_corners``, default ``(lo, hi)``)
   instead of ``+/- 2 sigma``;
2. random shapes up to ``n`` in total over the first ``random_shape`` / ``random_expression``
   components: Gaussian (``N(0, gaussian_sigma^2)``; blendshapes ``|N(0, (gaussian_sigma / 2)^2)|``
   clipped to the range, like :meth:`MorphableModel.sample`) or, with probability ``uniform_fraction``,
   uniform inside the cube (``U(-corner_sigma, corner_sigma)``; blendshapes uniform in the range); or,
   with probability ``faces_fraction``, a face as it occurs over *every* component
   (:func:`momoprt_torch.morphable.faces_as_they_occur`, at a distance uniform in ``faces_sigma``).
   Sample ``i`` draws from a generator seeded by ``(seed, i)`` only.

Shard format (the contract :class:`TrainingSet` and the regression rely on): the folder holds
``manifest.json`` and ``shard_{i:05d}.safetensors``, shard ``i`` holding samples
``[i * shard_size, min((i + 1) * shard_size, n))``, with tensors

* ``shape`` ``(N, Ks)`` float32, ``expression`` ``(N, Ke)`` float32 (full-length coefficient vectors),
* ``transfer`` ``(N, V, D)`` float32, ``D = K`` (vector) or ``K * K`` (matrix, row-major ``j, k``),
* ``ao`` ``(N, V)`` float32, ``index`` ``(N,)`` int64 (sample indices in the set),
* ``vertex_index`` ``(V,)`` int64 (the baked vertices of the model; ``V`` = their number),
* ``sample_type`` ``(N,)`` int64 (0 corner, 1 Gaussian, 2 uniform, 3 face as it occurs; informative),

and string metadata ``settings`` (JSON, identical for every shard of a set), ``shard`` (the index),
``versions`` (JSON: package versions, informative), ``checksum`` (sha256 of the tensors) and ``format``.

Crash safety: a shard is written to a temporary file in the same folder, flushed to disk and renamed
into place (``os.replace``, atomic), so a shard file is either complete or absent. On restart finished
shards are verified (header, settings, shapes, checksum) and skipped; a corrupt one is rebaked with a
warning; a shard or manifest with other settings (or another model) is refused with the differing keys.
"""

from __future__ import annotations

import glob
import hashlib
import itertools
import json
import logging
import math
import os
import platform
import uuid
import warnings
import weakref
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import embreex
import numpy as np
import safetensors
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from tqdm.auto import tqdm

from .. import __version__
from ..checks import check_number, tensor_checksum, vertex_mask_indices
from ..morphable import faces_as_they_occur
from ..morphable.faces import FACES_VERSION
from .bake import (
    DEFAULT_NUM_RAYS,
    DEFAULT_OFFSET_SCALE,
    ESTIMATOR,
    MAX_RAYS_PER_BLOCK,
    BakePool,
    bake_transfer,
    resolve_workers,
)
from .sampling import KINDS, hash_uniform, sample_seed

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "SAMPLE_CORNER",
    "SAMPLE_FACE",
    "SAMPLE_GAUSSIAN",
    "SAMPLE_UNIFORM",
    "TrainingSet",
    "TrainingSetError",
    "bake_training_set",
    "cached_training_set",
    "model_vertices",
    "settings_hash",
    "shard_name",
    "training_coefficients",
    "training_set_dir",
    "training_set_settings",
]

logger = logging.getLogger(__name__)

FORMAT = "momoprt-prt-training-set"
FORMAT_VERSION = 1
SAMPLE_CORNER, SAMPLE_GAUSSIAN, SAMPLE_UNIFORM, SAMPLE_FACE = 0, 1, 2, 3
MANIFEST = "manifest.json"
_umask = os.umask(0o022)
os.umask(_umask)
_FILE_MODE = 0o666 & ~_umask  # what open() would give: safetensors creates its files 0600
_TENSORS = ("shape", "expression", "transfer", "ao", "index", "vertex_index", "sample_type")
_EFFECTIVE_IDS = {"effective_ids": True} if os.access in os.supports_effective_ids else {}


class TrainingSetError(RuntimeError):
    """A training set on disk is inconsistent: other settings, another model, missing or corrupt shards."""


def shard_name(i: int) -> str:
    return f"shard_{i:05d}.safetensors"


# ---------------------------------------------------------------------------------------------- samples
def _expression_corner_values(model, corner_sigma: float, expression_corners) -> tuple[float, float]:
    if expression_corners is not None:
        lo, hi = (float(x) for x in expression_corners)
        return lo, hi
    if model.expression_range is not None:
        lo, hi = model.expression_range
        return float(lo), float(hi)
    return -corner_sigma, corner_sigma


def _faces_sigma(faces_sigma) -> tuple[float, float]:
    lo, hi = (float(faces_sigma), float(faces_sigma)) if np.ndim(faces_sigma) == 0 else (
        float(x) for x in faces_sigma)
    if not 0.0 <= lo <= hi:
        raise ValueError("faces_sigma: expected a distance or a range (lo, hi) with 0 <= lo <= hi, got "
                         f"{faces_sigma!r}")
    return lo, hi


def _sample_plan(model, n, k_shape, k_expression, corner_sigma, expression_corners, random_shape,
                 random_expression, faces_fraction=0.0, faces_sigma=(0.0, 2.0)) -> dict:
    ks = min(k_shape, model.num_shape)
    ke = min(k_expression, model.num_expression)
    plan = {
        "n": n, "k_shape": ks, "k_expression": ke, "num_corners": 2 ** (ks + ke),
        "corner_sigma": corner_sigma,
        "expression_corners": list(_expression_corner_values(model, corner_sigma, expression_corners)),
        "random_shape": min(model.num_shape, ks if random_shape is None else random_shape),
        "random_expression": min(model.num_expression,
                                 ke if random_expression is None else random_expression),
    }
    if not 0.0 <= float(faces_fraction) <= 1.0:
        raise ValueError(f"faces_fraction: expected a probability in [0, 1], got {faces_fraction}")
    if faces_fraction:  # only then in the settings, so that sets without faces keep their cache keys

        plan.update(faces_fraction=float(faces_fraction), faces_sigma=list(_faces_sigma(faces_sigma)),
                    faces_version=FACES_VERSION)
    return plan


def training_coefficients(
    model,
    n: int = 600,
    k: int = 3,
    seed: int = 0,
    *,
    indices: Sequence[int] | None = None,
    k_shape: int | None = None,
    k_expression: int | None = None,
    corner_sigma: float = 2.0,
    expression_corners: Sequence[float] | None = None,
    random_shape: int | None = 10,
    random_expression: int | None = 10,
    gaussian_sigma: float = 1.0,
    uniform_fraction: float = 0.5,
    active_expressions: int | None = None,
    faces_fraction: float = 0.0,
    faces_sigma: float | Sequence[float] = (0.0, 2.0),
) -> dict[str, torch.Tensor]:
    """Coefficients of the training shapes (see the module docstring for the design).

    Args:
        model: a :class:`~momoprt_torch.MorphableModel`.
        n: number of samples in the set (the first ``min(n, corners)`` are hypercube corners).
        k: components per part on the hypercube (``k_shape``/``k_expression`` override it).
        seed: the set's seed.
        indices: compute only these sample indices (default ``range(n)``); a sample's value never depends
            on which others are computed.
        corner_sigma: half edge of the cube in standard deviations (the paper's 2).
        expression_corners: the two corner values of blendshape expressions (default: the model's range).
        random_shape, random_expression: components varied by the random samples (``None``: ``k``).
        gaussian_sigma: std of the Gaussian samples.
        uniform_fraction: probability that a random sample is uniform in the cube instead of Gaussian.
        active_expressions: a random sample moves only this many expression components, chosen at random
            among the first ``random_expression`` (``None``: all of them). Blendshape faces use a few at a
            time (a smile, an open jaw); all 57 of ICT's at once is no face at all.
        faces_fraction: probability that a random sample is instead a face as it occurs
            (:func:`momoprt_torch.morphable.faces_as_they_occur`: every component varies, 1-4 active
            blendshapes), at a distance drawn uniformly from ``faces_sigma``.
        faces_sigma: the distance (``sigma``) of those faces: a number or a range ``(lo, hi)``.

    Returns:
        ``{"shape": (N, Ks), "expression": (N, Ke), "index": (N,), "sample_type": (N,)}``, float32/int64,
        full-length coefficient vectors (``Ks = model.num_shape``, ``Ke = model.num_expression``).

    Example:
        >>> from momoprt_torch import load_model
        >>> c = training_coefficients(load_model("synthetic", resolution=16), n=70, k=3)
        >>> c["shape"].shape[0], int((c["sample_type"] == 0).sum())
        (70, 64)
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n: expected a positive number of samples, got {n!r}")
    if not 0.0 <= uniform_fraction <= 1.0:
        raise ValueError(f"uniform_fraction: expected a probability in [0, 1], got {uniform_fraction}")
    if active_expressions is not None and (not isinstance(active_expressions, int) or active_expressions < 0):
        raise ValueError(f"active_expressions: expected a count >= 0 or None, got {active_expressions!r}")
    plan = _sample_plan(model, n, k if k_shape is None else k_shape,
                        k if k_expression is None else k_expression,
                        corner_sigma, expression_corners, random_shape, random_expression, faces_fraction,
                        faces_sigma)
    idx = list(range(n)) if indices is None else [int(i) for i in indices]
    if any(i < 0 or i >= n for i in idx):
        raise ValueError(f"indices: expected sample indices in [0, {n})")
    ks_all, ke_all = model.num_shape, model.num_expression
    ks, ke, nc = plan["k_shape"], plan["k_expression"], plan["num_corners"]
    lo, hi = plan["expression_corners"]
    blend = model.expression_range
    shape = torch.zeros(len(idx), ks_all, dtype=torch.float64)
    expr = torch.zeros(len(idx), ke_all, dtype=torch.float64)
    kinds = torch.zeros(len(idx), dtype=torch.int64)
    rs, re_ = plan["random_shape"], plan["random_expression"]
    for row, i in enumerate(idx):  # one row per training sample (hundreds), not per vertex
        if i < nc:
            bits = [(i >> b) & 1 for b in range(ks + ke)]
            shape[row, :ks] = torch.tensor([corner_sigma if b else -corner_sigma for b in bits[:ks]],
                                           dtype=torch.float64)
            expr[row, :ke] = torch.tensor([hi if b else lo for b in bits[ks:]], dtype=torch.float64)
            kinds[row] = SAMPLE_CORNER
            continue
        if faces_fraction and hash_uniform(seed, np.array([i]), stream=11)[0] < faces_fraction:
            kinds[row] = SAMPLE_FACE
            shape[row], expr[row] = _face_sample(model, seed, i, plan["faces_sigma"])
            continue
        gen = torch.Generator().manual_seed(sample_seed(seed, i))
        uniform = bool(hash_uniform(seed, np.array([i]), stream=7)[0] < uniform_fraction)
        if uniform:
            kinds[row] = SAMPLE_UNIFORM
            shape[row, :rs] = (torch.rand(rs, generator=gen, dtype=torch.float64) * 2 - 1) * corner_sigma
            u = torch.rand(re_, generator=gen, dtype=torch.float64)
            if blend is not None:
                expr[row, :re_] = blend[0] + u * (blend[1] - blend[0])
            else:
                expr[row, :re_] = (u * 2 - 1) * corner_sigma
        else:
            kinds[row] = SAMPLE_GAUSSIAN
            shape[row, :rs] = torch.randn(rs, generator=gen, dtype=torch.float64) * gaussian_sigma
            g = torch.randn(re_, generator=gen, dtype=torch.float64) * gaussian_sigma
            expr[row, :re_] = (g.abs() * 0.5).clamp(blend[0], blend[1]) if blend is not None else g
        if active_expressions is not None and active_expressions < re_:
            keep = torch.randperm(re_, generator=gen)[:active_expressions]
            sparse = torch.zeros(ke_all, dtype=torch.float64)
            sparse[keep] = expr[row, keep]
            expr[row] = sparse
    return {"shape": shape.float(), "expression": expr.float(), "index": torch.tensor(idx, dtype=torch.int64),
            "sample_type": kinds}


def _face_sample(model, seed: int, i: int, faces_sigma: Sequence[float]) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``i`` as a face as it occurs, its distance uniform in ``faces_sigma``: ``(Ks,)``, ``(Ke,)``."""
    lo, hi = faces_sigma
    sigma = lo + (hi - lo) * float(hash_uniform(seed, np.array([i]), stream=13)[0])
    face = faces_as_they_occur(model, sigma=sigma, seed=seed, indices=[i])
    return face["shape"][0].double().cpu(), face["expression"][0].double().cpu()


_FLOAT64_BASES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> float64 numpy bases


def model_vertices(model, shape: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
    """Vertices ``(V, 3)`` float64 of one sample, ``mean + S c_s + E c_e``, reproducible bit for bit.

    Equal to ``model(shape, expression)`` up to rounding; computed with numpy einsum (no BLAS, whose
    results depend on the thread count) so that a sample bakes to the same bits in any process.
    """
    key = (model.mean.data_ptr(), model.shape_basis.data_ptr(), model.expression_basis.data_ptr())
    cache = _FLOAT64_BASES.get(model)
    if cache is None or cache[0] != key:
        cache = (key, model.mean.detach().cpu().double().numpy(),
                 model.shape_basis.detach().cpu().double().numpy(),
                 model.expression_basis.detach().cpu().double().numpy())
        _FLOAT64_BASES[model] = cache
    _, mean, sb, eb = cache
    s = shape.detach().cpu().double().numpy()
    e = expression.detach().cpu().double().numpy()
    v = mean + np.einsum("vdk,k->vd", sb[:, :, : s.size], s) + np.einsum("vdk,k->vd", eb[:, :, : e.size], e)
    return torch.from_numpy(v)


# ---------------------------------------------------------------------------------------------- settings
def _vertex_index(model, vertex_mask) -> torch.Tensor:
    return vertex_mask_indices(vertex_mask, model.num_vertices)


def training_set_settings(
    model,
    *,
    bands: int = 3,
    kind: str = "matrix",
    num_rays: int = DEFAULT_NUM_RAYS,
    n: int = 600,
    k: int = 3,
    seed: int = 0,
    shard_size: int = 8,
    vertex_mask=None,
    k_shape: int | None = None,
    k_expression: int | None = None,
    corner_sigma: float = 2.0,
    expression_corners: Sequence[float] | None = None,
    random_shape: int | None = 10,
    random_expression: int | None = 10,
    gaussian_sigma: float = 1.0,
    uniform_fraction: float = 0.5,
    active_expressions: int | None = None,
    faces_fraction: float = 0.0,
    faces_sigma: float | Sequence[float] = (0.0, 2.0),
    offset_scale: float = DEFAULT_OFFSET_SCALE,
    robust: bool = True,
    chunk_size: int | None = None,
) -> dict:
    """The settings dictionary of a training set (stored in every shard and in the manifest).

    Everything that changes the baked numbers is in it (and nothing that does not, such as the number of
    processes or jobs), so equal settings mean interchangeable shards.
    """
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    n = check_number(n, "n", minimum=1, integer=True)  # dataset.n < 0 planned a set of no shard
    k = check_number(k, "k", minimum=0, integer=True)
    if not isinstance(shard_size, int) or shard_size < 1:
        raise ValueError(f"shard_size: expected a positive int, got {shard_size!r}")
    if not isinstance(num_rays, int) or num_rays < 1:
        raise ValueError(f"num_rays: expected a positive int, got {num_rays!r}")
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
    if chunk_size is None:
        chunk_size = max(1, MAX_RAYS_PER_BLOCK // num_rays)
    index = _vertex_index(model, vertex_mask)
    plan = _sample_plan(model, n, k if k_shape is None else k_shape,
                        k if k_expression is None else k_expression,
                        corner_sigma, expression_corners, random_shape, random_expression, faces_fraction,
                        faces_sigma)
    plan.update({"seed": seed, "gaussian_sigma": float(gaussian_sigma),
                 "uniform_fraction": float(uniform_fraction), "corner_sigma": float(corner_sigma)})
    if active_expressions is not None:  # only when set, so that existing sets keep their settings hash
        plan["active_expressions"] = int(active_expressions)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": {"name": model.name, "hash": model.model_hash(), "num_vertices": model.num_vertices,
                  "num_faces": model.num_faces, "num_shape": model.num_shape,
                  "num_expression": model.num_expression},
        "bake": {"bands": int(bands), "kind": kind, "num_rays": int(num_rays),
                 "offset_scale": float(offset_scale),
                 "robust": bool(robust), "chunk_size": int(chunk_size), "estimator": ESTIMATOR,
                 "lower_hemisphere": "visible" if kind == "matrix" else "n/a"},
        "samples": plan,
        "vertices": {"count": int(index.numel()),
                     "index_sha256": hashlib.sha256(index.numpy().astype("<i8").tobytes()).hexdigest()},
        "shard_size": int(shard_size),
        "num_shards": math.ceil(n / shard_size),
    }


def _canonical(settings: dict) -> str:
    return json.dumps(settings, sort_keys=True, separators=(",", ":"))


def settings_hash(settings: dict) -> str:
    """Short hash (12 hex chars) of a settings dictionary."""
    return hashlib.sha256(_canonical(settings).encode()).hexdigest()[:12]


def training_set_dir(cache_dir: str | os.PathLike, model, settings: dict | None = None) -> Path:
    """Cache folder of a training set: ``cache_dir / "<model name>-<model hash>-<settings hash>"``.

    Args:
        cache_dir: the cache root (``cfg.paths.cache_dir``).
        model: the model.
        settings: a full settings dict (from :func:`training_set_settings`) or the keyword arguments of
            :func:`bake_training_set` (``bands``, ``kind``, ``num_rays``, ``n``, ``k``, ...); default all
            defaults.
    """
    settings = dict(settings or {})
    if settings.get("format") != FORMAT:
        settings = training_set_settings(model, **settings)
    name = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in str(model.name))
    return Path(cache_dir) / f"{name}-{model.model_hash()}-{settings_hash(settings)}"


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for key, val in d.items():
        if isinstance(val, dict):
            out.update(_flatten(val, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = val
    return out


def _differences(a: dict, b: dict) -> list[str]:
    fa, fb = _flatten(a), _flatten(b)
    return [f"{key}: {fa.get(key, '<missing>')!r} != {fb.get(key, '<missing>')!r}"
            for key in sorted(set(fa) | set(fb)) if fa.get(key, "<missing>") != fb.get(key, "<missing>")]


def _versions() -> dict:
    return {"momoprt_torch": __version__, "torch": torch.__version__, "numpy": np.__version__,
            "embreex": getattr(embreex, "__version__", "unknown"), "safetensors": safetensors.__version__,
            "python": platform.python_version()}


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp.{os.getpid()}.{uuid.uuid4().hex[:8]}")


def _writer_alive(tmp: str) -> bool:
    """Whether the process that named temporary file ``tmp`` (:func:`_temporary`) still runs on this host:
    another process baking into the same folder (a shared cache), whose file is not stale."""
    try:
        pid = int(Path(tmp).name.split(".tmp.", 1)[1].split(".", 1)[0])
    except (IndexError, ValueError):
        return False
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except PermissionError:  # another user's live process
        return True
    except (OSError, OverflowError):  # ProcessLookupError: it is gone
        return False
    return True


def _remove_quietly(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = _temporary(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        _remove_quietly(tmp)  # a full disk must not leave a 0-byte temporary behind
        raise
    _fsync_dir(path.parent)


def _write_shard(path: Path, tensors: dict[str, torch.Tensor], settings: dict, shard: int,
                 callback: Callable | None) -> None:
    meta = {"format": FORMAT, "settings": _canonical(settings), "shard": str(shard),
            "versions": json.dumps(_versions(), sort_keys=True), "checksum": tensor_checksum(tensors)}
    tmp = _temporary(path)
    try:
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp), metadata=meta)
        os.chmod(tmp, _FILE_MODE)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
    except BaseException:
        _remove_quietly(tmp)  # a failed write (a full disk) leaves no partial temporary
        raise
    if callback is not None:
        callback("shard_tmp_written", shard=shard, path=str(tmp))
    os.replace(tmp, path)
    _fsync_dir(path.parent)


# ---------------------------------------------------------------------------------------------- reader
class TrainingSet:
    """Read a baked training set (one shard in memory at a time).

    Args:
        path: the set's folder (with ``manifest.json``).

    Attributes:
        path, settings (dict), num_samples, num_shards, shard_paths (all planned shards, in order),
        num_vertices (baked vertices ``V``), kind, bands.

    Example:
        >>> ts = TrainingSet("outputs/cache/synthetic-...")  # doctest: +SKIP
        >>> ts.check_model(model)  # doctest: +SKIP
        >>> for shard in ts.iter_shards():  # doctest: +SKIP
        ...     x, y = shard["shape"], shard["transfer"]  # (N, Ks), (N, V, D)
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        manifest = self.path / MANIFEST
        if not manifest.exists():
            raise TrainingSetError(f"{self.path}: not a training set (no {MANIFEST}); bake one with "
                                   "momoprt_torch.prt.bake_training_set or scripts/bake.py")
        try:
            self.manifest = json.loads(manifest.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise TrainingSetError(f"{manifest}: unreadable manifest ({err})") from err
        if self.manifest.get("format") != FORMAT:
            raise TrainingSetError(f"{manifest}: expected format {FORMAT!r}, got "
                                   f"{self.manifest.get('format')!r}")
        self.settings: dict = self.manifest["settings"]
        self.num_samples: int = int(self.settings["samples"]["n"])
        self.num_shards: int = int(self.settings["num_shards"])
        self.shard_size: int = int(self.settings["shard_size"])
        self.shard_paths: list[Path] = [self.path / shard_name(i) for i in range(self.num_shards)]
        self.num_vertices: int = int(self.settings["vertices"]["count"])
        self.kind: str = self.settings["bake"]["kind"]
        self.bands: int = int(self.settings["bake"]["bands"])

    def __len__(self) -> int:
        return self.num_samples

    def __repr__(self) -> str:
        return (f"TrainingSet({str(self.path)!r}, samples={self.num_samples}, shards={self.num_shards}, "
                f"vertices={self.num_vertices}, kind={self.kind!r}, bands={self.bands}, "
                f"complete={self.complete})")

    @property
    def model_hash(self) -> str:
        return self.settings["model"]["hash"]

    @property
    def coeff_dim(self) -> int:
        """``D``: ``K`` (vector) or ``K * K`` (matrix)."""
        k = self.bands * self.bands
        return k if self.kind == "vector" else k * k

    def shard_range(self, i: int) -> range:
        """Sample indices held by shard ``i``."""
        return range(i * self.shard_size, min((i + 1) * self.shard_size, self.num_samples))

    def missing_shards(self) -> list[int]:
        return [i for i, p in enumerate(self.shard_paths) if not p.exists()]

    @property
    def complete(self) -> bool:
        return not self.missing_shards()

    @property
    def vertex_index(self) -> torch.Tensor:
        """``(V,)`` int64: model vertex of each baked vertex (read from the first present shard)."""
        for i, p in enumerate(self.shard_paths):
            if p.exists():
                with safe_open(str(p), "pt") as f:
                    return f.get_tensor("vertex_index").clone()
        raise TrainingSetError(f"{self.path}: no shard baked yet")

    def check_model(self, model) -> None:
        """Raise :class:`TrainingSetError` unless ``model`` is the model this set was baked from."""
        got = model.model_hash()
        if got != self.model_hash:
            raise TrainingSetError(
                f"{self.path}: baked from model {self.settings['model']['name']!r} with hash "
                f"{self.model_hash}, "
                f"but the given model {getattr(model, 'name', '?')!r} has hash {got}; re-bake the "
                "training set "
                "for this model (scripts/bake.py) or load the model it was baked from")
        if model.num_vertices != self.settings["model"]["num_vertices"]:
            raise TrainingSetError(f"{self.path}: baked for {self.settings['model']['num_vertices']} "
                                   "vertices, "
                                   f"model has {model.num_vertices}")

    def read_header(self, i: int) -> dict:
        """Metadata of shard ``i`` (raises :class:`TrainingSetError` if absent or unreadable)."""
        return _read_header(self.shard_paths[i])

    def load_shard(self, i: int, verify: bool = True) -> dict[str, torch.Tensor]:
        """All tensors of shard ``i`` (see the module docstring); checks settings, shapes and, with
        ``verify``, the checksum."""
        if not 0 <= i < self.num_shards:
            raise IndexError(f"shard {i} out of range [0, {self.num_shards})")
        path = self.shard_paths[i]
        if not path.exists():
            raise TrainingSetError(f"{path}: shard {i} of {self.num_shards} has not been baked "
                                   f"(missing: {_ranges(self.missing_shards())}); run the bake again "
                                   "to finish it")
        tensors, meta = _load(path)
        problem = _validate(tensors, meta, self.settings, i, verify)
        if problem:
            raise TrainingSetError(f"{path}: {problem}")
        return tensors

    def iter_shards(self, verify: bool = True,
                    allow_incomplete: bool = False) -> Iterator[dict[str, torch.Tensor]]:
        """Yield the shards one at a time, in order (never all in memory). Raises if shards are missing
        unless ``allow_incomplete`` (then missing ones are skipped)."""
        missing = self.missing_shards()
        if missing and not allow_incomplete:
            raise TrainingSetError(f"{self.path}: incomplete training set, shards {_ranges(missing)} of "
                                   f"{self.num_shards} missing; run the bake again (it resumes)")
        for i in range(self.num_shards):
            if i in missing:
                continue
            yield self.load_shard(i, verify=verify)

    def load_all(self, verify: bool = True) -> dict[str, torch.Tensor]:
        """Concatenate every shard (convenience for small sets; large ones should use
        :meth:`iter_shards`)."""
        parts = list(self.iter_shards(verify=verify))
        out = {k: torch.cat([p[k] for p in parts]) for k in parts[0] if k != "vertex_index"}
        out["vertex_index"] = parts[0]["vertex_index"]
        return out

    def verify(self) -> dict:
        """Check every shard (header, settings, shapes, checksum). Returns a summary; raises on problems."""
        bad = []
        for i, p in enumerate(self.shard_paths):
            if not p.exists():
                continue
            try:
                self.load_shard(i, verify=True)
            except TrainingSetError as err:
                bad.append(str(err))
        if bad:
            raise TrainingSetError("; ".join(bad))
        return {"path": str(self.path), "shards": self.num_shards, "missing": self.missing_shards(),
                "complete": self.complete, "samples": self.num_samples}


def _ranges(idx: Sequence[int]) -> str:
    idx = sorted(idx)
    parts = []
    for _, grp in itertools.groupby(enumerate(idx), lambda t: t[1] - t[0]):
        g = [x for _, x in grp]
        parts.append(str(g[0]) if len(g) == 1 else f"{g[0]}-{g[-1]}")
    return ", ".join(parts)


def _read_header(path: Path) -> dict:
    try:
        with safe_open(str(path), "pt") as f:
            return dict(f.metadata() or {})
    except (SafetensorError, OSError, ValueError) as err:
        raise TrainingSetError(f"{path}: unreadable shard ({err})") from err


def _load(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    try:
        with safe_open(str(path), "pt") as f:
            meta = dict(f.metadata() or {})
            # get_tensor may return views of a memory map of the file; own the memory so that tensors
            # stay valid when the file is later replaced or truncated (a shard is tens of MB).
            tensors = {name: f.get_tensor(name).clone() for name in f.keys()}  # noqa: SIM118 - not a dict
            return tensors, meta
    except (SafetensorError, OSError, ValueError) as err:
        raise TrainingSetError(f"{path}: unreadable shard ({err})") from err


def _validate(tensors: dict, meta: dict, settings: dict, shard: int, verify: bool) -> str | None:
    """``None`` if the shard is a valid shard ``shard`` of a set with ``settings``, else the reason."""
    if meta.get("format") != FORMAT:
        return f"not a {FORMAT} shard"
    try:
        got = json.loads(meta.get("settings", "{}"))
    except json.JSONDecodeError:
        return "unreadable settings metadata"
    if got != settings:
        diff = _differences(got, settings)
        return ("baked with different settings than the set (refusing to mix): " + "; ".join(diff[:8])
                + (" ..." if len(diff) > 8 else ""))
    if meta.get("shard") != str(shard):
        return f"holds shard {meta.get('shard')}, expected {shard}"
    missing = [k for k in _TENSORS if k not in tensors]
    if missing:
        return f"missing tensors {missing}"
    n = len(range(shard * settings["shard_size"],
                  min((shard + 1) * settings["shard_size"], settings["samples"]["n"])))
    v = settings["vertices"]["count"]
    k = settings["bake"]["bands"] ** 2
    d = k if settings["bake"]["kind"] == "vector" else k * k
    want = {"shape": (n, settings["model"]["num_shape"]),
            "expression": (n, settings["model"]["num_expression"]),
            "transfer": (n, v, d), "ao": (n, v), "index": (n,), "vertex_index": (v,), "sample_type": (n,)}
    for name, shp in want.items():
        if tuple(tensors[name].shape) != shp:
            return f"tensor {name!r}: expected shape {shp}, got {tuple(tensors[name].shape)}"
    expected_index = torch.arange(shard * settings["shard_size"], shard * settings["shard_size"] + n)
    if not torch.equal(tensors["index"], expected_index):
        return "sample indices do not match the shard"
    if verify and meta.get("checksum") != tensor_checksum(tensors):
        return "checksum mismatch (corrupt file)"
    return None


# ---------------------------------------------------------------------------------------------- baking
def _write_manifest(out_dir: Path, settings: dict) -> None:
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "settings": settings,
        "settings_hash": settings_hash(settings),
        "num_samples": settings["samples"]["n"],
        "num_vertices": settings["vertices"]["count"],
        "shards": [
            {"file": shard_name(i), "start": i * settings["shard_size"],
             "count": len(range(i * settings["shard_size"],
                                min((i + 1) * settings["shard_size"], settings["samples"]["n"])))}
            for i in range(settings["num_shards"])
        ],
        "tensors": {"shape": "(N, Ks) float32", "expression": "(N, Ke) float32",
                    "transfer": "(N, V, D) float32, D = K (vector) or K*K (matrix, row-major j,k)",
                    "ao": "(N, V) float32", "index": "(N,) int64", "vertex_index": "(V,) int64",
                    "sample_type": "(N,) int64: 0 corner, 1 gaussian, 2 uniform, 3 face"},
    }
    _atomic_write_bytes(out_dir / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())


def _check_or_write_manifest(out_dir: Path, settings: dict) -> None:
    path = out_dir / MANIFEST
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            old = None
        if old is not None:
            if old.get("settings") != settings:
                diff = _differences(old.get("settings", {}), settings)
                raise TrainingSetError(
                    f"{out_dir} holds a training set baked with other settings (existing != requested): "
                    + "; ".join(diff[:10]) + (" ..." if len(diff) > 10 else "")
                    + ". Refusing to mix shards: use another out_dir (or training_set_dir) or "
                      "delete this one.")
            return
        warnings.warn(f"{path}: unreadable manifest, rewriting it", stacklevel=3)
    _write_manifest(out_dir, settings)


def _shard_status(path: Path, settings: dict, shard: int) -> str:
    """``"missing"``, ``"done"`` or ``"corrupt: <reason>"``; raises on a shard with other settings."""
    if not path.exists():
        return "missing"
    try:
        tensors, meta = _load(path)
    except TrainingSetError as err:
        return f"corrupt: {err}"
    problem = _validate(tensors, meta, settings, shard, verify=True)
    if problem is None:
        return "done"
    if problem.startswith("baked with different settings"):
        raise TrainingSetError(f"{path}: {problem}. Use another out_dir or delete the folder.")
    return f"corrupt: {problem}"


def _shards_to_bake(out: Path, settings: dict, shards: list[int], callback) -> list[int]:
    """Which of ``shards`` still need baking: missing or corrupt ones (with a warning), not the finished;
    stale temporary files of an interrupted write (by a process no longer running) are removed first."""
    todo = []
    for i in shards:
        for stale in glob.glob(str(out / f".{shard_name(i)}.tmp.*")):
            if _writer_alive(stale):  # a concurrent bake's write in progress, not a crash's leftover
                continue
            logger.info("removing stale temporary file %s", stale)
            try:
                os.remove(stale)
            except OSError as err:  # e.g. a read-only cache: a finished set is still usable
                warnings.warn(f"{stale}: cannot remove this stale temporary file ({err.strerror}); "
                              "ignoring it", stacklevel=3)
        status = _shard_status(out / shard_name(i), settings, i)
        if status == "done":
            logger.info("shard %d already baked, skipping", i)
            if callback is not None:
                callback("shard_skipped", shard=i, path=str(out / shard_name(i)))
            continue
        if status.startswith("corrupt"):
            warnings.warn(f"{out / shard_name(i)}: {status[9:]}; baking it again", stacklevel=3)
        todo.append(i)
    return todo


def bake_training_set(
    model,
    out_dir: str | os.PathLike,
    *,
    bands: int = 3,
    kind: str = "matrix",
    num_rays: int = DEFAULT_NUM_RAYS,
    n: int = 600,
    k: int = 3,
    seed: int = 0,
    shard_size: int = 8,
    vertex_mask=None,
    workers: int = 1,
    worker_index: int = 0,
    worker_count: int = 1,
    progress: bool = True,
    callback: Callable[..., None] | None = None,
    **sample_options,
) -> TrainingSet:
    """Bake (or finish baking) a training set into ``out_dir``; returns its :class:`TrainingSet`.

    Resumable: finished shards are verified and skipped. With ``worker_count > 1`` this call bakes only
    shards ``i`` with ``i % worker_count == worker_index`` (run one call per job; the union is the set,
    bit-identical to a single-job bake since every sample depends only on ``(seed, sample index)``).

    Args:
        model: the :class:`~momoprt_torch.MorphableModel`.
        out_dir: the set's folder (see :func:`training_set_dir` for a cache location).
        bands, kind, num_rays: bake settings (see :func:`~momoprt_torch.prt.bake_transfer`).
        n, k, seed: number of samples, hypercube components per part, seed (see
            :func:`training_coefficients`).
        shard_size: samples per shard.
        vertex_mask: bake only these vertices (bool ``(V,)`` or indices; e.g.
            ``model.region_mask(["face"])``); all triangles occlude.
        workers: processes per job for the ray casting.
        worker_index, worker_count: this job's share of the shards.
        progress: tqdm progress bars.
        callback: called as ``callback(event, **info)`` with events ``"sample_done"`` (shard, sample),
            ``"shard_tmp_written"`` (shard, path), ``"shard_done"`` (shard, path) and ``"shard_skipped"``
            (for monitoring and fault-injection tests).
        **sample_options: ``k_shape``, ``k_expression``, ``corner_sigma``, ``expression_corners``,
            ``random_shape``, ``random_expression``, ``gaussian_sigma``, ``uniform_fraction``,
            ``active_expressions``, ``faces_fraction``, ``faces_sigma``, ``offset_scale``, ``robust``,
            ``chunk_size``.

    Returns:
        The :class:`TrainingSet` (``.complete`` is False while other jobs are still baking their shards).
    """
    if not isinstance(worker_count, int) or worker_count < 1:
        raise ValueError(f"worker_count: expected a positive int, got {worker_count!r}")
    if not isinstance(worker_index, int) or not 0 <= worker_index < worker_count:
        raise ValueError(f"worker_index: expected an int in [0, {worker_count}), got {worker_index!r}")
    settings = training_set_settings(model, bands=bands, kind=kind, num_rays=num_rays, n=n, k=k, seed=seed,
                                     shard_size=shard_size, vertex_mask=vertex_mask, **sample_options)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _check_or_write_manifest(out, settings)

    mine = [i for i in range(settings["num_shards"]) if i % worker_count == worker_index]
    todo = _shards_to_bake(out, settings, mine, callback)

    if todo and not os.access(out, os.W_OK | os.X_OK, **_EFFECTIVE_IDS):
        raise TrainingSetError(f"{out}: shards {_ranges(todo)} of {settings['num_shards']} are missing "
                               "or corrupt "
                               "but the folder is not writable; bake into a folder you can write "
                               "(out_dir=...)")
    if todo:
        index = _vertex_index(model, vertex_mask)
        sample_kw = {key: sample_options[key] for key in (
            "k_shape", "k_expression", "corner_sigma", "expression_corners", "random_shape",
            "random_expression",
            "gaussian_sigma", "uniform_fraction", "active_expressions", "faces_fraction", "faces_sigma")
            if key in sample_options}
        faces = model.faces.detach().cpu()
        b = settings["bake"]
        pool = BakePool(resolve_workers(workers)) if resolve_workers(workers) > 1 else None
        # Work items of the bake: at least 4 per process, so that cheap bakes (few rays: one settings chunk
        # per shape) keep every process busy; chunking never changes the baked bits (tested).
        chunk = b["chunk_size"] if pool is None else min(b["chunk_size"],
                                                         max(256, -(-index.numel() // (4 * pool.workers))))

        total = sum(len(range(i * shard_size, min((i + 1) * shard_size, n))) for i in todo)
        try:
            with tqdm(total=total, desc=f"training set ({len(todo)} shards)", unit="shape",
                      disable=not progress, dynamic_ncols=True) as bar:
                for i in todo:
                    rows = list(range(i * shard_size, min((i + 1) * shard_size, n)))
                    coeffs = training_coefficients(model, n=n, k=k, seed=seed, indices=rows, **sample_kw)
                    transfer, ao = [], []
                    for row, sample in enumerate(rows):
                        verts = model_vertices(model, coeffs["shape"][row], coeffs["expression"][row])
                        res = bake_transfer(
                            verts, faces, bands=b["bands"], kind=b["kind"],  # area-weighted vertex normals
                            num_rays=b["num_rays"], vertex_mask=index, seed=sample_seed(seed, sample),
                            offset_scale=b["offset_scale"], robust=b["robust"], chunk_size=chunk,
                            progress=False, pool=pool, workers=1)
                        transfer.append(res.transfer.reshape(index.numel(), -1))
                        ao.append(res.ao)
                        bar.update(1)
                        if callback is not None:
                            callback("sample_done", shard=i, sample=sample)
                    tensors = {
                        "shape": coeffs["shape"], "expression": coeffs["expression"],
                        "transfer": torch.stack(transfer), "ao": torch.stack(ao), "index": coeffs["index"],
                        "vertex_index": index.clone(), "sample_type": coeffs["sample_type"],
                    }
                    path = out / shard_name(i)
                    _write_shard(path, tensors, settings, i, callback)
                    logger.info("wrote %s", path)
                    if callback is not None:
                        callback("shard_done", shard=i, path=str(path))
        finally:
            if pool is not None:
                pool.close()
    return TrainingSet(out)


def cached_training_set(
    model,
    cache_dir: str | os.PathLike,
    *,
    regions: str | Sequence[str] | None = None,
    workers: int = 1,
    progress: bool = True,
    **options,
) -> TrainingSet:
    """The training set of ``model``'s ``regions`` with these bake and sample ``options``, baked into (or
    resumed, or reused from) its folder under ``cache_dir`` (:func:`training_set_dir`): what
    ``scripts/train.py`` and every in-process training share, so equal settings bake once.

    Args:
        model: the :class:`~momoprt_torch.MorphableModel`.
        cache_dir: the cache root (``cfg.paths.cache_dir``).
        regions: baked (and later regressed) vertices, e.g. ``["face"]``; ``None``: every vertex. All
            triangles occlude either way.
        workers, progress: as in :func:`bake_training_set`.
        **options: the other keyword arguments of :func:`bake_training_set` (``bands``, ``kind``,
            ``num_rays``, ``n``, ``k``, ``seed``, ``shard_size``, sample options).

    Example:
        >>> import tempfile
        >>> from momoprt_torch import load_model
        >>> model = load_model("synthetic", resolution=12)
        >>> opts = dict(regions=["face"], n=2, k=1, num_rays=8, progress=False)
        >>> with tempfile.TemporaryDirectory() as cache:
        ...     ts = cached_training_set(model, cache, **opts)
        ...     again = cached_training_set(model, cache, **opts)  # found in the cache, not baked again
        ...     ts.num_samples, ts.num_vertices == model.region_indices("face").numel(), again.path == ts.path
        (2, True, True)
    """
    if "vertex_mask" in options:
        raise TypeError("cached_training_set: give regions=..., not vertex_mask")
    mask = torch.zeros(model.num_vertices, dtype=torch.bool)
    mask[model.region_indices(regions).cpu()] = True
    options = {**options, "vertex_mask": mask}
    return bake_training_set(model, training_set_dir(cache_dir, model, options), workers=workers,
                             progress=progress, **options)
