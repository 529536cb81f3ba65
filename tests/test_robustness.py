"""Bad inputs found by the probe of issue #15 (item 4) and #14 (item 6): each gets a clear, early error
naming the argument, or a correct result. ``docs/robustness.md`` lists every case with its test here."""

import copy

import pytest
import torch

from momoprt_torch.fitting import Fitter
from momoprt_torch.fitting.fitter import default_camera
from momoprt_torch.mesh import vertex_normals

pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------------------------ half precision
def test_fp16_vertex_normals_match_float32(model):
    n32 = vertex_normals(model.mean, model.faces)
    n16 = vertex_normals(model.mean.half(), model.faces)
    assert n16.dtype == torch.float16
    # fp16 squares of mm lengths overflow: the fallback +z came back for most vertices before the fix
    assert float((n16.float() - n32).norm(dim=-1).max()) < 1e-2


def test_fit_refuses_a_half_precision_model(model):
    with pytest.raises(TypeError, match="model: fitting needs a float32 or float64 model, got torch.float16"):
        Fitter(copy.deepcopy(model).half(), default_camera(model, 16))
