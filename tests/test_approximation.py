"""The held-out evaluation of MoMo-PRT against full PRT (momoprt_torch.experiments.approximation): its two
settings (faces as they occur, the paper's), and a small science test on ICT-FaceKit that can fail."""

import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.experiments.approximation import evaluation_shapes, mean_within, summarise_by_distance

DRIVERS = [("shape", 0), ("shape", 1), ("expression", 2)]


@pytest.fixture(scope="module")
def ict():
    return load_model("ict")


def test_faces_setting_varies_every_component(ict):
    shapes = evaluation_shapes(ict, DRIVERS, distances=[0.5, 2.0], per_distance=40, seed=5, setting="faces")
    assert shapes.shape.shape == (80, 100) and shapes.expression.shape == (80, 57)
    assert torch.equal(shapes.distance, torch.tensor([0.5] * 40 + [2.0] * 40))
    assert bool((shapes.shape != 0).all())  # every identity mode, not only the drivers
    active = (shapes.expression > 0).sum(1)
    assert int(active.min()) >= 1 and int(active.max()) <= 4
    undriven = [j for j in range(57) if j != 2]
    assert bool((shapes.expression[:, undriven] > 0).any())
    # distance is the faces' sigma: identity RMS and blendshape weights grow with it
    rms = shapes.shape.pow(2).mean(1).sqrt()
    assert 0.4 < float(rms[:40].mean()) < 0.6 and 1.7 < float(rms[40:].mean()) < 2.3
    assert float(shapes.expression[:40].max()) <= 0.3 < float(shapes.expression[40:].max()) <= 1.0
    again = evaluation_shapes(ict, DRIVERS, distances=[0.5, 2.0], per_distance=40, seed=5, setting="faces")
    assert torch.equal(again.shape, shapes.shape) and torch.equal(again.expression, shapes.expression)


def test_paper_setting_varies_the_drivers_only(ict):
    shapes = evaluation_shapes(ict, DRIVERS, distances=[1.0, 2.0], per_distance=20, seed=5, setting="paper")
    assert bool((shapes.shape[:, 2:] == 0).all()) and bool((shapes.shape[:, :2] != 0).all())
    others = [j for j in range(57) if j != 2]
    assert bool((shapes.expression[:, others] == 0).all()) and bool((shapes.expression[:, 2] > 0).any())
    # distance = per-coefficient RMS of the PCA drivers (blendshape weights are |c| / 2, clipped)
    c = torch.stack([shapes.shape[:, 0], shapes.shape[:, 1], 2 * shapes.expression[:, 2]], 1)
    unclipped = shapes.expression[:, 2] < 1
    rms = c.pow(2).mean(1).sqrt()
    assert torch.allclose(rms[unclipped], shapes.distance[unclipped], rtol=1e-4)


def test_bad_settings(ict):
    with pytest.raises(ValueError, match="setting: expected one of"):
        evaluation_shapes(ict, DRIVERS, setting="random")
    with pytest.raises(ValueError, match="per_distance"):
        evaluation_shapes(ict, DRIVERS, per_distance=0, setting="faces")


def test_mean_within_two_sigma():
    class Result:  # the two fields summarise_by_distance reads
        def __init__(self):
            from momoprt_torch.experiments.approximation import EvaluationShapes

            self.shapes = EvaluationShapes(torch.tensor([1.0, 1.0, 2.0, 3.0]), torch.zeros(4, 1),
                                           torch.zeros(4, 1))
            self.errors = {("momo_prt", "side"): torch.tensor([0.1, 0.3, 0.4, 9.0])}

    summary = summarise_by_distance(Result())
    assert summary["momo_prt/side"]["mean"] == pytest.approx([0.2, 0.4, 9.0])
    assert mean_within(summary)["momo_prt/side"] == pytest.approx(0.3)  # d = 3 is left out
    assert mean_within(summary, 0.5)["momo_prt/side"] != mean_within(summary, 0.5)["momo_prt/side"]  # nan


# Measured on this setting (ICT face region, 24 faces as they occur at 32 rays, drivers shape:0-1 + jawOpen,
# 4 held-out faces at d = 1, 128-ray references, 64-px frontal images): MoMo-PRT / local image error
# RATIO_MEASURED under the side light; the bound leaves a margin of RATIO_MARGIN for other platforms' rounding
# and BLAS, and fails if the regression stops capturing the shadows (local shading has no shadows at all).
RATIO_MEASURED = {"side": 0.265, "ambient": 0.227}
RATIO_MARGIN = 1.5
# Regression error falls with training size: per-vertex error from 6 training shapes / from 24, measured
# 1.44 (both lights); the bound asks for a clear drop with margin.
SIZE_RATIO_BOUND = 1.2


def test_momo_prt_beats_local_shading_on_faces_as_they_occur(ict, tmp_path):
    from momoprt_torch.experiments.approximation import evaluate_approximation, reference_transfers
    from momoprt_torch.prt import bake_training_set
    from momoprt_torch.regression import fit_from_training_set
    from momoprt_torch.sh import light_preset
    from momoprt_torch.timing import torch_threads

    mask = ict.region_mask(["face"])
    with torch_threads(1):
        ts = bake_training_set(ict, tmp_path / "set", kind="matrix", num_rays=32, n=24, k=0, shard_size=6,
                               faces_fraction=1.0, faces_sigma=(0.0, 1.5), vertex_mask=mask, progress=False)
        reg, _ = fit_from_training_set(ts, params="shape:0-1,expression:26", model=ict, progress=False)
        shapes = evaluation_shapes(ict, reg.coefficients, distances=[1.0], per_distance=4, seed=9,
                                   setting="faces")
        refs, _ = reference_transfers(ict, shapes, 3, "matrix", reg.vertex_index, {"num_rays": 128},
                                      progress=False)
        lights = {n: light_preset(n, bands=3, dtype=torch.float64) for n in ("side", "ambient")}
        res = evaluate_approximation(ict, reg, shapes, lights, refs, image_size=64)
        # the same regression from fewer training shapes (same sampler, 6 instead of 24) is further off
        small_ts = bake_training_set(
            ict,
            tmp_path / "small",
            kind="matrix",
            num_rays=32,
            n=6,
            k=0,
            shard_size=6,
            faces_fraction=1.0,
            faces_sigma=(0.0, 1.5),
            vertex_mask=mask,
            progress=False,
        )
        small, _ = fit_from_training_set(
            small_ts, params="shape:0-1,expression:26", model=ict, progress=False
        )
        res_small = evaluate_approximation(ict, small, shapes, lights, refs)
    for light in ("side", "ambient"):
        momo = float(res.errors[("momo_prt_image", light)].mean())
        local = float(res.errors[("local_image", light)].mean())
        assert momo / local < RATIO_MARGIN * RATIO_MEASURED[light], (light, momo, local)
        many = float(res.errors[("momo_prt", light)].mean())
        few = float(res_small.errors[("momo_prt", light)].mean())
        assert few > SIZE_RATIO_BOUND * many, (light, few, many)
