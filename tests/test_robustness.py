"""Bad inputs found by the probe of issue #15 (item 4) and #14 (item 6): each gets a clear, early error
naming the argument, or a correct result. ``docs/robustness.md`` lists every case with its test here."""

import copy

import pytest
import torch

from momoprt_torch.fitting import Fitter, Schedule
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


# ------------------------------------------------------------------------------------------ fitter options
@pytest.mark.parametrize("options, match", [
    ({"illumination": {"max_pixels": 0}}, r"illumination.max_pixels: expected an int >= 9"),
    ({"illumination": {"max_pixel": 100}}, r"illumination: unknown option\(s\) \['max_pixel'\]"),
    ({"illumination": {"prior_weight": -1.0}}, r"illumination.prior_weight: expected a number >= 0"),
    ({"illumination": {"saturation": float("nan")}}, r"illumination.saturation"),
    ({"full_prt": {"num_ray": 16}}, r"full_prt: unknown option\(s\) \['num_ray'\]"),
    ({"full_prt": {"rebake_every": 0}}, r"full_prt.rebake_every: expected an int >= 1"),
    ({"full_prt": {"regions": []}}, r"full_prt.regions: expected region names"),
    ({"coefficient_bound": -1.0}, r"coefficient_bound: expected a number > 0"),
    ({"coefficient_bound": float("nan")}, r"coefficient_bound"),
    ({"image_regions": []}, r"image_regions: expected region names"),
    ({"batch_size": 0}, r"batch_size: expected an int >= 1"),
])
def test_fitter_options_are_validated_up_front(model, options, match):
    with pytest.raises(ValueError, match=match):
        Fitter(model, default_camera(model, 16), **options)


@pytest.mark.parametrize("kwargs, match", [
    ({"lr": {"shape": float("nan")}}, r"lr.shape: expected a number > 0, got nan"),
    ({"lr": {"translation": -1.0}}, r"lr.translation: expected a number > 0"),
    ({"lr_decay": 0.0}, r"lr_decay"),
    ({"window": 0}, r"window: expected an int >= 1"),
    ({"stages": [{"name": "a", "lr_scale": float("nan")}]}, r"stage 'a': lr_scale: expected a number > 0"),
    ({"stages": [{"name": "a", "iterations": -1}]}, r"stage 'a': iterations: expected an int >= 0"),
    ({"lbfgs": {"lr": float("nan")}}, r"lbfgs.lr"),
])
def test_schedule_options_are_validated(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Schedule(**{"stages": [], **kwargs})
