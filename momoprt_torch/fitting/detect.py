"""Automatic 68-point iBUG landmarks from a photograph: dlib's face detector and shape predictor.

The optional ``photo`` extra (``pip install "momoprt-torch[photo]"``) brings ``dlib-bin`` (prebuilt dlib
wheels) and ``face-recognition-models`` (the model files). The files are located with
:func:`importlib.util.find_spec`, without importing ``face_recognition_models`` (which imports
``pkg_resources``). The 68-point predictor was trained on iBUG 300-W, whose terms exclude commercial use.

Pixel convention: dlib reports landmarks and boxes as integer pixel indices (pixel ``(u, v)`` centred at
``(u, v)``, the ``"index0"`` convention of :mod:`.landmarks`); they are returned in ours, where pixel
``(u, v)`` covers ``[u, u + 1) x [v, v + 1)``: ``x_ours = x_dlib + 0.5``. A dlib rectangle
``(left, top, right, bottom)`` includes its right and bottom pixels, so its box in ours is
``[left, top, right + 1, bottom + 1]``.
"""

from __future__ import annotations

import functools
import importlib.util
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..io import linear_to_srgb, read_image
from .landmarks import CONVENTIONS, NUM_IBUG_LANDMARKS

__all__ = [
    "DETECTORS",
    "INSTALL_HINT",
    "NoFaceError",
    "PhotoExtraMissing",
    "detect_landmarks",
    "detector_files",
    "image_to_srgb8",
    "photo_extra_available",
    "predict_landmarks",
    "select_faces",
]

DETECTORS = ("hog", "cnn")
INSTALL_HINT = ('pip install "momoprt-torch[photo]"  (or: pip install dlib-bin face-recognition-models); '
                "the 68-point model was trained on iBUG 300-W, whose terms exclude commercial use")
_DLIB_TO_OURS = CONVENTIONS["index0"] - CONVENTIONS["center"]  # +0.5


class PhotoExtraMissing(ImportError):
    """dlib or the face-recognition-models files are not installed (the message says what to install)."""


class NoFaceError(ValueError):
    """The detector found no face (or not the requested one) in an image."""


def detector_files() -> dict[str, Path]:
    """Paths of the model files shipped by ``face-recognition-models``: ``shape_predictor_68``,
    ``shape_predictor_5``, ``cnn_detector`` (``mmod_human_face_detector.dat``).

    Raises:
        PhotoExtraMissing: the package (or its ``models/`` folder) is not installed.
    """
    spec = importlib.util.find_spec("face_recognition_models")
    roots = list(spec.submodule_search_locations or []) if spec is not None else []
    names = {"shape_predictor_68": "shape_predictor_68_face_landmarks.dat",
             "shape_predictor_5": "shape_predictor_5_face_landmarks.dat",
             "cnn_detector": "mmod_human_face_detector.dat"}
    for root in roots:
        files = {k: Path(root) / "models" / v for k, v in names.items()}
        if files["shape_predictor_68"].is_file():
            return files
    raise PhotoExtraMissing("landmark detection needs the face-recognition-models files "
                            "(shape_predictor_68_face_landmarks.dat), not found; install them: "
                            f"{INSTALL_HINT}")


def photo_extra_available() -> tuple[bool, str]:
    """``(True, "")`` when dlib and the model files are installed, else ``(False, what is missing)``."""
    try:
        detector_files()
        _dlib()
    except PhotoExtraMissing as e:
        return False, str(e)
    return True, ""


def _dlib():
    try:
        import dlib
    except ImportError as e:
        raise PhotoExtraMissing(f"landmark detection needs dlib ({e}); install it: {INSTALL_HINT}") from e
    return dlib


@functools.lru_cache(maxsize=4)
def _predictor(path: str):
    return _dlib().shape_predictor(path)


@functools.lru_cache(maxsize=4)
def _detector(kind: str, path: str | None):
    dlib = _dlib()
    return dlib.get_frontal_face_detector() if kind == "hog" else dlib.cnn_face_detection_model_v1(path)


def image_to_srgb8(image, linear: bool = True) -> np.ndarray:
    """``(H, W, 3)`` uint8 sRGB for dlib from a path, a uint8 array (sRGB) or a float image.

    Float images (torch or numpy, ``(H, W, 3)`` / ``(H, W)``) are linear (the fitter's images) unless
    ``linear=False`` (then already sRGB in [0, 1]).
    """
    if isinstance(image, (str, os.PathLike)):
        image = read_image(image, linear=False)
        linear = False
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[-1] not in (1, 3, 4) or min(a.shape[:2]) < 1:
        raise ValueError(f"image: expected (H, W, 3) (or grey / RGBA), got shape {a.shape}")
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, -1)
    a = a[..., :3]
    if a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"image: expected uint8 (sRGB) or float pixels, got {a.dtype}")
        x = torch.from_numpy(np.ascontiguousarray(a, np.float32))
        x = linear_to_srgb(x) if linear else x.clamp(0, 1)
        a = np.clip(np.round(x.numpy().astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def _rect_box(rect) -> list[float]:
    return [rect.left() + 0.0, rect.top() + 0.0, rect.right() + 1.0, rect.bottom() + 1.0]


def select_faces(boxes: torch.Tensor, scores: torch.Tensor, face: int | str | None = None) -> torch.Tensor:
    """Indices of the faces to keep: ``face=None`` / ``"largest"``: the largest box (ties: higher score);
    an int: that face in the order largest first; ``"all"``: every face, largest first.

    Args:
        boxes: ``(N, 4)`` ``[x0, y0, x1, y1]``; scores: ``(N,)``.
    """
    n = boxes.shape[0]
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    order = sorted(range(n), key=lambda i: (-float(area[i]), -float(scores[i])))
    if face is None or face == "largest":
        return torch.tensor(order[:1], dtype=torch.long)
    if face == "all":
        return torch.tensor(order, dtype=torch.long)
    try:
        k = int(face)
    except (TypeError, ValueError):
        raise ValueError(f"face: expected an index, 'largest' or 'all', got {face!r}") from None
    if not 0 <= k < n:
        raise NoFaceError(f"face={k}: the image has {n} detected face(s) (indices 0..{n - 1}, largest first)")
    return torch.tensor([order[k]], dtype=torch.long)


def predict_landmarks(image, boxes: torch.Tensor | Sequence[Sequence[float]], *,
                      linear: bool = True) -> torch.Tensor:
    """The 68-point predictor on given face boxes: ``(N, 68, 2)`` landmarks in our convention.

    Args:
        image: as :func:`image_to_srgb8`.
        boxes: ``(N, 4)`` ``[x0, y0, x1, y1]`` in our convention with integer corners (a detector box).
    """
    dlib = _dlib()
    img = image_to_srgb8(image, linear)
    files = detector_files()
    pred = _predictor(str(files["shape_predictor_68"]))
    b = torch.as_tensor(boxes, dtype=torch.float64).reshape(-1, 4).round().long().tolist()
    out = np.empty((len(b), NUM_IBUG_LANDMARKS, 2), np.float64)
    for i, (x0, y0, x1, y1) in enumerate(b):
        shape = pred(img, dlib.rectangle(x0, y0, x1 - 1, y1 - 1))
        out[i] = [(p.x, p.y) for p in shape.parts()]
    return torch.from_numpy(out + _DLIB_TO_OURS).float()


def detect_landmarks(
    image,
    *,
    face: int | str | None = None,
    detector: str = "hog",
    upsample: int = 1,
    min_score: float = 0.0,
    linear: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Detect faces and their 68 iBUG landmarks (dlib), in our pixel convention.

    Args:
        image: a path, an ``(H, W, 3)`` uint8 sRGB array, or a float image (linear, as the fitter's; see
            :func:`image_to_srgb8`).
        face: which faces: ``None`` / ``"largest"`` (default), an index in the order largest first, or
            ``"all"``.
        detector: ``"hog"`` (dlib's frontal HOG detector, fast) or ``"cnn"`` (the MMOD CNN detector,
            more robust to pose, ~10 s per 512 x 512 image on one CPU core).
        upsample: image doublings before detection (1 finds faces down to ~40 px).
        min_score: HOG detection threshold (dlib's ``adjust_threshold``; CNN: minimum confidence).
        linear: float images are linear (default) or sRGB.

    Returns:
        ``points (F, 68, 2)`` float32 pixels (pixel ``(u, v)`` covers ``[u, u+1) x [v, v+1)``),
        ``visible (F, 68)`` bool (inside the image), ``boxes (F, 4)`` float32 ``[x0, y0, x1, y1]``, the
        selected faces largest first (``F = 1`` unless ``face="all"``).

    Raises:
        NoFaceError: no face found (or fewer than ``face + 1``).
        PhotoExtraMissing: dlib / the model files are not installed (the message says what to install).
    """
    if detector not in DETECTORS:
        raise ValueError(f"detector: expected one of {DETECTORS}, got {detector!r}")
    files = detector_files()
    img = image_to_srgb8(image, linear)
    h, w = img.shape[:2]
    det = _detector(detector, str(files["cnn_detector"]) if detector == "cnn" else None)
    if detector == "hog":
        rects, scores, _ = det.run(img, int(upsample), float(min_score))
    else:
        found = [d for d in det(img, int(upsample)) if d.confidence >= min_score]
        rects, scores = [d.rect for d in found], [d.confidence for d in found]
    if len(rects) == 0:
        raise NoFaceError(f"no face found in the {w}x{h} image (dlib {detector} detector, "
                          f"upsample={upsample}, "
                          f"min_score={min_score}); give a landmark file or try detector=cnn / upsample=2")
    boxes = torch.tensor([_rect_box(r) for r in rects], dtype=torch.float32)
    keep = select_faces(boxes, torch.tensor(list(scores), dtype=torch.float32), face)
    boxes = boxes[keep]
    points = predict_landmarks(img, boxes)
    visible = ((points >= 0) & (points <= torch.tensor([w, h], dtype=points.dtype))).all(-1)
    return points, visible, boxes
