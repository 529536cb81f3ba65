"""A fast, vectorised reader for the parts of Wavefront OBJ files that morphable models need.

Morphable models such as ICT-FaceKit ship one OBJ per shape mode (~26k vertices each, dozens to
hundreds of files), so a line-by-line Python parser would dominate load time. Here the ``v`` lines are
located in contiguous runs with two C-level regex searches per run and converted by a single
``np.fromstring`` call; ``f`` lines are parsed the same way and fan-triangulated with numpy.

Positions (``v``), texture coordinates (``vt``) and polygon corners (``f``: the vertex index and, when
given, the texture index after the first ``/``) are read; normals, groups and materials are ignored. Negative
(relative) face indices are resolved against the total vertex count, which is exact for the usual layout where
every ``v`` line precedes the ``f`` lines.

An optional on-disk cache (``cache_dir``) stores parsed arrays as ``.npz`` keyed by the file's resolved
path, size and modification time, so a changed file is re-parsed.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import threading
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ObjMesh", "default_cache_dir", "read_obj", "read_obj_vertices", "triangulate_polygons"]

logger = logging.getLogger(__name__)

# Bump when the parser's output changes so old cache entries are ignored.
_CACHE_VERSION = 2

_RUN_START = {kind: re.compile(rb"^" + kind + rb"[ \t]", re.MULTILINE) for kind in (b"v", b"vt", b"f")}
_RUN_END = {kind: re.compile(rb"\n(?!" + kind + rb"[ \t])") for kind in (b"v", b"vt", b"f")}
_SLASH_SUFFIX = re.compile(rb"/[^\s]*")
_SPACES = re.compile(rb"[ \t]+")
_TRAILING = re.compile(rb"[ \t]+(?=\n|$)")


@dataclass
class ObjMesh:
    """Positions and triangulated faces of an OBJ file.

    Attributes:
        vertices: ``(V, 3)`` float32 positions in the file's units.
        faces: ``(F, 3)`` int64, 0-based, each polygon fan-triangulated in its own winding order.
        polygon: ``(F,)`` int64: the index of the source polygon of each triangle.
        polygon_sizes: ``(P,)`` int64: corners of each source polygon.
        texcoords: ``(T, 2)`` float32 ``vt`` coordinates (``T = 0`` when the file has none).
        face_texcoords: ``(F, 3)`` int64 0-based texture index of each triangle corner, -1 where the
            corner has none.
    """

    vertices: np.ndarray
    faces: np.ndarray
    polygon: np.ndarray
    polygon_sizes: np.ndarray
    texcoords: np.ndarray
    face_texcoords: np.ndarray


_MESH_FIELDS = ("vertices", "faces", "polygon", "polygon_sizes", "texcoords", "face_texcoords")


def default_cache_dir() -> Path:
    """``$MOMOPRT_CACHE`` if set, else ``~/.cache/momoprt_torch``."""
    env = os.environ.get("MOMOPRT_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "momoprt_torch"


def _runs(data: bytes, kind: bytes):
    """Yield the contiguous blocks of lines starting with ``kind`` followed by a blank."""
    start_re, end_re = _RUN_START[kind], _RUN_END[kind]
    pos = 0
    while True:
        m = start_re.search(data, pos)
        if m is None:
            return
        s = m.start()
        e = end_re.search(data, s)
        end = len(data) if e is None else e.start()
        yield data[s:end]
        pos = end


def _block_numbers(block: bytes, kind: bytes, dtype, path: Path) -> tuple[np.ndarray, int]:
    """Numbers of a run of ``kind`` lines (keyword removed) and the number of lines in it."""
    lines = block.count(b"\n") + 1
    body = block.replace(kind + b" ", b" ").replace(kind + b"\t", b" ")
    try:
        with warnings.catch_warnings():
            # Older numpy warns (newer raises) on text that is not a number; both become a clear error.
            warnings.simplefilter("error", DeprecationWarning)
            values = np.fromstring(body, dtype=dtype, sep=" ")
    except (ValueError, DeprecationWarning) as exc:
        raise ValueError(f"{path}: could not parse the '{kind.decode()}' lines as numbers ({exc})") from exc
    return values, lines


def _parse_vertices(data: bytes, path: Path) -> np.ndarray:
    parts = []
    for block in _runs(data, b"v"):
        values, lines = _block_numbers(block, b"v", np.float64, path)
        if values.size % lines or values.size // lines not in (3, 4, 6, 7):
            raise ValueError(
                f"{path}: could not parse the 'v' lines: {values.size} numbers on {lines} lines "
                "(expected 3, 4, 6 or 7 numbers on every line)"
            )
        parts.append(values.reshape(lines, -1)[:, :3])
    if not parts:
        raise ValueError(f"{path}: no vertex ('v') lines found; is this an OBJ file?")
    return np.concatenate(parts).astype(np.float32)


def _parse_texcoords(data: bytes, path: Path) -> np.ndarray:
    parts = []
    for block in _runs(data, b"vt"):
        values, lines = _block_numbers(block, b"vt", np.float64, path)
        if values.size % lines or values.size // lines not in (2, 3):
            raise ValueError(
                f"{path}: could not parse the 'vt' lines: {values.size} numbers on {lines} lines "
                "(expected 2 or 3 numbers on every line)"
            )
        parts.append(values.reshape(lines, -1)[:, :2])
    if not parts:
        return np.zeros((0, 2), dtype=np.float32)
    return np.concatenate(parts).astype(np.float32)


def triangulate_polygons(corners: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons given as a flat corner list.

    Polygon ``p`` with corners ``c_0..c_{n-1}`` becomes triangles ``(c_0, c_i, c_{i+1})`` for
    ``i = 1..n-2``, which keeps the polygon's winding (a quad ``abcd`` gives ``abc`` and ``acd``).

    Args:
        corners: ``(sum(sizes),)`` vertex indices.
        sizes: ``(P,)`` corners per polygon, each >= 3.

    Returns:
        ``faces (F, 3)`` int64 with ``F = sum(sizes - 2)`` in polygon order, and ``polygon (F,)``.
    """
    corners = np.asarray(corners, dtype=np.int64)
    sizes = np.asarray(sizes, dtype=np.int64)
    if sizes.size and int(sizes.min()) < 3:
        raise ValueError(f"polygons need at least 3 corners, found one with {int(sizes.min())}")
    if int(sizes.sum()) != corners.size:
        raise ValueError(f"corners: expected {int(sizes.sum())} indices (sum of sizes), got {corners.size}")
    first = np.concatenate([[0], np.cumsum(sizes)[:-1]])  # offset of each polygon's first corner
    ntri = sizes - 2
    polygon = np.repeat(np.arange(sizes.size), ntri)
    # i = 1..n-2 inside each polygon, without a Python loop over polygons.
    tri_start = np.concatenate([[0], np.cumsum(ntri)[:-1]])
    i = np.arange(polygon.size) - tri_start[polygon] + 1
    base = first[polygon]
    faces = np.stack([corners[base], corners[base + i], corners[base + i + 1]], axis=1)
    return faces, polygon


def _face_tokens(block: bytes) -> tuple[bytes, np.ndarray]:
    """A run of ``f`` lines normalised to single spaces, and the corner count of each line."""
    block = _TRAILING.sub(b"", _SPACES.sub(b" ", block.replace(b"\r", b"")))
    raw = np.frombuffer(block, dtype=np.uint8)
    is_space = (raw == ord(" ")) | (raw == ord("\n"))
    # A token starts at a non-blank whose predecessor is blank; the first token of a line is "f".
    starts = ~is_space & np.concatenate([[True], is_space[:-1]])
    line = np.cumsum(raw == ord("\n")) - (raw == ord("\n"))
    nlines = block.count(b"\n") + 1
    return block, np.bincount(line[starts], minlength=nlines) - 1


def _resolve_indices(idx: np.ndarray, count: int, what: str, path: Path) -> np.ndarray:
    idx = np.where(idx < 0, idx + count, idx - 1)  # 1-based; negatives are relative
    if idx.size and (int(idx.min()) < 0 or int(idx.max()) >= count):
        raise ValueError(f"{path}: face {what} indices outside [1, {count}]")
    return idx


def _parse_faces(data: bytes, num_vertices: int, num_texcoords: int, path: Path):
    all_corners, all_tex, all_sizes = [], [], []
    for block in _runs(data, b"f"):
        block, sizes = _face_tokens(block)
        corners, _ = _block_numbers(_SLASH_SUFFIX.sub(b"", block), b"f", np.int64, path)
        if corners.size != int(sizes.sum()):
            raise ValueError(f"{path}: could not parse the 'f' lines (non-integer vertex indices?)")
        tex = np.zeros(corners.size, dtype=np.int64)  # 0 = no texture index (1-based in the file)
        if num_texcoords and b"//" not in block:
            # "v/t" or "v/t/n" everywhere: every corner has the same count of numbers, the texture index
            # second
            nums, _ = _block_numbers(block.replace(b"/", b" "), b"f", np.int64, path)
            fields = nums.size // max(corners.size, 1)
            if fields in (2, 3) and nums.size == fields * corners.size:
                tex = nums[1::fields]
        all_tex.append(tex)
        all_corners.append(corners)
        all_sizes.append(sizes)
    if not all_sizes:
        raise ValueError(f"{path}: no face ('f') lines found")
    corners = _resolve_indices(np.concatenate(all_corners), num_vertices, "vertex", path)
    sizes = np.concatenate(all_sizes)
    faces, polygon = triangulate_polygons(corners, sizes)
    tex = np.concatenate(all_tex)
    missing = tex == 0
    if not missing.all():
        tex = _resolve_indices(np.where(missing, 1, tex), num_texcoords, "texture", path)
    tex = np.where(missing, -1, tex)
    face_tex, _ = triangulate_polygons(tex, sizes)
    return faces, polygon, sizes, face_tex


def _cache_file(path: Path, cache_dir: Path, what: str) -> Path:
    st = path.stat()
    key = f"{_CACHE_VERSION}|{what}|{path.resolve()}|{st.st_size}|{st.st_mtime_ns}"
    return cache_dir / "obj" / (hashlib.sha1(key.encode()).hexdigest() + ".npz")


def _load_cached(path: Path, cache_dir: Path | None, what: str):
    if cache_dir is None:
        return None, None
    try:
        f = _cache_file(path, cache_dir, what)
    except OSError:
        return None, None
    if f.exists():
        try:
            with np.load(f) as z:
                return {k: z[k] for k in z.files}, f
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:  # truncated/foreign: re-parse
            logger.info("ignoring unreadable cache entry %s (%s)", f, exc)
    return None, f


def _store_cached(f: Path | None, arrays: dict) -> None:
    if f is None:
        return
    try:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_name(f"{f.stem}.{os.getpid()}.{threading.get_ident()}.tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, f)  # atomic, so concurrent loaders never read half a file
    except OSError as exc:
        logger.info("could not write the OBJ cache %s (%s); continuing without it", f, exc)


def read_obj_vertices(path: str | os.PathLike, cache_dir: str | os.PathLike | None = None) -> np.ndarray:
    """Vertex positions ``(V, 3)`` float32 of an OBJ file (faces are not parsed).

    Args:
        path: the ``.obj`` file.
        cache_dir: directory of the parse cache, or ``None`` for no cache.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "t.obj"
        >>> _ = p.write_text("v 0 0 0\\nv 1 0 0\\nv 0 1 0\\nf 1 2 3\\n")
        >>> read_obj_vertices(p).shape
        (3, 3)
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"OBJ file not found: {path}")
    cached, f = _load_cached(path, None if cache_dir is None else Path(cache_dir), "v")
    if cached is not None:
        return cached["vertices"]
    vertices = _parse_vertices(path.read_bytes(), path)
    _store_cached(f, {"vertices": vertices})
    return vertices


def read_obj(path: str | os.PathLike, cache_dir: str | os.PathLike | None = None) -> ObjMesh:
    """Positions and fan-triangulated faces of an OBJ file.

    Args:
        path: the ``.obj`` file.
        cache_dir: directory of the parse cache, or ``None`` for no cache.

    Returns:
        An :class:`ObjMesh`.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "quad.obj"
        >>> _ = p.write_text("v 0 0 0\\nv 1 0 0\\nv 1 1 0\\nv 0 1 0\\nf 1/1 2/2 3/3 4/4\\n")
        >>> read_obj(p).faces.tolist()
        [[0, 1, 2], [0, 2, 3]]
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"OBJ file not found: {path}")
    cached, f = _load_cached(path, None if cache_dir is None else Path(cache_dir), "vf")
    if cached is not None:
        return ObjMesh(**{k: cached[k] for k in _MESH_FIELDS})
    data = path.read_bytes()
    vertices = _parse_vertices(data, path)
    texcoords = _parse_texcoords(data, path)
    faces, polygon, sizes, face_tex = _parse_faces(data, vertices.shape[0], texcoords.shape[0], path)
    mesh = ObjMesh(vertices, faces, polygon, sizes, texcoords, face_tex)
    _store_cached(f, {k: getattr(mesh, k) for k in _MESH_FIELDS})
    return mesh
