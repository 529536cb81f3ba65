"""One entry point for every model format: ``load_model(name_or_path, **options)``."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from .bfm import load_bfm2009, load_bfm2017
from .ict import load_ict_facekit
from .model import MorphableModel
from .synthetic import synthetic_model

__all__ = ["MODEL_FORMATS", "load_model"]

MODEL_FORMATS = ("synthetic", "ict", "bfm2017", "bfm2009")


def _detect(path: Path) -> str:
    if path.is_dir():
        for folder in (path, path / "FaceXModel"):
            if (folder / "generic_neutral_mesh.obj").exists() or (
                folder / "ict_facekit_vertices.npz"
            ).exists():
                return "ict"
        raise FileNotFoundError(
            f"{path}: expected an ICT-FaceKit folder (with FaceXModel/generic_neutral_mesh.obj) "
            "or a BFM file (.h5 or .mat)"
        )
    suffix = path.suffix.lower()
    if suffix in (".h5", ".hdf5"):
        return "bfm2017"
    if suffix == ".mat":
        return "bfm2009"
    if suffix == ".npz":
        return "ict"
    raise ValueError(f"{path}: cannot tell the model format; expected a folder, .h5 (BFM 2017/2019), .mat "
                     "(BFM 2009) "
                     "or .npz (an ICT-FaceKit model file)")


def load_model(
    name_or_path: str | os.PathLike = "ict",
    *,
    format: str | None = None,
    path: str | os.PathLike | None = None,
    dtype: torch.dtype | str = torch.float32,
    device: torch.device | str = "cpu",
    **options,
) -> MorphableModel:
    """Build or load a morphable model.

    Args:
        name_or_path: ``"ict"`` (the default: ICT-FaceKit, shipped with the package, or a copy of it with
            ``path=``), ``"synthetic"`` (a built-in procedural head for tests and quick looks), a format
            name with ``path=`` (``"bfm2017"``, ``"bfm2009"``), or a path: an ICT-FaceKit folder, a BFM
            2017/2019 ``.h5`` or a BFM 2009 ``.mat`` file.
        format: force a format instead of detecting it from the path.
        path: the file or folder when ``name_or_path`` names a format.
        dtype: floating dtype of the buffers (``torch.float32`` or ``"float64"``...).
        device: device of the buffers.
        **options: passed to the format's loader (see
            :func:`~momoprt_torch.morphable.synthetic.synthetic_model`,
            :func:`~momoprt_torch.morphable.ict.load_ict_facekit`,
            :func:`~momoprt_torch.morphable.bfm.load_bfm2017`,
            :func:`~momoprt_torch.morphable.bfm.load_bfm2009`).

    Returns:
        A :class:`MorphableModel` in millimetres.

    Example:
        >>> load_model().num_shape          # ICT-FaceKit, shipped with the package
        100
        >>> model = load_model("synthetic", seed=0)
        >>> model.num_vertices > 10000
        True
    """
    if isinstance(dtype, str):
        dtype = getattr(torch, dtype.replace("torch.", ""))
    name = str(name_or_path)
    if format is None:
        if name in MODEL_FORMATS:
            format = name
        else:
            path = Path(name_or_path)
            if not path.exists():
                raise FileNotFoundError(f"model {name!r}: not a known format {MODEL_FORMATS} and no such "
                                        "file or folder")
            format = _detect(path)
    elif path is None and name not in MODEL_FORMATS:
        path = name_or_path
    if format not in MODEL_FORMATS:
        raise ValueError(f"format: expected one of {MODEL_FORMATS}, got {format!r}")
    if format not in ("synthetic", "ict") and path is None:
        raise ValueError(f"model format {format!r} needs a path (load_model({format!r}, path=...))")

    if format == "synthetic":
        model = synthetic_model(**options)
    elif format == "ict":
        model = load_ict_facekit(path, **options)
    elif format == "bfm2017":
        model = load_bfm2017(path, **options)
    else:
        model = load_bfm2009(path, **options)
    return model.to(device=device, dtype=dtype)
