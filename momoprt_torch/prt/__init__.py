"""Precomputed radiance transfer: the embree bake ("full PRT") and the sharded training-set bake.

Submodules load lazily so that bake worker processes (which import :mod:`momoprt_torch.prt.trace`)
start without importing torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DEFAULT_NUM_RAYS": "momoprt_torch.prt.bake",
    "BakeSettings": "momoprt_torch.prt.bake",
    "BakeResult": "momoprt_torch.prt.bake",
    "BakePool": "momoprt_torch.prt.bake",
    "bake_transfer": "momoprt_torch.prt.bake",
    "transfer_irradiance": "momoprt_torch.radiance",  # re-exported: baked transfer is shaded like any other
    "reference_bake": "momoprt_torch.prt.reference",
    "TrainingSet": "momoprt_torch.prt.dataset",
    "TrainingSetError": "momoprt_torch.prt.dataset",
    "bake_training_set": "momoprt_torch.prt.dataset",
    "cached_training_set": "momoprt_torch.prt.dataset",
    "training_set_dir": "momoprt_torch.prt.dataset",
    "training_set_settings": "momoprt_torch.prt.dataset",
    "training_coefficients": "momoprt_torch.prt.dataset",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'momoprt_torch.prt' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
