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

            self.shapes = EvaluationShapes(torch.tensor([1.0, 1.0, 2.0, 3.0]), torch.zeros(4, 1), torch.zeros(4, 1))
            self.errors = {("momo_prt", "side"): torch.tensor([0.1, 0.3, 0.4, 9.0])}

    summary = summarise_by_distance(Result())
    assert summary["momo_prt/side"]["mean"] == pytest.approx([0.2, 0.4, 9.0])
    assert mean_within(summary)["momo_prt/side"] == pytest.approx(0.3)  # d = 3 is left out
    assert mean_within(summary, 0.5)["momo_prt/side"] != mean_within(summary, 0.5)["momo_prt/side"]  # nan
