"""The driver study (momoprt_torch.experiments.drivers): subset statistics, greedy selection on known
data, the pixel weights and projection, and a tiny end-to-end run on ICT-FaceKit."""

import json

import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.experiments.drivers import (
    frontal_pixel_weights,
    greedy_selection,
    light_projection,
    run_driver_study,
    subset_error,
)
from momoprt_torch.regression import NormalEquations, fit_ridge
from momoprt_torch.sh import light_preset


def _stats(theta, y, split=150):
    train = NormalEquations.empty(theta.shape[1], y.shape[1])
    train.update(theta[:split], y[:split])
    val = NormalEquations.empty(theta.shape[1], y.shape[1], x_shift=train.x_shift, y_shift=train.y_shift)
    val.update(theta[split:], y[split:])
    return train, val


def test_select_equals_accumulating_the_subset():
    g = torch.Generator().manual_seed(0)
    theta, y = torch.randn(40, 5, generator=g, dtype=torch.float64), torch.randn(40, 3, generator=g,
                                                                                 dtype=torch.float64)
    full, part = NormalEquations.empty(5, 3), NormalEquations.empty(2, 3)
    for s in (slice(0, 25), slice(25, 40)):
        full.update(theta[s], y[s])
        part.update(theta[s][:, [4, 1]], y[s])
    sub = full.select([4, 1])
    assert torch.allclose(sub.gram, part.gram) and torch.allclose(sub.cross, part.cross)
    # solving from the selected statistics is the fit on those columns
    fit = fit_ridge([(theta[:, [4, 1]], y)], ridge=0.0)
    from momoprt_torch.regression import ridge_path

    (_, w, b), = list(ridge_path(sub, [0.0]))
    assert torch.allclose(w, fit.weight) and torch.allclose(b, fit.offset)
    with pytest.raises(ValueError, match="distinct parameter indices"):
        full.select([1, 1])
    with pytest.raises(ValueError, match="distinct parameter indices"):
        full.select([5])


def test_greedy_selection_finds_the_components_that_matter():
    g = torch.Generator().manual_seed(1)
    theta = torch.randn(200, 6, generator=g, dtype=torch.float64)
    # two "lights" (outputs 0-1 and 2-3): component 3 matters most, then 0; the rest is noise
    y = torch.stack([3 * theta[:, 3] + theta[:, 0], 3 * theta[:, 3], 2 * theta[:, 0], theta[:, 3]], 1)
    y = y + 0.05 * torch.randn(200, 4, generator=g, dtype=torch.float64)
    train, val = _stats(theta, y)
    order, curve = greedy_selection(train, val, 3, goals=[1.0, 1.0], ridge=1e-6, progress=False)
    assert order[:2] == [3, 0]
    assert curve[1][0] < curve[0][0] and curve[1][1] < curve[0][1]
    assert max(curve[1]) < 0.1  # the noise level after the two that matter
    only = greedy_selection(train, val, 2, goals=[1.0, 1.0], candidates=[1, 2, 0], progress=False)[0]
    assert only[0] == 0 and 3 not in only
    err = subset_error(train, val, [3, 0], 1e-6, 2)
    assert err.shape == (2,) and torch.allclose(err, torch.tensor(curve[1], dtype=torch.float64))


@pytest.fixture(scope="module")
def ict():
    return load_model("ict")


def test_pixel_weights_and_projection(ict):
    idx = ict.region_indices(["face"])
    zeros_s, zeros_e = torch.zeros(1, ict.num_shape), torch.zeros(1, ict.num_expression)
    w = frontal_pixel_weights(ict, zeros_s, zeros_e, idx, size=48)
    assert w.shape == (idx.numel(),) and abs(float(w.sum()) - 1) < 1e-9 and float(w.min()) >= 0
    assert 0.3 < float((w > 0).float().mean()) < 0.99  # the sides and the hidden mouth corners get nothing
    lights = {"side": light_preset("side", bands=3), "ambient": light_preset("ambient", bands=3)}
    proj = light_projection(ict, idx, lights, "matrix")
    assert proj.shape == (idx.numel(), 81, 2)
    # the identity transfer (no occlusion) gives the local model's radiance
    from momoprt_torch.radiance import lambertian_radiance
    from momoprt_torch.sh import irradiance

    eye = torch.eye(9, dtype=torch.float64).reshape(1, 81).expand(idx.numel(), 81)
    rad = torch.einsum("vd,vdl->vl", eye, proj)
    with torch.no_grad():
        normals = ict.vertex_normals(ict.mean[None])[0, idx].double()
    albedo = ict.albedo_mean[idx].double()
    local = lambertian_radiance(albedo, irradiance(normals, lights["side"].double()))
    assert torch.allclose(rad[:, 0], local.pow(2).mean(1).sqrt(), atol=1e-6)


def test_driver_study_end_to_end(ict, tmp_path):
    from momoprt_torch.timing import torch_threads

    with torch_threads(1):
        m = run_driver_study(
            ict, tmp_path / "run", tmp_path / "cache",
            bake={"bands": 3, "kind": "matrix", "num_rays": 32},
            dataset={"n": 12, "k": 0, "shard_size": 3, "faces_fraction": 1.0},
            evaluation={"distances": [1.0], "per_distance": 1, "num_rays": 32, "image_size": 32},
            selection={"max_params": 2, "table": [1, 2], "compare": {"paper": None},
                       "candidates": "shape:0-3,expression:26", "weights_image_size": 32, "timing_repeats": 1,
                       "recommend": 2, "ridge_grid": [1e-3, 1e-1],
                       "training": {"prefixes": [8], "bake_repeats": 1,
                                    "variants": {"48 rays": {"bake": {"num_rays": 48}}}}},
            progress=False)
    assert len(m["ranking"]) == 2 and len(m["proxy_curve"]) == 2
    assert [r["set"] for r in m["rows"]] == ["greedy 1", "greedy 2", "paper"]
    assert [r["P"] for r in m["rows"]] == [1, 2, 6]
    for r in m["rows"]:
        assert 0 < r["momo_prt_image/side"] < 100 and r["basis_mb"] > 0 and r["irradiance_ms"] > 0
    assert m["local"]["local_image/side"] > 0
    assert m["recommended"]["P"] == 2 and m["recommended"]["params"] == ",".join(m["ranking_params"])
    assert [(r["set"], r["n"], r["num_rays"]) for r in m["training"]] == [("first 8 shapes", 8, 32),
                                                                          ("48 rays", 12, 48)]
    assert all(r["bake_cpu_s_per_shape"] > 0 and 0 < r["momo_prt_image/side"] < 100 for r in m["training"])
    # a rerun reuses the ranking
    assert len(list((tmp_path / "cache" / "drivers").glob("ranking-*.json"))) == 1
    md = (tmp_path / "run" / "drivers.md").read_text()
    assert "| greedy 2 | 2 |" in md and "Ranking as `regression.params`" in md
    assert (
        json.loads((tmp_path / "run" / "metrics.json").read_text())["ranking_params"] == m["ranking_params"]
    )
    assert (tmp_path / "run" / "drivers.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="goals"):
        run_driver_study(ict, tmp_path / "x", tmp_path / "cache", bake={}, dataset={},
                         selection={"goals": {"side": 0.005}})
