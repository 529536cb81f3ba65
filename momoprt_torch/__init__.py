"""momoprt-torch: MoMo-PRT self-shadowing for 3D Morphable Face Models, in PyTorch (CPU first).

The public API is imported lazily so that ``import momoprt_torch`` stays fast: a subpackage (and its
dependencies: embree, OpenImageIO, kornia) loads when one of its names is first used. Inside the package,
imports sit at module level, except the optional backends (Mitsuba, dlib, scikit-image), matplotlib, and a
few heavy imports used by one function (scipy.stats, h5py and scipy.io for BFM files, trimesh's export).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS = {
    # foundation
    "MorphableModel": "momoprt_torch.morphable",
    "load_model": "momoprt_torch.morphable",
    "ShapeError": "momoprt_torch.checks",
    "vertex_normals": "momoprt_torch.mesh",
    "sh_basis": "momoprt_torch.sh",
    "irradiance": "momoprt_torch.sh",
    "light_preset": "momoprt_torch.sh",
    "read_image": "momoprt_torch.io",
    "write_image": "momoprt_torch.io",
    # PRT baking
    "bake_transfer": "momoprt_torch.prt",
    "bake_training_set": "momoprt_torch.prt",
    # MoMo-PRT regression
    "TransferRegression": "momoprt_torch.transfer",
    # rendering
    "Camera": "momoprt_torch.rendering",
    "rasterize": "momoprt_torch.rendering",
    "interpolate": "momoprt_torch.rendering",
    "render": "momoprt_torch.rendering",
    # fitting
    "estimate_illumination": "momoprt_torch.fitting",
    "fit": "momoprt_torch.fitting",
    "detect_landmarks": "momoprt_torch.fitting",
}

__all__ = ["__version__"] + list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'momoprt_torch' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
