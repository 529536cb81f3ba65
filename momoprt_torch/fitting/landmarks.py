"""68-point iBUG landmarks: index groups, pixel conventions, JSON and ``.pts`` files.

Pixel conventions (``convention=``), all with ``x`` right, ``y`` down, origin at the top-left:

* ``"center"`` (this package, the renderer's camera): continuous coordinates with the top-left pixel
  spanning ``[0, 1] x [0, 1]``, so pixel ``(u, v)`` has its centre at ``(u + 0.5, v + 0.5)``.
* ``"index0"``: 0-based pixel indices, pixel ``(u, v)`` centred at ``(u, v)`` (OpenCV, dlib, menpo,
  face-alignment).
* ``"index1"``: 1-based pixel indices, pixel ``(u, v)`` centred at ``(u + 1, v + 1)`` (Matlab). The iBUG
  ``.pts`` files of 300-W / Multi-PIE / LFPW / HELEN / AFW use it: menpo's reference importer documents
  that "PTS landmarks are 1-based ... landmarks on a 480x480 image are in the range [1-480]" and
  subtracts 1 to get 0-based indices. Hence ``center = pts - 0.5``.

Readers return ``(points (L, 2), visible (L,))`` in the ``"center"`` convention; missing points are NaN
with ``visible`` False.

JSON layouts read by :func:`read_landmarks`: a list of ``[x, y]`` (``null`` for a missing point), or a
dict with the list under ``"landmarks"`` or ``"points"``, optionally ``"visible"`` (list of bools) and
``"convention"`` (one of the names above; default ``"center"``, what :func:`write_landmarks` writes).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from pathlib import Path

import torch

from ..checks import check_shape

__all__ = [
    "CONVENTIONS",
    "IBUG_68_AGGREGATES",
    "IBUG_68_GROUPS",
    "MIN_LANDMARK_EXTENT",
    "NUM_IBUG_LANDMARKS",
    "LandmarkError",
    "LandmarkFileError",
    "check_landmarks",
    "convert_landmark_convention",
    "landmark_face_mask",
    "landmark_group_indices",
    "landmark_group_mask",
    "landmarks_in_image",
    "read_landmarks",
    "read_landmarks_json",
    "read_pts",
    "write_landmarks",
    "write_landmarks_json",
    "write_pts",
]

NUM_IBUG_LANDMARKS = 68

# 0-based index ranges of the iBUG 68-point markup. Left/right are the subject's: the subject's right
# eye (36-41) appears on the left of a frontal image.
IBUG_68_GROUPS: dict[str, tuple[int, ...]] = {
    "jaw": tuple(range(17)),
    "right_brow": tuple(range(17, 22)),
    "left_brow": tuple(range(22, 27)),
    "nose_bridge": tuple(range(27, 31)),
    "nose_lower": tuple(range(31, 36)),
    "right_eye": tuple(range(36, 42)),
    "left_eye": tuple(range(42, 48)),
    "outer_lips": tuple(range(48, 60)),
    "inner_lips": tuple(range(60, 68)),
}
IBUG_68_AGGREGATES: dict[str, tuple[str, ...]] = {
    "brows": ("right_brow", "left_brow"),
    "nose": ("nose_bridge", "nose_lower"),
    "eyes": ("right_eye", "left_eye"),
    "lips": ("outer_lips", "inner_lips"),
    "mouth": ("outer_lips", "inner_lips"),
    # The inner face: everything but the contour, whose 2D points slide along the silhouette.
    "inner": (
        "right_brow",
        "left_brow",
        "nose_bridge",
        "nose_lower",
        "right_eye",
        "left_eye",
        "outer_lips",
        "inner_lips",
    ),
    "all": tuple(IBUG_68_GROUPS),
}

# Offset added to a convention's coordinates to get "center" coordinates.
CONVENTIONS: dict[str, float] = {"center": 0.0, "index0": 0.5, "index1": -0.5}


class LandmarkFileError(ValueError):
    """A landmark file is malformed (the message names the file and, where possible, the line)."""


class LandmarkError(ValueError):
    """Target landmarks that cannot place a face: collapsed to a point or all outside the image (what a
    failed detector gives), or a pose solve that does not put the face in front of the camera."""


#: Smallest extent of usable target landmarks, as a fraction of the image's smaller side.
MIN_LANDMARK_EXTENT = 0.02


def landmark_group_indices(groups: str | Iterable[str]) -> list[int]:
    """Sorted unique 0-based indices of iBUG groups or aggregates (``"eyes"``, ``"inner"``, ...)."""
    names = [groups] if isinstance(groups, str) else list(groups)
    out: set[int] = set()
    for name in names:
        if name in IBUG_68_GROUPS:
            out.update(IBUG_68_GROUPS[name])
        elif name in IBUG_68_AGGREGATES:
            for g in IBUG_68_AGGREGATES[name]:
                out.update(IBUG_68_GROUPS[g])
        else:
            known = sorted(IBUG_68_GROUPS) + sorted(IBUG_68_AGGREGATES)
            raise ValueError(f"landmark group: expected one of {known}, got {name!r}")
    return sorted(out)


def landmark_group_mask(
    groups: str | Iterable[str], device: torch.device | str | None = None
) -> torch.Tensor:
    """``(68,)`` bool mask selecting iBUG groups, e.g. ``landmark_group_mask(["eyes", "nose"])``."""
    mask = torch.zeros(NUM_IBUG_LANDMARKS, dtype=torch.bool, device=device)
    mask[landmark_group_indices(groups)] = True
    return mask


def _offset(convention: str) -> float:
    if convention not in CONVENTIONS:
        raise ValueError(f"convention: expected one of {sorted(CONVENTIONS)}, got {convention!r}")
    return CONVENTIONS[convention]


def convert_landmark_convention(points: torch.Tensor, src: str, dst: str = "center") -> torch.Tensor:
    """Shift ``(..., 2)`` pixel coordinates from convention ``src`` to ``dst`` (see module docstring)."""
    check_shape(points, ("...", 2), "points")
    return points + (_offset(src) - _offset(dst))


def landmarks_in_image(points: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """``(...,)`` bool: finite ``"center"``-convention points inside ``[0, W] x [0, H]``.

    Args:
        points: ``(..., 2)`` as ``(x, y)``.
        image_size: ``(H, W)``.
    """
    check_shape(points, ("...", 2), "points")
    h, w = image_size
    x, y = points[..., 0], points[..., 1]
    finite = torch.isfinite(points).all(-1)
    return finite & (x >= 0) & (x <= w) & (y >= 0) & (y <= h)


def check_landmarks(
    points: torch.Tensor,
    image_size: tuple[int, int],
    visible: torch.Tensor | None = None,
    name: str = "landmarks",
    min_points: int = 4,
) -> torch.Tensor:
    """Usable target landmarks (finite, visible, inside the image), or a :class:`LandmarkError` for a set
    that cannot place a face.

    A set with no finite visible point is "no landmarks" and passes (all False). Otherwise at least
    ``min_points`` must lie inside the image and span at least :data:`MIN_LANDMARK_EXTENT` of its smaller
    side: all-zero or collapsed points, or points of another image, would send the pose far away.

    Args:
        points: ``(..., N, 2)`` ``"center"``-convention pixels.
        image_size: ``(H, W)``.
        visible: ``(..., N)`` bool (broadcast against the points), or ``None``.
        name: the argument name used in errors.
        min_points: usable points needed (4 for a pose).

    Returns:
        ``(..., N)`` bool.
    """
    check_shape(points, ("...", "N", 2), name)
    given = torch.isfinite(points).all(-1)
    if visible is not None:
        check_shape(visible, ("...", points.shape[-2]), f"{name}_visible")
        given = given & visible.to(given.device).bool()
    ok = given & landmarks_in_image(points, image_size)
    h, w = image_size
    big = torch.tensor(float("inf"), dtype=points.dtype, device=points.device)
    p = points.detach()
    lo = torch.where(ok[..., None], p, big).amin(-2)
    hi = torch.where(ok[..., None], p, -big).amax(-2)
    extent = (hi - lo).amax(-1)  # (...,): -inf where nothing is usable
    count = ok.sum(-1)
    need = min_points if min_points else 1
    bad = (given.any(-1) & ((count < need) | ~(extent >= MIN_LANDMARK_EXTENT * min(h, w))))
    if bool(bad.any()):
        i = tuple(int(j) for j in torch.nonzero(bad)[0])
        at = f"{name}[{', '.join(map(str, i))}]" if i else name
        n_given, n_ok = int(given[i].sum()), int(count[i])
        if n_ok < need:
            raise LandmarkError(
                f"{at}: {n_ok} of the {n_given} given points lie inside the {w}x{h} image, need at least "
                f"{need} to place the face; are they pixels of this image (after any crop or resize)?")
        raise LandmarkError(
            f"{at}: the {n_ok} points inside the image span {float(extent[i]):.3g} px, less than "
            f"{MIN_LANDMARK_EXTENT:g} of the image's smaller side ({min(h, w)} px): collapsed "
            "landmarks, as a "
            "failed detector gives; check the landmark file or the detection")
    return ok


def _finish(
    coords: list[list[float] | None],
    visible: list[bool] | None,
    convention: str,
    num_points: int | None,
    dtype: torch.dtype,
    path: str,
) -> tuple[torch.Tensor, torch.Tensor]:
    if num_points is not None and len(coords) != num_points:
        raise LandmarkFileError(f"{path}: expected {num_points} landmarks, found {len(coords)}")
    nan = float("nan")
    pts = torch.tensor([c if c is not None else [nan, nan] for c in coords], dtype=torch.float64).reshape(
        -1, 2
    )
    vis = torch.isfinite(pts).all(-1)
    if visible is not None:
        if len(visible) != len(coords):
            raise LandmarkFileError(
                f"{path}: 'visible' has {len(visible)} entries for {len(coords)} landmarks"
            )
        vis = vis & torch.tensor([bool(v) for v in visible], dtype=torch.bool).reshape(-1)
    pts = convert_landmark_convention(pts, convention, "center")
    pts = torch.where(vis[:, None], pts, torch.full_like(pts, nan))
    return pts.to(dtype), vis


def read_pts(
    path: str | os.PathLike,
    num_points: int | None = NUM_IBUG_LANDMARKS,
    convention: str = "index1",
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Read an iBUG ``.pts`` file (``version: 1``, ``n_points: N``, ``{`` one ``x y`` per line ``}``).

    Args:
        path: the file.
        num_points: expected number of points (``None``: any).
        convention: pixel convention of the file; iBUG files are ``"index1"``.
        dtype: output dtype.

    Returns:
        ``points (N, 2)`` in the ``"center"`` convention (NaN where the file has ``nan``) and
        ``visible (N,)`` bool.

    Raises:
        FileNotFoundError: no such file.
        LandmarkFileError: malformed header, braces, coordinates or point count.
    """
    path = str(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"landmark file not found: {path}")
    with open(path, encoding="utf-8") as f:
        lines = [ln.strip() for ln in f.read().splitlines()]
    header: dict[str, str] = {}
    i = 0
    while i < len(lines) and lines[i] != "{":
        ln = lines[i]
        if ln and not ln.startswith("#"):
            if ":" not in ln:
                raise LandmarkFileError(
                    f"{path}:{i + 1}: expected a 'key: value' header line or '{{' opening the point "
                    f"list, got {ln!r}"
                )
            key, value = ln.split(":", 1)
            header[key.strip().lower()] = value.strip()
        i += 1
    if i == len(lines):
        raise LandmarkFileError(f"{path}: expected '{{' opening the point list")
    if header.get("version", "1") not in ("1", "1.0"):
        raise LandmarkFileError(f"{path}: expected 'version: 1', got version {header['version']!r}")
    if "n_points" not in header:
        raise LandmarkFileError(f"{path}: expected an 'n_points:' header line")
    try:
        n_header = int(header["n_points"])
    except ValueError:
        raise LandmarkFileError(
            f"{path}: n_points: expected an integer, got {header['n_points']!r}"
        ) from None
    coords: list[list[float] | None] = []
    closed = False
    for j in range(i + 1, len(lines)):
        ln = lines[j]
        if not ln:
            continue
        if ln == "}":
            closed = True
            break
        parts = ln.split()
        if len(parts) != 2:
            raise LandmarkFileError(f"{path}:{j + 1}: expected two coordinates 'x y', got {ln!r}")
        try:
            xy = [float(parts[0]), float(parts[1])]
        except ValueError:
            raise LandmarkFileError(f"{path}:{j + 1}: expected numbers 'x y', got {ln!r}") from None
        coords.append(xy if all(math.isfinite(v) for v in xy) else None)
    if not closed:
        raise LandmarkFileError(f"{path}: expected '}}' closing the point list")
    if len(coords) != n_header:
        raise LandmarkFileError(
            f"{path}: header says n_points: {n_header} but the file lists {len(coords)} points"
        )
    return _finish(coords, None, convention, num_points, dtype, path)


def _parse_point(p, path: str, index: int) -> list[float] | None:
    if p is None:
        return None
    if isinstance(p, dict):
        if "x" not in p or "y" not in p:
            raise LandmarkFileError(
                f"{path}: landmark {index}: expected [x, y], {{'x':, 'y':}} or null, got {p!r}"
            )
        p = [p["x"], p["y"]]
    if not isinstance(p, (list, tuple)) or len(p) != 2:
        raise LandmarkFileError(f"{path}: landmark {index}: expected [x, y] or null, got {p!r}")
    if p[0] is None or p[1] is None:
        return None
    try:
        xy = [float(p[0]), float(p[1])]
    except (TypeError, ValueError):
        raise LandmarkFileError(f"{path}: landmark {index}: expected numbers, got {p!r}") from None
    return xy if all(math.isfinite(v) for v in xy) else None


def read_landmarks_json(
    path: str | os.PathLike,
    num_points: int | None = NUM_IBUG_LANDMARKS,
    convention: str | None = None,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Read landmarks from JSON (layouts in the module docstring).

    Args:
        path: the file.
        num_points: expected number of points (``None``: any).
        convention: pixel convention of the file; ``None`` uses the file's ``"convention"`` key, else
            ``"center"``. An explicit value must agree with the file's key if it has one.
        dtype: output dtype.

    Returns:
        ``points (N, 2)`` in the ``"center"`` convention (NaN where missing) and ``visible (N,)``.
    """
    path = str(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"landmark file not found: {path}")
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise LandmarkFileError(f"{path}: not valid JSON: {e}") from None
    visible = None
    file_convention = None
    if isinstance(data, dict):
        key = next((k for k in ("landmarks", "points") if k in data), None)
        if key is None:
            raise LandmarkFileError(
                f"{path}: expected a list of [x, y] or a dict with 'landmarks' or 'points', "
                f"got keys {sorted(data)}"
            )
        visible = data.get("visible", data.get("visibility"))
        file_convention = data.get("convention")
        data = data[key]
    if not isinstance(data, list):
        raise LandmarkFileError(f"{path}: expected a list of [x, y] landmarks, got {type(data).__name__}")
    if file_convention is not None and convention is not None and file_convention != convention:
        raise LandmarkFileError(
            f"{path}: file declares convention {file_convention!r}, caller asked for {convention!r}"
        )
    conv = convention or file_convention or "center"
    _offset(conv)
    if visible is not None and not isinstance(visible, list):
        raise LandmarkFileError(f"{path}: 'visible' must be a list of booleans")
    coords = [_parse_point(p, path, i) for i, p in enumerate(data)]
    return _finish(coords, visible, conv, num_points, dtype, path)


def read_landmarks(
    path: str | os.PathLike,
    num_points: int | None = NUM_IBUG_LANDMARKS,
    convention: str | None = None,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Read a landmark file by extension: ``.pts`` (iBUG, default ``"index1"``) or ``.json``.

    Returns:
        ``points (N, 2)`` float in the ``"center"`` pixel convention (NaN where missing) and
        ``visible (N,)`` bool.

    Example:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "lm.json")
        >>> _ = open(p, "w").write('[[10.5, 20.5], null]')
        >>> pts, vis = read_landmarks(p, num_points=2)
        >>> pts[0].tolist(), vis.tolist()
        ([10.5, 20.5], [True, False])
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".pts":
        return read_pts(path, num_points, convention or "index1", dtype)
    if suffix == ".json":
        return read_landmarks_json(path, num_points, convention, dtype)
    raise ValueError(f"landmark file: expected a .pts or .json file, got {str(path)!r}")


def _prepare(points: torch.Tensor, visible: torch.Tensor | None, convention: str) -> tuple[list, list[bool]]:
    check_shape(points, (None, 2), "points")
    pts = points.detach().to("cpu", torch.float64)
    vis = torch.isfinite(pts).all(-1)
    if visible is not None:
        check_shape(visible, (pts.shape[0],), "visible")
        vis = vis & visible.detach().to("cpu").bool()
    pts = convert_landmark_convention(pts, "center", convention)
    return pts.tolist(), vis.tolist()


def write_pts(
    path: str | os.PathLike,
    points: torch.Tensor,
    visible: torch.Tensor | None = None,
    convention: str = "index1",
) -> Path:
    """Write ``"center"``-convention ``points (N, 2)`` as an iBUG ``.pts`` file (1-based by default).

    The format has no notion of a missing point: invisible or NaN points are written as ``nan nan``,
    which :func:`read_pts` reads back as missing.
    """
    pts, vis = _prepare(points, visible, convention)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = "\n".join(f"{x:.6f} {y:.6f}" if v else "nan nan" for (x, y), v in zip(pts, vis))
    path.write_text(f"version: 1\nn_points: {len(pts)}\n{{\n{body}\n}}\n", encoding="utf-8")
    return path


def write_landmarks_json(
    path: str | os.PathLike,
    points: torch.Tensor,
    visible: torch.Tensor | None = None,
    convention: str = "center",
) -> Path:
    """Write ``"center"``-convention ``points (N, 2)`` as JSON (``null`` for missing points)."""
    pts, vis = _prepare(points, visible, convention)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"convention": convention, "landmarks": [p if v else None for p, v in zip(pts, vis)]}
    path.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    return path


def write_landmarks(
    path: str | os.PathLike,
    points: torch.Tensor,
    visible: torch.Tensor | None = None,
    convention: str | None = None,
) -> Path:
    """Write by extension (``.pts`` or ``.json``), inverse of :func:`read_landmarks`."""
    suffix = Path(path).suffix.lower()
    if suffix == ".pts":
        return write_pts(path, points, visible, convention or "index1")
    if suffix == ".json":
        return write_landmarks_json(path, points, visible, convention or "center")
    raise ValueError(f"landmark file: expected a .pts or .json file, got {str(path)!r}")


# --------------------------------------------------------------------------------------------- image masks
def _cross(o, a, b) -> float:
    """The z component of ``(a - o) x (b - o)``: positive for a counter-clockwise turn."""
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _convex_hull(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Andrew's monotone chain; counter-clockwise in a y-up frame (clockwise as seen in the image)."""
    pts = sorted(set(points))
    if len(pts) <= 2:
        return pts

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and _cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and _cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


def _polygon_inside(poly: torch.Tensor, x: torch.Tensor, y: torch.Tensor,
                    margin: float = 0.0) -> torch.Tensor:
    """Even-odd point-in-polygon for pixel centres ``(x, y)`` (vectorised over pixels, a loop over the
    polygon's edges), grown by ``margin`` pixels (distance to the outline)."""
    inside = torch.zeros_like(x, dtype=torch.bool)
    near = torch.zeros_like(inside)
    n = poly.shape[0]
    for i in range(n):
        (x0, y0), (x1, y1) = poly[i].tolist(), poly[(i + 1) % n].tolist()
        crosses = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / (y1 - y0 + 1e-12) + x0)
        inside ^= crosses
        if margin > 0:
            dx, dy = x1 - x0, y1 - y0
            t = (((x - x0) * dx + (y - y0) * dy) / max(dx * dx + dy * dy, 1e-12)).clamp(0, 1)
            near |= (x - x0 - t * dx).square() + (y - y0 - t * dy).square() <= margin * margin
    return inside | near


def landmark_face_mask(
    landmarks: torch.Tensor,
    visible: torch.Tensor | None,
    height: int,
    width: int,
    hole_margin: float = 1.5,
    forehead: float = 0.0,
) -> torch.Tensor:
    """A face (skin) mask of an image from its 68 iBUG landmarks alone: ``(H, W)`` bool.

    The convex hull of the visible contour and brow points (0-26), grown upward by ``forehead`` times the
    brow-to-chin height (0: up to the brows), minus the eye openings (36-41, 42-47) and the inner mouth
    (60-67), each grown by ``hole_margin`` pixels. Pixels are tested at their centres (``"center"``
    convention). What a fit may use as the target's face region when no segmentation is given.

    Raises:
        ValueError: fewer than 3 usable contour / brow points.
    """
    check_shape(landmarks, (NUM_IBUG_LANDMARKS, 2), "landmarks")
    pts = landmarks.detach().to("cpu", torch.float64)
    ok = torch.isfinite(pts).all(-1)
    if visible is not None:
        check_shape(visible, (NUM_IBUG_LANDMARKS,), "visible")
        ok &= visible.detach().cpu().bool()
    outer = [tuple(pts[i].tolist()) for i in range(27) if bool(ok[i])]
    if len(outer) < 3:
        raise ValueError(f"landmark_face_mask: need at least 3 visible contour / brow landmarks (0-26), "
                         f"got {len(outer)}")
    if forehead > 0:
        brow = [tuple(pts[i].tolist()) for i in range(17, 27) if bool(ok[i])]
        ys = [p[1] for p in outer]
        lift = float(forehead) * (max(ys) - min(ys))
        outer = outer + [(p[0], p[1] - lift) for p in (brow or outer)]
    hull = torch.tensor(_convex_hull(outer), dtype=torch.float64)
    yy, xx = torch.meshgrid(torch.arange(height, dtype=torch.float64) + 0.5,
                            torch.arange(width, dtype=torch.float64) + 0.5, indexing="ij")
    mask = _polygon_inside(hull, xx, yy)
    for group in ("right_eye", "left_eye", "inner_lips"):
        idx = [i for i in IBUG_68_GROUPS[group] if bool(ok[i])]
        if len(idx) >= 3:
            mask &= ~_polygon_inside(pts[idx], xx, yy, hole_margin)
    return mask
