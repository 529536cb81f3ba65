"""Fixtures several test modules share."""

import pytest

from momoprt_torch import load_model
from momoprt_torch.config_store import register_configs
from momoprt_torch.timing import torch_threads

register_configs()  # the typed settings the configs compose (as every script that needs them does)


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true", help="also run the tests marked slow (long runs)")


def pytest_collection_modifyitems(config, items):
    """Long runs are deselected unless ``--slow`` adds them or a ``-m`` expression chooses for itself."""
    if config.getoption("--slow") or config.option.markexpr:
        return
    slow = [item for item in items if item.get_closest_marker("slow")]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [item for item in items if not item.get_closest_marker("slow")]


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op thread, as the scripts run: much faster than two on a shared 2-core machine (the
    resolution-24 head's numbers, and so its hash, do not depend on the thread count). Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def model():
    """The resolution-24 synthetic head (~800 vertices)."""
    return load_model("synthetic", resolution=24)


@pytest.fixture(scope="module")
def checkpoint(model, tmp_path_factory):
    """A tiny trained MoMo-PRT checkpoint of the resolution-24 synthetic head (matrix, 2 coefficients)."""
    from momoprt_torch.prt import bake_training_set
    from momoprt_torch.regression import fit_from_training_set

    folder = tmp_path_factory.mktemp("ckpt")
    ts = bake_training_set(model, folder / "set", kind="matrix", num_rays=32, n=4, k=1, shard_size=2,
                           vertex_mask=model.region_mask(["face"]), progress=False)
    reg, _ = fit_from_training_set(ts, params=["shape:0", "expression:0"], model=model, ridge=1e-3,
                                   holdout_fraction=0.0, progress=False)
    return reg.save(folder / "momoprt.safetensors")
