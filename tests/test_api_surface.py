"""The public API surface (exported names and the signatures of the main entry points) against a stored
listing, so that it changes only on purpose.

After an intended change, regenerate the listing and commit it with the change:

    python tests/test_api_surface.py --update
"""

from __future__ import annotations

import importlib
import inspect
import json
import sys
from pathlib import Path

LISTING = Path(__file__).resolve().parent / "data" / "api_surface.json"

#: the package, its subpackages and its top-level library modules (the experiments are not library API)
MODULES = (
    "momoprt_torch",
    "momoprt_torch.morphable",
    "momoprt_torch.prt",
    "momoprt_torch.regression",
    "momoprt_torch.rendering",
    "momoprt_torch.fitting",
    "momoprt_torch.checks",
    "momoprt_torch.io",
    "momoprt_torch.mesh",
    "momoprt_torch.metrics",
    "momoprt_torch.radiance",
    "momoprt_torch.sh",
    "momoprt_torch.texture",
    "momoprt_torch.timing",
    "momoprt_torch.transfer",
)

#: the main entry points, whose signatures (and, for classes, public methods) are part of the surface
ENTRY_POINTS = (
    "momoprt_torch.load_model",
    "momoprt_torch.MorphableModel",
    "momoprt_torch.sh_basis",
    "momoprt_torch.irradiance",
    "momoprt_torch.light_preset",
    "momoprt_torch.read_image",
    "momoprt_torch.write_image",
    "momoprt_torch.bake_transfer",
    "momoprt_torch.bake_training_set",
    "momoprt_torch.TransferRegression",
    "momoprt_torch.Camera",
    "momoprt_torch.rasterize",
    "momoprt_torch.interpolate",
    "momoprt_torch.render",
    "momoprt_torch.estimate_illumination",
    "momoprt_torch.fit",
    "momoprt_torch.detect_landmarks",
    "momoprt_torch.rendering.Renderer",
    "momoprt_torch.rendering.face_camera",
    "momoprt_torch.rendering.framing_camera",
    "momoprt_torch.fitting.Fitter",
    "momoprt_torch.regression.fit_ridge",
    "momoprt_torch.regression.fit_from_training_set",
    "momoprt_torch.radiance.cosine_lobe",
    "momoprt_torch.radiance.transfer_irradiance",
    "momoprt_torch.metrics.masked_rms",
)


def _signature(obj) -> str:
    try:
        return str(inspect.signature(obj))
    except (TypeError, ValueError):  # builtins without a signature
        return "(...)"


def _resolve(dotted: str):
    module, _, name = dotted.rpartition(".")
    return getattr(importlib.import_module(module), name)


def surface() -> dict:
    names = {m: sorted(importlib.import_module(m).__all__) for m in MODULES}
    entries = {}
    for dotted in ENTRY_POINTS:
        obj = _resolve(dotted)
        if inspect.isclass(obj):
            methods = {k: _signature(v) for k, v in sorted(vars(obj).items())
                       if not k.startswith("_") and callable(v)}
            properties = sorted(k for k, v in vars(obj).items() if not k.startswith("_")
                                and isinstance(v, property))
            entries[dotted] = {"init": _signature(obj), "methods": methods, "properties": properties}
        else:
            entries[dotted] = _signature(obj)
    return {"names": names, "signatures": entries}


def test_public_api_matches_the_stored_listing():
    want = json.loads(LISTING.read_text())
    got = surface()
    for module in sorted(set(want["names"]) | set(got["names"])):
        assert got["names"].get(module) == want["names"].get(module), (
            f"{module}.__all__ changed; if on purpose: python tests/test_api_surface.py --update")
    for entry in sorted(set(want["signatures"]) | set(got["signatures"])):
        assert got["signatures"].get(entry) == want["signatures"].get(entry), (
            f"signature of {entry} changed; if on purpose: python tests/test_api_surface.py --update")


def test_every_exported_name_exists():
    for module in MODULES:
        mod = importlib.import_module(module)
        missing = [n for n in mod.__all__ if not hasattr(mod, n)]
        assert not missing, f"{module}.__all__ names missing attributes: {missing}"


if __name__ == "__main__":
    if sys.argv[1:] != ["--update"]:
        sys.exit(f"usage: python {Path(__file__).name} --update   (rewrites {LISTING})")
    LISTING.parent.mkdir(parents=True, exist_ok=True)
    LISTING.write_text(json.dumps(surface(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {LISTING}")
