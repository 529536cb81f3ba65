"""The ICT-FaceKit model shipped inside the package, and the command that rebuilds it.

ICT-FaceKit (USC ICT, MIT license: ``data/ict_facekit/LICENSE``) ships as ~160 OBJ files (~600 MB). The
package keeps all of its geometry in one ~6 MB file, ``data/ict_facekit/ict_facekit.npz``:

=====================  =====================  ==========================================================
key                    shape, dtype           what
=====================  =====================  ==========================================================
``neutral``            (V, 3) float32         ``generic_neutral_mesh.obj`` positions, centimetres, as parsed
``polygons``           (P, 4) int32           0-based corners, triangles padded with -1
``uv``                 (T, 2) float32         ``vt`` coordinates
``polygon_uv``         (P, 4) int32           texture index of every corner, -1 padded
``identity_names``     (100,) str             ``identity000`` ... ``identity099``
``identity_lo/_hi``    (100, 3, V) uint8/int8 low/high bytes of the quantised identity deltas
``expression_names``   (57,) str              ICT's 53 blendshapes in its order, then the extra OBJs
``expression_lo/_hi``  (57, 3, V) uint8/int8  the same for the blendshape deltas
``vertex_indices``     () str                 ``vertex_indices.json``, unchanged
``meta``               () str                 JSON: format version, grid, sha256 of the decoded content
=====================  =====================  ==========================================================

Deltas (``mode - neutral``, in mm) are stored on a grid of :data:`GRID_MM` = 1/256 mm (error at most
1/512 mm), split into byte planes so that deflate sees smooth, compressible data. Loading an OBJ folder
puts its deltas on the same grid (:func:`quantize_deltas`), so the same content gives the same model
(and model hash) from either source. The zip is written with fixed timestamps and member order, so a
rebuild from the same source is bit-identical:

    python -m momoprt_torch.morphable.ict_asset --source ../shared/data/ict-facekit-full
    python -m momoprt_torch.morphable.ict_asset --source path/to/ICT-FaceKit/FaceXModel
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import re
import zipfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .obj import read_obj, read_obj_vertices

__all__ = [
    "ASSET_FORMAT",
    "GRID_MM",
    "ICT_ASSET",
    "ICTAssetError",
    "ICTGeometry",
    "build_ict_asset",
    "dequantize_deltas",
    "quantize_deltas",
    "read_ict_asset",
    "read_ict_source",
    "write_ict_asset",
]

ICT_ASSET = Path(__file__).resolve().parent.parent / "data" / "ict_facekit" / "ict_facekit.npz"
ASSET_FORMAT = 1
GRID_MM = 1.0 / 256.0
CM_TO_MM = 10.0
REBUILD_COMMAND = ("python -m momoprt_torch.morphable.ict_asset --source <ict-facekit-full or "
                   "FaceXModel folder>")
_NEUTRAL = "generic_neutral_mesh.obj"
_IDENTITY_FILE = re.compile(r"^identity(\d+)\.obj$")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


class ICTAssetError(RuntimeError):
    """The embedded ICT-FaceKit file is missing, corrupt or of another format version."""


@dataclass(frozen=True)
class ICTGeometry:
    """ICT-FaceKit geometry in source order: neutral mesh, polygons, UVs and quantised mode deltas.

    Attributes:
        neutral: ``(V, 3)`` float32, centimetres (the source's units and values).
        polygons: ``(P, 4)`` int32 0-based corners, -1 in the 4th column for triangles.
        uv: ``(T, 2)`` float32 texture coordinates; ``polygon_uv`` ``(P, 4)`` int32 their indices.
        identity_names / identity: mode names and ``(N, 3, V)`` int16 deltas in units of :data:`GRID_MM`.
        expression_names / expression: the same for the blendshapes.
        vertex_indices: the parsed ``vertex_indices.json`` (``{}`` when absent).
    """

    neutral: np.ndarray
    polygons: np.ndarray
    uv: np.ndarray
    polygon_uv: np.ndarray
    identity_names: tuple[str, ...]
    identity: np.ndarray
    expression_names: tuple[str, ...]
    expression: np.ndarray
    vertex_indices: dict

    @property
    def num_vertices(self) -> int:
        return self.neutral.shape[0]


# --------------------------------------------------------------------------------------------- the grid
def quantize_deltas(modes_cm: np.ndarray, neutral_cm: np.ndarray, what: str = "mode") -> np.ndarray:
    """Deltas ``(modes - neutral)`` in mm on the :data:`GRID_MM` grid: ``(N, V, 3)`` cm -> ``(N, 3, V)``
    int16.

    The difference is taken in float64 from the float32 source values, so it is exact before rounding.

    Raises:
        ValueError: a delta is too large for the grid (> 127 mm).
    """
    delta = (np.asarray(modes_cm, np.float64) - np.asarray(neutral_cm, np.float64)) * (CM_TO_MM / GRID_MM)
    q = np.rint(delta)
    limit = np.iinfo(np.int16).max
    if q.size and float(np.abs(q).max()) > limit:
        raise ValueError(f"{what}: a vertex moves {float(np.abs(delta).max()) * GRID_MM:.1f} mm from "
                         "the neutral "
                         f"mesh; the ICT grid holds at most {limit * GRID_MM:.0f} mm")
    return np.ascontiguousarray(q.astype(np.int16).transpose(0, 2, 1))


def dequantize_deltas(q: np.ndarray, block: int = 2048) -> np.ndarray:
    """``(N, 3, V)`` int16 grid deltas -> ``(V, 3, N)`` float32 millimetres (a morphable-model basis)."""
    n, _, v = q.shape
    out = np.empty((v, 3, n), np.float32)
    for a in range(0, v, block):  # blocks of vertices: the transpose stays in cache (~4x faster than at once)
        out[a : a + block] = q[:, :, a : a + block].transpose(2, 1, 0)
    out *= np.float32(GRID_MM)
    return out


# --------------------------------------------------------------------------------------------- sources
def _canonical_expressions(names, vertex_indices: dict) -> list[str]:
    """ICT's blendshape order (``vertex_indices.json``) first, then any other expression OBJ by name."""
    known = [n for n in vertex_indices.get("expressions", []) if n in names]
    return known + sorted(n for n in names if n not in known)


def _read_npz_source(file: Path, vertex_indices: dict) -> ICTGeometry:
    with np.load(file) as z:
        neutral = z["neutral"]
        names = [str(n) for n in z["expression_names"]]
        order = _canonical_expressions(names, vertex_indices)
        expressions = z["expression"][[names.index(n) for n in order]]
        return ICTGeometry(
            neutral=neutral.astype(np.float32),
            polygons=z["faces"].astype(np.int32),
            uv=z["uv"].astype(np.float32),
            polygon_uv=z["face_uv"].astype(np.int32),
            identity_names=tuple(str(n) for n in z["identity_names"]),
            identity=quantize_deltas(z["identity"], neutral, f"{file}: identity"),
            expression_names=tuple(order),
            expression=quantize_deltas(expressions, neutral, f"{file}: expression"),
            vertex_indices=vertex_indices,
        )


def _polygons(mesh) -> tuple[np.ndarray, np.ndarray]:
    """Triangles and quads of an OBJ as ``(P, 4)`` int32 vertex and texture corners, -1 padded."""
    sizes = mesh.polygon_sizes
    if sizes.size and (int(sizes.max()) > 4 or int(sizes.min()) < 3):
        raise ValueError("ICT-FaceKit meshes have triangles and quads only")
    first = np.concatenate([[0], np.cumsum(sizes - 2)[:-1]])  # first triangle of every polygon
    out, out_uv = np.full((sizes.size, 4), -1, np.int32), np.full((sizes.size, 4), -1, np.int32)
    out[:, :3], out_uv[:, :3] = mesh.faces[first], mesh.face_texcoords[first]
    quad = sizes == 4
    out[quad, 3], out_uv[quad, 3] = mesh.faces[first[quad] + 1, 2], mesh.face_texcoords[first[quad] + 1, 2]
    return out, out_uv


def _stack_deltas(files: list[Path], neutral: np.ndarray, what: str, cache_dir: Path | None):
    """The quantised deltas of the OBJ files ``files`` from ``neutral`` (all with its vertex count)."""
    out = np.empty((len(files), neutral.shape[0], 3), np.float32)
    for k, f in enumerate(files):
        v = read_obj_vertices(f, cache_dir)
        if v.shape != neutral.shape:
            raise ValueError(f"{f}: expected {neutral.shape[0]} vertices like {_NEUTRAL}, got {v.shape[0]}")
        out[k] = v
    return quantize_deltas(out, neutral, what)


def _read_obj_folder(folder: Path, vertex_indices: dict, identities=None, expressions=None,
                     cache_dir: Path | None = None) -> ICTGeometry:
    neutral_mesh = read_obj(folder / _NEUTRAL, cache_dir)
    neutral = neutral_mesh.vertices
    polygons, polygon_uv = _polygons(neutral_mesh)
    found_ids = {int(m.group(1)): p for p in folder.iterdir() if (m := _IDENTITY_FILE.match(p.name))}
    others = [p.stem for p in folder.glob("*.obj") if p.name != _NEUTRAL and not _IDENTITY_FILE.match(p.name)]
    ids = sorted(found_ids) if identities is None else list(identities)
    exprs = _canonical_expressions(others, vertex_indices) if expressions is None else list(expressions)

    return ICTGeometry(
        neutral=neutral,
        polygons=polygons,
        uv=neutral_mesh.texcoords,
        polygon_uv=polygon_uv,
        identity_names=tuple(f"identity{i:03d}" for i in ids),
        identity=_stack_deltas([found_ids[i] for i in ids], neutral, f"{folder}: identity", cache_dir),
        expression_names=tuple(exprs),
        expression=_stack_deltas([folder / f"{n}.obj" for n in exprs], neutral, f"{folder}: expression",
                                 cache_dir),
        vertex_indices=vertex_indices,
    )


def read_ict_source(path: str | os.PathLike, identities=None, expressions=None,
                    cache_dir: str | os.PathLike | None = None) -> ICTGeometry:
    """ICT-FaceKit geometry from a source folder: ``ict_facekit_vertices.npz`` (the compact re-encoding of
    the whole ``FaceXModel/``), or an upstream ``FaceXModel/`` folder of OBJ files (or the folder holding it).

    Args:
        path: the folder.
        identities: identity mode numbers to read (OBJ folders only; ``None``: every ``identityNNN.obj``).
        expressions: expression names to read (OBJ folders only; ``None``: every other OBJ).
        cache_dir: OBJ parse cache (see :func:`~momoprt_torch.morphable.obj.read_obj`).

    Raises:
        FileNotFoundError: no ``ict_facekit_vertices.npz`` or ``generic_neutral_mesh.obj`` in the folder.
    """
    path = Path(path).expanduser()
    for folder in (path, path / "FaceXModel"):
        index = folder / "vertex_indices.json"
        info = json.loads(index.read_text()) if index.is_file() else {}
        if (folder / "ict_facekit_vertices.npz").is_file():
            return _read_npz_source(folder / "ict_facekit_vertices.npz", info)
        if (folder / _NEUTRAL).is_file():
            cache = None if cache_dir is None else Path(cache_dir)
            return _read_obj_folder(folder, info, identities, expressions, cache)
    raise FileNotFoundError(
        f"{path}: no ict_facekit_vertices.npz or {_NEUTRAL} here or in {path / 'FaceXModel'}; expected the "
        "FaceXModel folder of ICT-FaceKit (https://github.com/ICT-VGL/ICT-FaceKit), the folder "
        "holding it, or "
        "its compact re-encoding (ict-facekit-full)"
    )


# --------------------------------------------------------------------------------------------- the file
def _content_hash(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.array(arrays[key], order="C")
        h.update(f"{key}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _split_bytes(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (q & 0xFF).astype(np.uint8), (q >> 8).astype(np.int8)


def _join_bytes(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return (hi.astype(np.int16) << 8) | lo.astype(np.int16)


def _content(geom: ICTGeometry) -> dict[str, np.ndarray]:
    return {
        "neutral": geom.neutral, "polygons": geom.polygons, "uv": geom.uv, "polygon_uv": geom.polygon_uv,
        "identity_names": np.array(geom.identity_names), "identity": geom.identity,
        "expression_names": np.array(geom.expression_names), "expression": geom.expression,
        "vertex_indices": np.array(json.dumps(geom.vertex_indices, sort_keys=True)),
    }


def write_ict_asset(geom: ICTGeometry, out: str | os.PathLike) -> str:
    """Write ``geom`` as the embedded-model file (deterministic bytes); returns the file's sha256."""
    content = _content(geom)
    arrays = {k: v for k, v in content.items() if k not in ("identity", "expression")}
    for key in ("identity", "expression"):
        arrays[f"{key}_lo"], arrays[f"{key}_hi"] = _split_bytes(content[key])
    meta = {"format": ASSET_FORMAT, "grid_mm": GRID_MM, "units": {"neutral": "cm", "deltas": "grid"},
            "content_sha256": _content_hash(content), "source": "ICT-FaceKit FaceXModel (MIT)"}
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with zipfile.ZipFile(tmp, "w") as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.array(arrays[key], order="C"), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=9)
    os.replace(tmp, out)
    return hashlib.sha256(out.read_bytes()).hexdigest()


def _asset_error(path: Path, why: str) -> ICTAssetError:
    return ICTAssetError(f"{path}: {why}. Rebuild it with `{REBUILD_COMMAND}` (or reinstall the package)")


@lru_cache(maxsize=2)
def _read_asset_cached(path: str, stamp: tuple[int, int]) -> ICTGeometry:
    file = Path(path)
    try:
        with np.load(file, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as exc:
        raise _asset_error(file,
                           f"not a readable ICT-FaceKit model file ({type(exc).__name__}: {exc})") from exc
    except Exception as exc:  # zlib.error and CRC failures from a flipped bit
        raise _asset_error(file, f"corrupt ({type(exc).__name__}: {exc})") from exc
    try:
        meta = json.loads(arrays.pop("meta").item())
    except (KeyError, ValueError) as exc:
        raise _asset_error(file, "no format header (meta)") from exc
    if meta.get("format") != ASSET_FORMAT or meta.get("grid_mm") != GRID_MM:
        raise _asset_error(file,
                           f"format {meta.get('format')} (grid {meta.get('grid_mm')} mm); this version of "
                                 f"momoprt-torch reads format {ASSET_FORMAT} (grid {GRID_MM} mm)")
    try:
        content = {k: v for k, v in arrays.items() if not k.endswith(("_lo", "_hi"))}
        for key in ("identity", "expression"):
            content[key] = _join_bytes(arrays[f"{key}_lo"], arrays[f"{key}_hi"])
    except KeyError as exc:
        raise _asset_error(file, f"member {exc} is missing") from exc
    if _content_hash(content) != meta.get("content_sha256"):
        raise _asset_error(file, "content checksum mismatch (truncated, modified or corrupt)")
    return ICTGeometry(
        neutral=content["neutral"], polygons=content["polygons"], uv=content["uv"],
        polygon_uv=content["polygon_uv"], identity_names=tuple(str(n) for n in content["identity_names"]),
        identity=content["identity"], expression_names=tuple(str(n) for n in content["expression_names"]),
        expression=content["expression"], vertex_indices=json.loads(content["vertex_indices"].item()),
    )


def read_ict_asset(path: str | os.PathLike = ICT_ASSET) -> ICTGeometry:
    """Read (and verify) the embedded ICT-FaceKit file; cached per process (treat the arrays as read-only).

    Raises:
        ICTAssetError: missing, truncated, corrupt or another format version; the message names the file
            and the rebuild command.
    """
    file = Path(path)
    if not file.is_file():
        raise _asset_error(file, "file not found")
    st = file.stat()
    return _read_asset_cached(str(file.resolve()), (st.st_size, st.st_mtime_ns))


def build_ict_asset(source: str | os.PathLike, out: str | os.PathLike = ICT_ASSET) -> str:
    """Rebuild the embedded file from a source folder (see :func:`read_ict_source`); returns its sha256."""
    return write_ict_asset(read_ict_source(source), out)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Rebuild the ICT-FaceKit model file shipped with "
                                                 "momoprt-torch.")
    parser.add_argument("--source", required=True, help="ict-facekit-full folder (ict_facekit_vertices.npz) "
                                                        "or an upstream FaceXModel/ folder")
    parser.add_argument("--out", default=str(ICT_ASSET), help=f"output file (default: {ICT_ASSET})")
    args = parser.parse_args(argv)
    digest = build_ict_asset(args.source, args.out)
    print(f"wrote {args.out} ({Path(args.out).stat().st_size / 1e6:.2f} MB, sha256 {digest})")


if __name__ == "__main__":
    main()
