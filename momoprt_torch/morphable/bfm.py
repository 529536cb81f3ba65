"""Basel Face Model loaders: BFM 2017/2019 (statismo ``.h5``) and BFM 2009 (``01_MorphableModel.mat``).

Both return a :class:`MorphableModel` in millimetres, ``y`` up, the face looking along ``+z``, with
bases scaled by their standard deviations (a coefficient of 1 moves by one standard deviation) and
per-vertex albedo in *linear* RGB.

BFM 2017 / 2019 (statismo layout, one group per model part ``shape``, ``color``, ``expression``):
    ``<part>/model/mean`` ``(3N,)`` xyz interleaved; ``<part>/model/pcaBasis`` ``(3N, K)`` with
    orthonormal columns (statismo >= 0.9; in 0.8 files the columns are pre-scaled by
    ``sqrt(variance)``); ``<part>/model/pcaVariance`` ``(K,)`` variances; ``<part>/model/noiseVariance``;
    ``<part>/representer/points`` ``(3, N)``; ``<part>/representer/cells`` ``(3, T)`` 0-based;
    ``/version/{majorVersion,minorVersion}``; landmarks as a JSON string in ``metadata/landmarks/json``
    (a list of ``{"id": name, "coordinates": [x, y, z]}``). Millimetres. Colour in [0, 1] (sRGB).
    The ``expression`` part is a deformation model: its mean is added to the shape mean. The
    ``*_nomouth``/face12 variants of some releases lack an expression group: that gives zero
    expression components.

BFM 2009 (MATLAB v5, or v7.3 = HDF5):
    ``shapeMU`` ``(3N, 1)`` micrometres, ``shapePC`` ``(3N, 199)`` orthonormal, ``shapeEV`` ``(199, 1)``
    standard deviations; ``texMU``/``texPC``/``texEV`` likewise in 0..255; ``tl`` ``(T, 3)`` 1-based,
    front faces clockwise; ``segbin`` ``(N, 4)`` region masks (nose, eyes, mouth, rest). No landmarks.

Colour: the stored colours are sRGB-encoded. The mean is decoded exactly,
``albedo_mean = srgb_to_linear(mean)``, and the linear model is kept linear by propagating the basis
through the derivative of the decoding at the mean, ``albedo_basis = srgb'(mean) * basis`` (first-order
Taylor expansion). This keeps colour a linear PCA model, exact at the mean and accurate for moderate
coefficients (pass ``linear_color=False`` to keep the stored sRGB values).

Winding: ``winding="auto"`` (default) orients triangles outward from the geometry itself (signed volume
of the mean shape about its centroid), which fixes BFM 2009's clockwise list and guards against
either convention being wrong in a converted file; ``"keep"`` uses the stored order, ``"flip"`` reverses
it. ``metadata["winding_flipped"]`` records what happened.
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from pathlib import Path

import numpy as np
import torch

from ..io import srgb_to_linear
from .model import NUM_LANDMARKS, MorphableModel

__all__ = [
    "BFM2009_SEGMENTS",
    "BFM_TO_IBUG68",
    "linearize_color_model",
    "load_bfm2009",
    "load_bfm2017",
    "orient_outward",
    "srgb_to_linear_derivative",
]

logger = logging.getLogger(__name__)

# BFM landmark names -> iBUG/Multi-PIE 68 indices, only where the two definitions coincide (BFM
# "left" is the subject's left, +x; iBUG 36 is the outer corner of the subject's right eye).
BFM_TO_IBUG68: dict[str, int] = {
    "center.chin.tip": 8,
    "right.eyebrow.bend.upper": 19,
    "right.eyebrow.inner_upper": 21,
    "left.eyebrow.inner_upper": 22,
    "left.eyebrow.bend.upper": 24,
    "center.nose.tip": 30,
    "right.nose.wing.tip": 31,
    "center.nose.attachement_to_philtrum": 33,
    "left.nose.wing.tip": 35,
    "right.eye.corner_outer": 36,
    "right.eye.corner_inner": 39,
    "left.eye.corner_inner": 42,
    "left.eye.corner_outer": 45,
    "right.lips.corner": 48,
    "right.lips.philtrum_ridge": 50,
    "center.lips.upper.outer": 51,
    "left.lips.philtrum_ridge": 52,
    "left.lips.corner": 54,
    "center.lips.lower.outer": 57,
    "center.lips.upper.inner": 62,
    "center.lips.lower.inner": 66,
}

BFM2009_SEGMENTS = ("nose", "eyes", "mouth", "rest")
BFM2009_UM_TO_MM = 1e-3

# Colour for models without a colour part (same skin tone as the ICT loader).
_SKIN_SRGB = (0.8, 0.62, 0.52)


# ----------------------------------------------------------------------------------------- helpers
def srgb_to_linear_derivative(x: torch.Tensor) -> torch.Tensor:
    """Derivative of the sRGB decoding curve (IEC 61966-2-1) at ``x`` (clamped to [0, 1])."""
    x = x.clamp(0.0, 1.0)
    return torch.where(
        x <= 0.04045, torch.full_like(x, 1.0 / 12.92), (2.4 / 1.055) * ((x + 0.055) / 1.055) ** 1.4
    )


def linearize_color_model(mean: torch.Tensor, basis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Turn an sRGB linear colour model into a linear-RGB one by linearising around the mean.

    Args:
        mean: ``(V, 3)`` sRGB values in [0, 1].
        basis: ``(V, 3, K)`` scaled components in sRGB units.

    Returns:
        ``(srgb_to_linear(mean), srgb'(mean)[..., None] * basis)``.
    """
    return srgb_to_linear(mean), srgb_to_linear_derivative(mean).unsqueeze(-1) * basis


def _signed_volume(vertices: torch.Tensor, faces: torch.Tensor) -> float:
    """Volume of the cones from the vertex centroid to each triangle (positive for outward winding)."""
    v = vertices.double()
    p = v[faces] - v.mean(0)
    return float(torch.linalg.det(p).sum() / 6.0)


def orient_outward(
    vertices: torch.Tensor, faces: torch.Tensor, winding: str = "auto"
) -> tuple[torch.Tensor, bool]:
    """Orient triangles of a closed head or an open face mask so their normals point outward.

    Args:
        vertices: ``(V, 3)``.
        faces: ``(F, 3)``.
        winding: ``"auto"`` decides from the signed volume about the centroid (positive = outward; for a
            face mask the centroid lies behind the surface), ``"keep"`` or ``"flip"`` force it.

    Returns:
        ``(faces, flipped)``.
    """
    if winding not in ("auto", "keep", "flip"):
        raise ValueError(f"winding: expected 'auto', 'keep' or 'flip', got {winding!r}")
    flip = winding == "flip" or (winding == "auto" and _signed_volume(vertices, faces) < 0)
    return (faces[:, [0, 2, 1]].contiguous() if flip else faces), flip


def _read_landmark_indices(landmarks, num_vertices: int) -> torch.Tensor:
    """An iBUG-68 landmark index array from an array-like or a ``.txt``/``.json``/``.npy`` file."""
    if isinstance(landmarks, (str, os.PathLike)):
        p = Path(landmarks)
        if not p.is_file():
            raise FileNotFoundError(f"landmarks: file not found: {p}")
        if p.suffix.lower() == ".npy":
            arr = np.load(p)
        elif p.suffix.lower() == ".json":
            data = json.loads(p.read_text())
            arr = np.asarray(data.get("landmarks", data) if isinstance(data, dict) else data)
        else:
            arr = np.loadtxt(p, dtype=np.int64, comments="#").reshape(-1)
    else:
        arr = np.asarray(landmarks.cpu() if isinstance(landmarks, torch.Tensor) else landmarks)
    arr = np.asarray(arr).reshape(-1)
    if arr.shape != (NUM_LANDMARKS,) or not np.all(np.equal(np.mod(arr, 1), 0)):
        raise ValueError(
            f"landmarks: expected {NUM_LANDMARKS} integer vertex indices (iBUG order, -1 = missing), "
            f"got shape {arr.shape}"
        )
    arr = arr.astype(np.int64)
    if arr.max() >= num_vertices or arr.min() < -1:
        raise ValueError(
            f"landmarks: expected indices in [0, {num_vertices}) or -1, got range [{arr.min()}, {arr.max()}]"
        )
    return torch.from_numpy(arr)


def _nearest_vertices(
    points: torch.Tensor, vertices: torch.Tensor, chunk: int = 4096
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest vertex index and distance for each of ``points`` ``(L, 3)``, chunked over vertices."""
    best_d = torch.full((points.shape[0],), float("inf"), dtype=torch.float64)
    best_i = torch.zeros(points.shape[0], dtype=torch.int64)
    p = points.double()
    for s in range(0, vertices.shape[0], chunk):
        d = torch.cdist(p, vertices[s : s + chunk].double())
        val, idx = d.min(dim=1)
        better = val < best_d
        best_d = torch.where(better, val, best_d)
        best_i = torch.where(better, idx + s, best_i)
    return best_i, best_d


def _pca_part(mean: np.ndarray, basis: np.ndarray, sd: np.ndarray, n: int, names: tuple[str, str, str]):
    """``(V, 3)`` mean and ``(V, 3, K)`` scaled basis from flat ``(3N,)``, ``(3N, K)``, ``(K,)`` arrays.

    ``names`` are the dataset names (mean, basis, deviations) used in error messages.
    """
    if mean.shape != (3 * n,):
        raise ValueError(f"{names[0]}: expected shape ({3 * n},) (3N, xyz interleaved), got {mean.shape}")
    if basis.ndim != 2 or basis.shape[0] != 3 * n:
        raise ValueError(f"{names[1]}: expected shape ({3 * n}, K), got {basis.shape}")
    if sd.shape != (basis.shape[1],):
        raise ValueError(
            f"{names[2]}: expected shape ({basis.shape[1]},) (one per basis column), got {sd.shape}"
        )
    if not (np.isfinite(sd).all() and (sd >= 0).all()):
        bad = np.flatnonzero(~(np.isfinite(sd) & (sd >= 0)))
        raise ValueError(f"{names[2]}: expected finite standard deviations >= 0, found {bad.size} "
                         "that are not "
                         f"(components {bad[:10].tolist()})")
    m = torch.from_numpy(np.ascontiguousarray(mean, dtype=np.float64)).reshape(n, 3)
    b = torch.from_numpy(np.ascontiguousarray(basis, dtype=np.float64) * sd[None, :]).reshape(n, 3, -1)
    return m, b


def _albedo(color, n: int, linear_color: bool):
    if color is None:
        skin = torch.tensor(_SKIN_SRGB, dtype=torch.float64)
        c = srgb_to_linear(skin) if linear_color else skin
        return c.expand(n, 3).clone(), torch.zeros(n, 3, 0, dtype=torch.float64)
    mean, basis = color
    return linearize_color_model(mean, basis) if linear_color else (mean, basis)


def _limit(k: int | None, total: int, what: str) -> int:
    if k is None:
        return total
    if k < 0:
        raise ValueError(f"{what}: expected a count >= 0, got {k}")
    return min(int(k), total)


def _as_model(
    name, mean, shape_basis, expr_basis, faces, albedo_mean, albedo_basis, landmarks, regions, metadata
):
    f32 = torch.float32
    return MorphableModel(
        mean=mean.to(f32),
        shape_basis=shape_basis.to(f32),
        expression_basis=expr_basis.to(f32),
        faces=faces,
        albedo_mean=albedo_mean.to(f32),
        albedo_basis=albedo_basis.to(f32),
        landmarks=landmarks,
        regions=regions,
        name=name,
        metadata=metadata,
    )


# ----------------------------------------------------------------------------------------- BFM 2017
def _h5_string(ds) -> str:
    value = ds[()]
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, str):
        return value
    arr = np.asarray(value)
    if arr.dtype.kind in "iu":
        return arr.astype(np.uint8).tobytes().decode("utf-8").rstrip("\x00")
    if arr.dtype.kind in "SO":
        return "".join(v.decode("utf-8") if isinstance(v, bytes) else str(v) for v in arr.reshape(-1))
    raise ValueError(f"{ds.name}: expected a string, got {arr.dtype} array of shape {arr.shape}")


def _read_int(f, name: str) -> int | None:
    return int(np.asarray(f[name][()]).reshape(-1)[0]) if name in f else None


def _statismo_version(f) -> tuple[int | None, int | None]:
    return _read_int(f, "version/majorVersion"), _read_int(f, "version/minorVersion")


def _read_statismo_part(f, part: str, n: int | None, k: int | None, path: Path):
    """Mean ``(N, 3)``, scaled basis ``(N, 3, K)``, noise variance and the representer of one part."""
    need = [f"{part}/model/mean", f"{part}/model/pcaBasis", f"{part}/model/pcaVariance"]
    absent = [d for d in need if d not in f]
    if absent:
        raise ValueError(f"{path}: not a BFM 2017/2019 (statismo) layout: missing {absent}")
    mean = np.asarray(f[f"{part}/model/mean"][()], dtype=np.float64).reshape(-1)
    if mean.size % 3:
        raise ValueError(f"{path}: {part}/model/mean: expected 3N values (xyz interleaved), got {mean.size}")
    n = mean.size // 3 if n is None else n
    ds = f[f"{part}/model/pcaBasis"]
    if ds.ndim != 2:
        raise ValueError(f"{path}: {part}/model/pcaBasis: expected shape (3N, K), got {ds.shape}")
    kk = _limit(k, ds.shape[1], f"num_{part}")
    basis = np.asarray(ds[:, :kk], dtype=np.float64)
    var = np.asarray(f[f"{part}/model/pcaVariance"][()], dtype=np.float64).reshape(-1)
    if var.shape != (ds.shape[1],):
        raise ValueError(
            f"{path}: {part}/model/pcaVariance: expected shape ({ds.shape[1]},) to match pcaBasis "
            f"{ds.shape}, got {var.shape}"
        )
    var = var[:kk]
    major, minor = _statismo_version(f)
    if (major, minor) == (0, 8):
        # statismo 0.8 stored U * sqrt(lambda): the columns are scaled already.
        sd = np.ones_like(var)
    else:
        # PCA round-off can leave tiny negative variances (clipped to 0); a real negative one is a broken
        # file.
        bad = var < -1e-6 * max(float(np.abs(var).max(initial=0.0)), 1e-30)
        if bad.any() or not np.isfinite(var).all():
            raise ValueError(f"{path}: {part}/model/pcaVariance: expected finite variances >= 0, found "
                             f"{int(bad.sum())} negative (components "
                             f"{np.flatnonzero(bad)[:10].tolist()}, min "
                             f"{float(var.min()):.4g}) and {int((~np.isfinite(var)).sum())} non-finite")
        sd = np.sqrt(np.clip(var, 0.0, None))
        if kk and basis.shape[0] == 3 * n:
            norms = np.linalg.norm(basis[:, : min(kk, 4)], axis=0)
            if not np.allclose(norms, 1.0, atol=1e-2):
                warnings.warn(
                    f"{path}: {part}/model/pcaBasis columns have norms {np.round(norms, 4).tolist()}, not 1 "
                    f"(statismo version {major}.{minor}); they are scaled by sqrt(pcaVariance) as "
                    "orthonormal columns would be",
                    stacklevel=3,
                )
    m, b = _pca_part(
        mean, basis, sd, n, tuple(f"{path}: {part}/model/{d}" for d in ("mean", "pcaBasis", "pcaVariance"))
    )
    noise = (
        float(np.asarray(f[f"{part}/model/noiseVariance"][()]).reshape(-1)[0])
        if f"{part}/model/noiseVariance" in f
        else None
    )
    return m, b, noise, ds.shape[1]


def _read_statismo_faces(f, n: int, path: Path) -> torch.Tensor:
    """The ``(T, 3)`` triangles of ``shape/representer/cells``, checked against ``n`` vertices."""
    if "shape/representer/points" in f:
        pts = f["shape/representer/points"]
        if pts.shape != (3, n):
            raise ValueError(f"{path}: shape/representer/points: expected shape (3, {n}), got {pts.shape}")
    cells = np.asarray(f["shape/representer/cells"][()])
    if cells.ndim != 2 or cells.shape[0] != 3:
        raise ValueError(
            f"{path}: shape/representer/cells: expected shape (3, T) (0-based triangles), got {cells.shape}"
        )
    faces = torch.from_numpy(cells.T.astype(np.int64))
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= n):
        raise ValueError(
            f"{path}: shape/representer/cells: expected 0-based indices in [0, {n}), "
            f"got [{int(faces.min())}, {int(faces.max())}]"
        )
    return faces


def _statismo_landmarks(lm_json: str | None, shape_mean: torch.Tensor, max_distance: float, path: Path):
    """``(iBUG-68 indices (68,), {name: vertex}, dropped names)`` from ``metadata/landmarks/json``: each
    named point's nearest vertex, unless it is farther than ``max_distance`` mm from the mesh."""
    lms = torch.full((NUM_LANDMARKS,), -1, dtype=torch.int64)
    named: dict[str, int] = {}
    dropped: list[str] = []
    if lm_json is None:
        return lms, named, dropped
    try:
        entries = json.loads(lm_json)
        pts = torch.tensor([e["coordinates"] for e in entries], dtype=torch.float64).reshape(-1, 3)
        names = [str(e["id"]) for e in entries]
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(
            f"{path}: metadata/landmarks/json: expected a JSON list of "
            f"{{'id': name, 'coordinates': [x, y, z]}} ({exc})"
        ) from exc
    if names:
        idx, dist = _nearest_vertices(pts, shape_mean)
        for name, i, d in zip(names, idx.tolist(), dist.tolist()):
            if d > max_distance:
                dropped.append(name)
                continue
            named[name] = i
            if name in BFM_TO_IBUG68:
                lms[BFM_TO_IBUG68[name]] = i
    if dropped:
        logger.info("%s: landmarks farther than %.1f mm from the mesh dropped: %s", path, max_distance,
                    dropped)
    return lms, named, dropped


def load_bfm2017(
    path: str | os.PathLike,
    landmarks=None,
    linear_color: bool = True,
    winding: str = "auto",
    num_shape: int | None = None,
    num_expression: int | None = None,
    num_color: int | None = None,
    landmark_max_distance: float = 10.0,
) -> MorphableModel:
    """Load a Basel Face Model 2017 or 2019 ``.h5`` (statismo layout) as a :class:`MorphableModel`.

    Args:
        path: e.g. ``model2017-1_bfm_nomouth.h5``, ``model2017-1_face12_nomouth.h5``,
            ``model2019_fullHead.h5``.
        landmarks: iBUG-68 vertex indices (array-like or a ``.txt``/``.json``/``.npy`` file, -1 for
            missing) overriding those derived from ``metadata/landmarks/json``.
        linear_color: convert the sRGB colour model to linear RGB (see the module docstring).
        winding: ``"auto"``, ``"keep"`` or ``"flip"`` (see :func:`orient_outward`).
        num_shape, num_expression, num_color: keep only the leading components (saves memory).
        landmark_max_distance: named landmarks farther than this (mm) from every vertex are dropped
            (e.g. ear landmarks of a face-only crop).

    Returns:
        The model (float32, mm). ``metadata["landmark_vertices"]`` maps every BFM landmark name to its
        nearest vertex; those in :data:`BFM_TO_IBUG68` fill ``landmarks``, the rest stay -1.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not in the statismo layout (missing datasets, mismatched shapes).

    Example:
        >>> model = load_bfm2017("model2017-1_bfm_nomouth.h5")  # doctest: +SKIP
        >>> model.num_shape, model.num_expression, model.num_color  # doctest: +SKIP
        (199, 100, 199)
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"BFM 2017/2019 file not found: {path}")
    import h5py  # lazy here and below: h5py and scipy.io add ~1 s to every model import, for BFM files only

    if not h5py.is_hdf5(path):
        raise ValueError(f"{path}: not an HDF5 file; expected a BFM 2017/2019 .h5 (statismo layout)")
    with h5py.File(path, "r") as f:
        if "shape" not in f:
            raise ValueError(
                f"{path}: not a BFM 2017/2019 (statismo) layout: no 'shape' group (found {list(f.keys())})"
            )
        if "shape/representer/cells" not in f:
            raise ValueError(
                f"{path}: not a BFM 2017/2019 (statismo) layout: missing shape/representer/cells (3, T)"
            )
        shape_mean, shape_basis, shape_noise, shape_total = _read_statismo_part(
            f, "shape", None, num_shape, path
        )
        n = shape_mean.shape[0]
        faces = _read_statismo_faces(f, n, path)

        parts_found = ["shape"]
        expr_mean = torch.zeros(n, 3, dtype=torch.float64)
        expr_basis = torch.zeros(n, 3, 0, dtype=torch.float64)
        expr_noise = None
        if "expression" in f:
            expr_mean, expr_basis, expr_noise, _ = _read_statismo_part(
                f, "expression", n, num_expression, path
            )
            parts_found.append("expression")
        color = None
        color_noise = None
        if "color" in f:
            c_mean, c_basis, color_noise, _ = _read_statismo_part(f, "color", n, num_color, path)
            color = (c_mean, c_basis)
            parts_found.append("color")
            if float(c_mean.max()) > 1.5:
                warnings.warn(
                    f"{path}: colour mean exceeds 1 (max {float(c_mean.max()):.3g}); "
                    "expected values in [0, 1]",
                    stacklevel=2,
                )
        lm_json = _h5_string(f["metadata/landmarks/json"]) if "metadata/landmarks/json" in f else None
        major, minor = _statismo_version(f)
        version = None if major is None else f"{major}.{minor}"

    mean = shape_mean + expr_mean
    faces, flipped = orient_outward(mean, faces, winding)
    albedo_mean, albedo_basis = _albedo(color, n, linear_color)

    lms, named, dropped = _statismo_landmarks(lm_json, shape_mean, landmark_max_distance, path)
    if landmarks is not None:
        lms = _read_landmark_indices(landmarks, n)

    metadata = {
        "format": "bfm2017",
        "source": str(path),
        "units": "mm",
        "statismo_version": version,
        "parts": parts_found,
        "num_shape_total": shape_total,
        "noise_variance": {"shape": shape_noise, "expression": expr_noise, "color": color_noise},
        "winding_flipped": flipped,
        "color_space": "linear (sRGB decoded, basis linearised at the mean)"
        if linear_color
        else "sRGB as stored",
        "landmark_vertices": named,
        "landmarks_dropped": dropped,
        "landmarks_source": "argument" if landmarks is not None else "metadata/landmarks/json",
    }
    if "expression" not in parts_found:
        logger.info("%s: no expression group; the model has zero expression components", path)
    return _as_model(
        "bfm2017", mean, shape_basis, expr_basis, faces, albedo_mean, albedo_basis, lms, {}, metadata
    )


# ----------------------------------------------------------------------------------------- BFM 2009
_BFM2009_VARS = ("shapeMU", "shapePC", "shapeEV", "texMU", "texPC", "texEV", "tl", "segbin")


def _read_mat(path: Path, num_shape: int | None, num_color: int | None) -> dict[str, np.ndarray]:
    import h5py
    import scipy.io

    out: dict[str, np.ndarray] = {}
    if h5py.is_hdf5(path):
        # MATLAB v7.3: HDF5 with every array stored transposed (column-major on disk).
        with h5py.File(path, "r") as f:
            for name in _BFM2009_VARS:
                if name not in f:
                    continue
                ds = f[name]
                if name in ("shapePC", "texPC") and ds.ndim == 2:
                    k = num_shape if name == "shapePC" else num_color
                    kk = ds.shape[0] if k is None else min(int(k), ds.shape[0])
                    out[name] = np.asarray(ds[:kk, :]).T
                else:
                    out[name] = np.asarray(ds[()]).T
        return out

    try:
        data = scipy.io.loadmat(str(path), variable_names=list(_BFM2009_VARS))
    except (ValueError, NotImplementedError, TypeError, scipy.io.matlab.MatReadError) as exc:
        raise ValueError(f"{path}: cannot read as a MATLAB .mat file ({exc})") from exc
    return {k: np.asarray(v) for k, v in data.items() if k in _BFM2009_VARS}


def _column(x: np.ndarray, name: str, path: Path) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim == 2 and 1 in x.shape:
        return x.reshape(-1)
    if x.ndim == 1:
        return x
    raise ValueError(f"{path}: {name}: expected a column vector (n, 1), got shape {x.shape}")


def _bfm2009_triangles(tl, n: int, path: Path) -> torch.Tensor:
    """``tl`` (1-based ``(T, 3)``) as 0-based int64 triangles, checked against ``n`` vertices."""
    tl = np.asarray(tl)
    if tl.ndim != 2 or tl.shape[1] != 3:
        raise ValueError(f"{path}: tl: expected shape (T, 3) (1-based triangles), got {tl.shape}")
    if not np.all(np.equal(np.mod(tl, 1), 0)):
        raise ValueError(f"{path}: tl: expected integer vertex indices")
    tl = tl.astype(np.int64) - 1
    if tl.size and (tl.min() < 0 or tl.max() >= n):
        raise ValueError(
            f"{path}: tl: expected 1-based indices in [1, {n}], got [{tl.min() + 1}, {tl.max() + 1}]"
        )
    return torch.from_numpy(tl)


def _bfm2009_color(d: dict, n: int, num_color: int | None, path: Path):
    """The colour PCA ``(mean, basis)`` in [0, 1] from ``texMU``/``texPC``/``texEV`` (``None`` if absent)."""
    if not all(x in d for x in ("texMU", "texPC", "texEV")):
        return None
    tmu = _column(d["texMU"], "texMU", path).astype(np.float64) / 255.0
    tpc = np.asarray(d["texPC"])
    tev = _column(d["texEV"], "texEV", path).astype(np.float64) / 255.0
    kc = _limit(num_color, tpc.shape[1] if tpc.ndim == 2 else 0, "num_color")
    if tev.size < kc:
        raise ValueError(f"{path}: texEV: expected {tpc.shape[1]} standard deviations, got {tev.size}")
    return _pca_part(tmu, tpc[:, :kc] if tpc.ndim == 2 else tpc, tev[:kc], n,
                     (f"{path}: texMU", f"{path}: texPC", f"{path}: texEV"))


def _bfm2009_regions(segbin, n: int, path: Path) -> dict[str, torch.Tensor]:
    """The four ``segbin`` segments (nose, eyes, mouth, rest) as vertex masks; either orientation."""
    seg = np.asarray(segbin)
    if seg.shape == (len(BFM2009_SEGMENTS), n) and n != len(BFM2009_SEGMENTS):
        seg = seg.T
    if seg.shape != (n, len(BFM2009_SEGMENTS)):
        raise ValueError(
            f"{path}: segbin: expected shape ({n}, {len(BFM2009_SEGMENTS)}) (nose, eyes, mouth, rest), "
            f"got {seg.shape}"
        )
    return {name: torch.from_numpy(seg[:, i] != 0) for i, name in enumerate(BFM2009_SEGMENTS)}


def load_bfm2009(
    path: str | os.PathLike,
    landmarks=None,
    linear_color: bool = True,
    winding: str = "auto",
    num_shape: int | None = None,
    num_color: int | None = None,
) -> MorphableModel:
    """Load the Basel Face Model 2009 (``PublicMM1/01_MorphableModel.mat``) as a :class:`MorphableModel`.

    Args:
        path: the ``.mat`` file (MATLAB v5 via scipy, or v7.3/HDF5 via h5py).
        landmarks: iBUG-68 vertex indices (array-like or a ``.txt``/``.json``/``.npy`` file, -1 for
            missing); the file has none, so without this every landmark is -1.
        linear_color: convert the sRGB colour model to linear RGB (see the module docstring).
        winding: ``"auto"``, ``"keep"`` or ``"flip"`` (see :func:`orient_outward`; the stored list is
            clockwise, which ``"auto"`` detects and flips).
        num_shape, num_color: keep only the leading components.

    Returns:
        The model (float32, mm), no expression components, regions ``nose``, ``eyes``, ``mouth``,
        ``rest`` from ``segbin`` when present.

    Raises:
        FileNotFoundError: no such file.
        ValueError: missing variables or mismatched shapes.

    Example:
        >>> model = load_bfm2009("PublicMM1/01_MorphableModel.mat")  # doctest: +SKIP
        >>> model.num_vertices, model.num_faces, model.num_shape  # doctest: +SKIP
        (53490, 106466, 199)
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"BFM 2009 file not found: {path}")
    d = _read_mat(path, num_shape, num_color)
    absent = [k for k in ("shapeMU", "shapePC", "shapeEV", "tl") if k not in d]
    if absent:
        raise ValueError(
            f"{path}: not a BFM 2009 01_MorphableModel.mat layout: missing {absent} (found {sorted(d)})"
        )
    mu = _column(d["shapeMU"], "shapeMU", path).astype(np.float64)
    if mu.size % 3:
        raise ValueError(f"{path}: shapeMU: expected 3N values (xyz interleaved), got {mu.size}")
    n = mu.size // 3
    pc = np.asarray(d["shapePC"])
    if pc.ndim != 2 or pc.shape[0] != 3 * n:
        raise ValueError(f"{path}: shapePC: expected shape ({3 * n}, K), got {pc.shape}")
    ev = _column(d["shapeEV"], "shapeEV", path).astype(np.float64)
    k = _limit(num_shape, pc.shape[1], "num_shape")
    if ev.size < k:
        raise ValueError(
            f"{path}: shapeEV: expected {pc.shape[1]} standard deviations (one per shapePC column), "
            f"got {ev.size}"
        )
    total_shape = ev.size
    # Micrometres -> millimetres: the mean and the standard deviations scale, the orthonormal basis not.
    mean, shape_basis = _pca_part(
        mu * BFM2009_UM_TO_MM,
        pc[:, :k],
        ev[:k] * BFM2009_UM_TO_MM,
        n,
        (f"{path}: shapeMU", f"{path}: shapePC", f"{path}: shapeEV"),
    )

    faces, flipped = orient_outward(mean, _bfm2009_triangles(d["tl"], n, path), winding)
    color = _bfm2009_color(d, n, num_color, path)
    albedo_mean, albedo_basis = _albedo(color, n, linear_color)
    regions = _bfm2009_regions(d["segbin"], n, path) if "segbin" in d else {}

    lms = (
        _read_landmark_indices(landmarks, n)
        if landmarks is not None
        else torch.full((NUM_LANDMARKS,), -1, dtype=torch.int64)
    )
    metadata = {
        "format": "bfm2009",
        "source": str(path),
        "units": "mm",
        "source_units": "um",
        "scale_to_mm": BFM2009_UM_TO_MM,
        "num_shape_total": total_shape,
        "winding_flipped": flipped,
        "color_space": "linear (sRGB decoded, basis linearised at the mean)"
        if linear_color
        else "sRGB as stored",
        "has_color": color is not None,
        "landmarks_source": "argument" if landmarks is not None else "none",
    }
    return _as_model(
        "bfm2009",
        mean,
        shape_basis,
        torch.zeros(n, 3, 0, dtype=torch.float64),
        faces,
        albedo_mean,
        albedo_basis,
        lms,
        regions,
        metadata,
    )
