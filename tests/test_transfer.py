"""TransferRegression (MoMo-PRT) and its trainers: exactness, hard cases, persistence, shading helpers."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from momoprt_torch import sh
from momoprt_torch.checks import ShapeError
from momoprt_torch.morphable import MorphableModel
from momoprt_torch.regression import (
    NormalEquations,
    RankDeficiencyWarning,
    evaluate_regression,
    fit_adam,
    fit_from_training_set,
    fit_ridge,
    split_holdout,
)
from momoprt_torch.transfer import (
    DEFAULT_COEFFICIENTS,
    ModelMismatchError,
    TransferRegression,
    choose_shading_order,
    local_transfer,
    parse_coefficients,
    regression_irradiance,
    shading_cost,
    theta_from_coefficients,
    transfer_irradiance,
)

F64 = torch.float64


# ---------------------------------------------------------------------------------------------- helpers
def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _unit(shape, seed=0, dtype=F64):
    d = torch.randn(*shape, 3, generator=_gen(seed), dtype=dtype)
    return d / d.norm(dim=-1, keepdim=True)


def _random_regression(nv=40, kind="vector", bands=3, coefficients=None, seed=0, dtype=F64):
    reg = TransferRegression(nv, bands, kind, coefficients, dtype=dtype)
    with torch.no_grad():
        reg.basis.copy_(torch.randn(reg.basis.shape, generator=_gen(seed), dtype=dtype))
    return reg


def _linear_problem(n=60, p=4, m=30, noise=0.0, seed=0, dtype=F64):
    g = _gen(seed)
    theta = torch.randn(n, p, generator=g, dtype=dtype) * 1.5 + 0.3
    w = torch.randn(p, m, generator=g, dtype=dtype)
    b = torch.randn(m, generator=g, dtype=dtype) + 2.0
    y = theta @ w + b + noise * torch.randn(n, m, generator=g, dtype=dtype)
    return theta, y, w, b


def _batches(theta, y, size):
    return [(theta[s:s + size], y[s:s + size]) for s in range(0, theta.shape[0], size)]


def _tiny_model(seed=0, nv=12):
    g = _gen(seed)
    mean = torch.randn(nv, 3, generator=g) * 50
    faces = torch.tensor([[i, i + 1, i + 2] for i in range(nv - 2)], dtype=torch.int64)
    return MorphableModel(mean, torch.randn(nv, 3, 4, generator=g), torch.randn(nv, 3, 2, generator=g), faces,
                          name=f"tiny{seed}")


class ShardFolder:
    """A minimal reader with the ``TrainingSet`` interface (flat ``settings.json`` + shards), for
    training sets whose transfer is exactly linear by construction (real bakes are tested too)."""

    def __init__(self, path):
        self.path = Path(path)
        self.settings = json.loads((self.path / "settings.json").read_text())
        self.shard_paths = sorted(self.path.glob("shard_*.safetensors"))
        self.num_samples = int(self.settings["num_samples"])
        self.num_vertices = int(self.settings["num_vertices"])
        self.loads = 0

    def load_shard(self, i):
        from safetensors.torch import load_file

        self.loads += 1
        return load_file(str(self.shard_paths[i]))

    def iter_shards(self):
        for i in range(len(self.shard_paths)):
            yield self.load_shard(i)


def _write_training_set(path, truth: TransferRegression, num_samples=48, shard_size=12, ks=5, ke=3,
                        noise=0.0, seed=0):
    """Shards whose transfer is exactly ``truth`` applied to the sampled coefficients (plus noise)."""
    path.mkdir(parents=True, exist_ok=True)
    g = _gen(seed)
    for s, start in enumerate(range(0, num_samples, shard_size)):
        n = min(shard_size, num_samples - start)
        shape = torch.randn(n, ks, generator=g, dtype=F64)
        expr = torch.randn(n, ke, generator=g, dtype=F64)
        t = truth(truth.theta_from_coefficients(shape, expr).to(truth.dtype)).reshape(n, truth.num_vertices,
                                                                                      -1)
        t = t + noise * torch.randn(t.shape, generator=g, dtype=t.dtype)
        save_file({
            "shape": shape.float(), "expression": expr.float(), "transfer": t.float().contiguous(),
            "ao": t[..., 0].float().contiguous(), "index": torch.arange(start, start + n),
        }, str(path / f"shard_{s:05d}.safetensors"))
    (path / "settings.json").write_text(json.dumps({
        "bands": truth.bands, "kind": truth.kind, "model_hash": "abcdef0123456789",
        "num_samples": num_samples, "num_vertices": truth.num_vertices, "rays": 64,
    }))
    return ShardFolder(path)


# ---------------------------------------------------------------------------------------------- coefficients
def test_parse_coefficients_forms():
    assert parse_coefficients(None) == list(DEFAULT_COEFFICIENTS)
    assert parse_coefficients(["shape:0", ("expression", 2)]) == [("shape", 0), ("expression", 2)]
    assert parse_coefficients("shape:1, expression:0") == [("shape", 1), ("expression", 0)]
    assert parse_coefficients({"shape": 2, "expression": [3]}) == [("shape", 0), ("shape", 1),
                                                                   ("expression", 3)]
    assert len(parse_coefficients({"shape": "all", "expression": "all"}, 24, 8)) == 32
    # Command-line forms: "all", ranges, "part:all" (strings replace a list or mapping in a Hydra config).
    assert len(parse_coefficients("all", 24, 8)) == 32
    assert parse_coefficients("shape:0-2,expression:all", 24, 2) == [
        ("shape", 0), ("shape", 1), ("shape", 2), ("expression", 0), ("expression", 1)]
    assert parse_coefficients(["shape:3-4"]) == [("shape", 3), ("shape", 4)]
    for bad in (["colour:0"], ["shape"], ["shape:x"], ["shape:0", "shape:0"], ["shape:-1"], ["shape:3-1"], [],
                ""):
        with pytest.raises(ValueError):
            parse_coefficients(bad)
    with pytest.raises(ValueError, match="needs the model's num_shape"):
        parse_coefficients("shape:all")
    with pytest.raises(ValueError, match="only 4 shape"):
        parse_coefficients(["shape:4"], num_shape=4)


def test_theta_from_coefficients_gathers_and_pads_with_zero():
    shape = torch.tensor([[1.0, 2.0, 3.0]], requires_grad=True)
    expr = torch.tensor([[10.0]])
    coeffs = [("expression", 0), ("shape", 2), ("shape", 7), ("expression", 5), ("shape", 0)]
    theta = theta_from_coefficients(shape, expr, coeffs)
    assert theta.tolist() == [[10.0, 3.0, 0.0, 0.0, 1.0]]
    theta.sum().backward()
    assert shape.grad.tolist() == [[1.0, 0.0, 1.0]]
    assert theta_from_coefficients(None, expr, coeffs).tolist() == [[10.0, 0.0, 0.0, 0.0, 0.0]]
    with pytest.raises(ShapeError):
        theta_from_coefficients(torch.zeros(2, 3), torch.zeros(3, 1), coeffs)
    reg = TransferRegression(5, 2, coefficients=coeffs)
    assert reg.theta_from_coefficients(shape, expr).shape == (1, 5)


# ---------------------------------------------------------------------------------------------- module basics
def test_forward_shapes_views_and_bad_input():
    reg = _random_regression(30, "matrix", coefficients={"shape": 4})
    theta = torch.randn(3, 4, dtype=F64)
    t = reg(theta)
    assert t.shape == (3, 30, 9, 9)
    want = torch.einsum("vdp,bp->bvd", reg.W, theta) + reg.T0
    torch.testing.assert_close(t.reshape(3, 30, 81), want)
    assert reg.W.shape == (30, 81, 4) and reg.weight.shape == (4, 30, 81) and reg.offset.shape == (30, 81)
    assert reg(theta[0]).shape == (1, 30, 9, 9)  # (P,) is a batch of one
    with pytest.raises(ShapeError, match=r"\(B, 4\)"):
        reg(torch.randn(3, 5))
    with pytest.raises(TypeError):
        reg(torch.zeros(3, 4, dtype=torch.int64))
    with pytest.raises(ValueError, match="kind"):
        TransferRegression(3, 3, "tensor")
    with pytest.raises(ShapeError):
        TransferRegression(3, 3, "vector", weight=torch.zeros(6, 3, 8))
    vdp = TransferRegression(30, 3, "matrix", {"shape": 4}, weight=reg.W, offset=reg.T0, weight_layout="vdp")
    torch.testing.assert_close(vdp(theta), t)


def test_parameters_frozen_by_default_and_trainable_on_request():
    reg = TransferRegression(10, 2)
    assert [n for n, _ in reg.named_parameters()] == ["basis"]
    assert not reg.basis.requires_grad
    theta = torch.zeros(1, 6, requires_grad=True)
    reg(theta).sum().backward()
    assert theta.grad is not None and reg.basis.grad is None
    assert TransferRegression(10, 2, trainable=True).basis.requires_grad


def test_gradcheck_forward_and_irradiance_float64():
    for kind in ("vector", "matrix"):
        reg = _random_regression(7, kind, bands=2, coefficients={"shape": 3}, seed=1)
        theta = torch.randn(2, 3, dtype=F64, requires_grad=True)
        light = torch.randn(4, 3, dtype=F64, requires_grad=True)
        normals = _unit((2, 7), seed=2).requires_grad_(kind == "matrix")
        assert torch.autograd.gradcheck(reg, (theta,))
        for order in ("theta_first", "light_first"):
            def fn(t, l, n, reg=reg, kind=kind, order=order):
                return reg.irradiance(t, l, n if kind == "matrix" else None, order=order)

            assert torch.autograd.gradcheck(fn, (theta, light, normals))


def test_extreme_coefficients_stay_finite():
    reg = _random_regression(50, "matrix", seed=3)
    theta = torch.full((2, 6), 5.0, dtype=F64)
    theta[1] *= -1
    normals = _unit((2, 50))
    theta.requires_grad_(True)
    e = reg.irradiance(theta, sh.side_light(3, dtype=F64), normals)
    e.sum().backward()
    assert torch.isfinite(e).all() and torch.isfinite(theta.grad).all()
    # training with samples at 5 sigma stays finite too
    th, y, _, _ = _linear_problem(40, 6, 20)
    th[::4] *= 5.0 / th[::4].abs().max()
    fit = fit_ridge([(th, y)], ridge=0.0)
    assert torch.isfinite(fit.weight).all() and torch.isfinite(fit.offset).all()


def test_dtype_and_device_moves_and_state_dict_round_trip():
    reg = _random_regression(20, "vector", dtype=torch.float32)
    theta = torch.randn(2, 6)
    assert reg(theta).dtype == torch.float32
    r64 = reg.to(F64)
    assert r64.dtype == F64 and r64.vertex_index.dtype == torch.int64 and r64(theta).dtype == F64
    r64 = r64.to("cpu")
    assert r64.device.type == "cpu"
    other = TransferRegression(20, 3, "vector", dtype=F64)
    other.load_state_dict(r64.state_dict())
    torch.testing.assert_close(other(theta.double()), r64(theta.double()))
    assert set(other.state_dict()) == {"basis", "vertex_index"}
    with pytest.raises(RuntimeError):  # wrong size is torch's clear size-mismatch error
        TransferRegression(21, 3, "vector").load_state_dict(r64.state_dict())


@pytest.mark.parametrize("kind", ["vector", "matrix"])
def test_device_agnostic_on_the_meta_device(kind):
    # Nothing in the evaluation path creates tensors on a fixed device or syncs to the host.
    reg = TransferRegression(10, 3, kind).to("meta")
    theta = reg.theta_from_coefficients(torch.zeros(2, 5, device="meta"), torch.zeros(2, 3, device="meta"))
    assert theta.device.type == "meta" and reg(theta).device.type == "meta"
    normals = torch.zeros(2, 10, 3, device="meta") if kind == "matrix" else None
    for order in ("theta_first", "light_first"):
        e = reg.irradiance(theta, torch.zeros(9, 3, device="meta"), normals, order=order)
        assert e.shape == (2, 10, 3) and e.device.type == "meta"


def test_subset_keeps_rows_and_vertex_index():
    reg = _random_regression(25, "matrix")
    idx = torch.tensor([3, 0, 24, 7])
    sub = reg.subset(idx)
    theta = torch.randn(2, 6, dtype=F64)
    torch.testing.assert_close(sub(theta), reg(theta)[:, idx])
    assert sub.vertex_index.tolist() == [3, 0, 24, 7] and sub.basis.is_contiguous()
    mask = torch.zeros(25, dtype=torch.bool)
    mask[[1, 2]] = True
    sub2 = sub.subset(torch.tensor([2]))  # indices into the subset, vertex_index keeps the model's ids
    assert sub2.vertex_index.tolist() == [24]
    assert reg.subset(mask).num_vertices == 2
    with pytest.raises(ValueError):
        reg.subset(torch.zeros(25, dtype=torch.bool))
    with pytest.raises(ShapeError):
        reg.subset(torch.tensor([25]))


# ---------------------------------------------------------------------------------------------- shading
@pytest.mark.parametrize("kind", ["vector", "matrix"])
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("per_batch_light", [False, True])
def test_irradiance_orders_equal_the_naive_materialised_computation(kind, batch, per_batch_light):
    reg = _random_regression(33, kind, seed=4)
    theta = torch.randn(batch, 6, dtype=F64)
    light = torch.randn(*((batch,) if per_batch_light else ()), 9, 3, dtype=F64)
    normals = _unit((batch, 33), seed=5) if kind == "matrix" else None
    # slow, obvious reference: materialise T per vertex and contract in the stated formula
    t = reg(theta)
    lb = light.expand(batch, 9, 3)
    if kind == "vector":
        want = torch.einsum("bvk,bkc->bvc", t, lb)
    else:
        u = sh.sh_basis(normals, 3) * sh.lambert_coefficients(3, F64)
        want = torch.einsum("bvj,bvjk,bkc->bvc", u, t, lb)
    torch.testing.assert_close(transfer_irradiance(t, light, kind, normals), want)
    for order in ("auto", "theta_first", "light_first"):
        torch.testing.assert_close(reg.irradiance(theta, light, normals, order=order), want)
        # tiny chunks exercise the strided vertex-chunk path
        got = regression_irradiance(theta, reg.basis, light, normals, kind, order, chunk_elements=50)
        torch.testing.assert_close(got, want)


def test_irradiance_bad_input():
    reg = _random_regression(5, "matrix")
    theta = torch.zeros(2, 6, dtype=F64)
    with pytest.raises(ValueError, match="normals"):
        reg.irradiance(theta, torch.zeros(9, 3))
    with pytest.raises(ShapeError, match=r"\(9, 3\)"):
        reg.irradiance(theta, torch.zeros(4, 3), _unit((2, 5)))
    with pytest.raises(ShapeError):
        reg.irradiance(theta, torch.zeros(3, 9, 3), _unit((2, 5)))
    with pytest.raises(ShapeError):
        reg.irradiance(theta, torch.zeros(9, 3), _unit((2, 4)))
    with pytest.raises(ValueError, match="order"):
        reg.irradiance(theta, torch.zeros(9, 3), _unit((2, 5)), order="fastest")


def test_order_rule_follows_the_memory_traffic():
    # one shared light and a big batch: contracting the light first moves less memory
    assert choose_shading_order(8, 6, 1000, 3, "vector", shared_light=True) == "light_first"
    assert choose_shading_order(1, 6, 1000, 3, "vector", shared_light=True) == "theta_first"
    assert choose_shading_order(8, 6, 1000, 3, "matrix", shared_light=True) == "light_first"
    # one light per batch element: light-first would read the weights B times
    assert choose_shading_order(8, 6, 1000, 3, "matrix", shared_light=False) == "theta_first"
    for b in (1, 2, 8):
        for p in (6, 60):
            costs = {o: shading_cost(o, b, p, 100, 3, "matrix", True) for o in ("theta_first", "light_first")}
            assert choose_shading_order(b, p, 100, 3, "matrix", True) == min(
                costs, key=lambda o: (costs[o], o != "theta_first")
            )


@pytest.mark.parametrize("kind", ["vector", "matrix"])
def test_zero_shadowing_reproduces_the_local_model(kind):
    normals = _unit((2, 64), seed=6)
    light = sh.random_light(_gen(1), batch=None, bands=3, dtype=F64)
    want = sh.irradiance(normals, light)
    local = local_transfer(normals, 3, kind)
    torch.testing.assert_close(transfer_irradiance(local, light, kind, normals), want)
    # as a constant regression (the local model in the MoMo-PRT API), for the shape of sample 0
    const = TransferRegression.from_constant(local[0], kind=kind)
    assert const.num_vertices == 64 and torch.all(const.weight == 0)
    got = const.irradiance(torch.randn(1, 6, dtype=F64), light, normals[:1] if kind == "matrix" else None)
    torch.testing.assert_close(got, want[:1])


# ---------------------------------------------------------------------------------------------- ridge solver
def test_exactly_linear_problem_is_recovered():
    theta, y, w, b = _linear_problem(60, 5, 40)
    fit = fit_ridge(_batches(theta, y, 7), num_params=5, ridge=0.0)
    torch.testing.assert_close(fit.weight, w, atol=1e-10, rtol=0)
    torch.testing.assert_close(fit.offset, b, atol=1e-10, rtol=0)
    # errors from sufficient statistics bottom out at sqrt(float64 eps) ~ 1e-8 (cancellation)
    assert fit.report["train"]["relative"] < 1e-7 and fit.report["rank"] == 5


def test_streaming_matches_dense_numpy_lstsq_and_module():
    theta, y, _, _ = _linear_problem(50, 4, 24, noise=0.3, seed=2)
    x = np.concatenate([theta.numpy(), np.ones((50, 1))], 1)
    sol, *_ = np.linalg.lstsq(x, y.numpy(), rcond=None)
    fit = fit_ridge(_batches(theta, y, 9), ridge=0.0)
    np.testing.assert_allclose(fit.weight.numpy(), sol[:4], atol=1e-10)
    np.testing.assert_allclose(fit.offset.numpy(), sol[4], atol=1e-10)
    # the module built from the solve predicts what numpy predicts
    reg = fit.to_module(bands=2, kind="vector", dtype=F64)
    assert reg.num_vertices == 6 and reg.num_params == 4
    np.testing.assert_allclose(reg(theta).reshape(50, -1).numpy(), x @ sol, atol=1e-10)


def test_ridge_matches_dense_standardised_solve():
    theta, y, _, _ = _linear_problem(30, 3, 10, noise=0.5, seed=3)
    lam = 0.3
    xt, yt = theta.numpy(), y.numpy()
    mu, sd = xt.mean(0), xt.std(0)
    z = (xt - mu) / sd
    yc = yt - yt.mean(0)
    n = len(xt)
    w_std = np.linalg.solve(z.T @ z / n + lam * np.eye(3), z.T @ yc / n)
    w = w_std / sd[:, None]
    b = yt.mean(0) - mu @ w
    fit = fit_ridge(_batches(theta, y, 4), ridge=lam)
    np.testing.assert_allclose(fit.weight.numpy(), w, atol=1e-10)
    np.testing.assert_allclose(fit.offset.numpy(), b, atol=1e-10)


def test_one_batch_and_many_batches_give_the_same_weights():
    theta, y, _, _ = _linear_problem(64, 6, 50, noise=0.1, seed=4)
    theta32, y32 = theta.float(), y.float()
    one = fit_ridge([(theta32, y32)], ridge=1e-3)
    many = fit_ridge(_batches(theta32, y32, 5), ridge=1e-3)
    torch.testing.assert_close(one.weight, many.weight, atol=1e-9, rtol=0)
    torch.testing.assert_close(one.offset, many.offset, atol=1e-9, rtol=0)


def test_validation_error_from_statistics_equals_direct_evaluation():
    theta, y, _, _ = _linear_problem(80, 4, 12, noise=0.2, seed=5)
    fit = fit_ridge([(theta[:60], y[:60])], ridge=1e-2)
    val = NormalEquations.empty(4, 12, fit.train_stats.x_shift, fit.train_stats.y_shift)
    for batch in _batches(theta[60:], y[60:], 6):
        val.update(*batch)
    pred = theta[60:] @ fit.weight + fit.offset
    sse = ((pred - y[60:]) ** 2).sum()
    torch.testing.assert_close(val.sse(fit.weight, fit.offset), sse, rtol=1e-9, atol=1e-9)
    m = val.metrics(fit.weight, fit.offset)
    assert m["count"] == 20
    assert math.isclose(m["relative"], float((sse / (y[60:] ** 2).sum()).sqrt()), rel_tol=1e-8)
    assert math.isclose(m["unexplained"], float(sse / ((y[60:] - y[60:].mean(0)) ** 2).sum()), rel_tol=1e-8)
    with pytest.raises(ValueError, match="shift"):
        val + NormalEquations.empty(4, 12, torch.zeros(4), torch.zeros(12))


def test_ridge_grid_is_chosen_on_held_out_data_and_refit_on_all():
    # few noisy samples: some shrinkage must beat plain least squares on held-out data
    theta, y, _, _ = _linear_problem(200, 8, 30, noise=3.0, seed=6)
    grid = [0.0, 1e-2, 1e-1, 1.0, 10.0]
    fit = fit_ridge(_batches(theta[:14], y[:14], 7), ridge=grid,
                    validation=_batches(theta[100:], y[100:], 50))
    curve = [c["validation"]["mse"] for c in fit.report["curve"]]
    assert [c["ridge"] for c in fit.report["curve"]] == grid
    assert fit.ridge == grid[int(np.argmin(curve))] and fit.ridge > 0
    assert fit.report["refit_on_all"] and fit.report["train"]["count"] == 114
    assert fit.report["num_train"] == 14 and fit.report["num_validation"] == 100
    assert math.isclose(fit.report["validation"]["mse"], min(curve))
    with pytest.raises(ValueError, match="validation"):
        fit_ridge([(theta, y)], ridge=grid)


def test_rank_deficient_collinear_coefficients_warn_and_give_minimum_norm():
    g = _gen(7)
    base = torch.randn(40, 3, generator=g, dtype=F64)
    theta = torch.cat([base, base[:, :1]], 1)  # column 3 duplicates column 0
    y = base @ torch.randn(3, 6, generator=g, dtype=F64) + 1.0
    with pytest.warns(RankDeficiencyWarning, match="rank 3"):
        fit = fit_ridge([(theta, y)], ridge=0.0)
    assert torch.isfinite(fit.weight).all()
    torch.testing.assert_close(fit.weight[0], fit.weight[3])  # minimum norm splits the weight evenly
    torch.testing.assert_close(theta @ fit.weight + fit.offset, y)
    assert fit.report["rank"] == 3 and fit.report["warnings"]


def test_fewer_samples_than_parameters_and_constant_coefficients():
    g = _gen(8)
    theta = torch.randn(3, 6, generator=g, dtype=F64)
    theta[:, 5] = 0.25  # constant over the training set
    y = torch.randn(3, 10, generator=g, dtype=F64)
    with pytest.warns(RankDeficiencyWarning) as rec:
        fit = fit_ridge([(theta, y)], ridge=0.0)
    text = " ".join(str(r.message) for r in rec)
    assert "only 3 training samples" in text and "constant" in text
    assert torch.isfinite(fit.weight).all() and torch.all(fit.weight[5] == 0)
    torch.testing.assert_close(theta @ fit.weight + fit.offset, y)  # interpolates, minimum norm
    # a single sample: the mean is the only sensible answer
    with pytest.warns(RankDeficiencyWarning):
        one = fit_ridge([(theta[:1], y[:1])], ridge=1e-3)
    assert torch.all(one.weight == 0)
    torch.testing.assert_close(one.offset, y[0])


def test_duplicated_samples():
    theta, y, _, _ = _linear_problem(30, 4, 8, noise=0.2, seed=9)
    once = fit_ridge([(theta, y)], ridge=1e-3)
    twice = fit_ridge([(theta, y), (theta, y)], ridge=1e-3)  # every sample duplicated: same solution
    torch.testing.assert_close(once.weight, twice.weight, atol=1e-10, rtol=0)
    # only two distinct samples repeated many times: rank deficient, finite, fits them
    few = theta[:2].repeat(10, 1)
    with pytest.warns(RankDeficiencyWarning):
        fit = fit_ridge([(few, y[:2].repeat(10, 1))], ridge=0.0)
    assert torch.isfinite(fit.weight).all()
    torch.testing.assert_close(theta[:2] @ fit.weight + fit.offset, y[:2])


# ---------------------------------------------------------------------------------------------- training sets
def test_fit_from_training_set_recovers_linear_transfer_exactly(tmp_path):
    truth = _random_regression(16, "vector", bands=2, coefficients=["shape:0", "shape:3", "expression:1"],
                               seed=10, dtype=torch.float32)
    ts = _write_training_set(tmp_path / "set", truth, num_samples=40, shard_size=10)
    reg, report = fit_from_training_set(ts, params=["shape:0", "shape:3", "expression:1"], progress=False)
    assert reg.model_hash == "abcdef0123456789" and reg.coefficients == truth.coefficients
    torch.testing.assert_close(reg.basis, truth.basis, atol=2e-5, rtol=1e-5)
    assert report["holdout"]["validation_shards"] == [3] and report["num_train"] == 30
    assert report["validation"]["relative"] < 1e-5 and len(report["curve"]) > 1
    assert ts.loads == 4  # one pass: every shard read once
    assert reg.metadata["training"]["bake_settings"]["rays"] == 64
    # wrong kind requested
    with pytest.raises(ValueError, match="matrix"):
        fit_from_training_set(ts, params=["shape:0"], kind="matrix", progress=False)


def test_fit_from_single_shard_holds_out_rows_and_adam_agrees_with_ridge(tmp_path):
    truth = _random_regression(6, "matrix", bands=2, coefficients={"shape": 2}, seed=11, dtype=torch.float32)
    with torch.no_grad():
        truth.basis[:-1] *= 0.1
    ts = _write_training_set(tmp_path / "one", truth, num_samples=40, shard_size=40, noise=1e-3)
    ridge_reg, ridge_rep = fit_from_training_set(ts, params={"shape": 2}, progress=False)
    assert ridge_rep["holdout"]["row_modulus"] == 5 and ridge_rep["num_validation"] == 8
    adam_reg, adam_rep = fit_from_training_set(ts, params={"shape": 2}, method="adam", progress=False,
                                               adam={"epochs": 60, "lr": 0.1, "batch_size": 8})
    assert adam_rep["method"] == "adam" and adam_rep["time_s"]["total"] > 0
    assert adam_rep["validation"]["rmse"] < 3 * ridge_rep["validation"]["rmse"] + 2e-3
    torch.testing.assert_close(adam_reg.basis, ridge_reg.basis, atol=3e-3, rtol=0)
    assert not adam_reg.basis.requires_grad


def test_adam_fine_tunes_from_current_weights_and_evaluate_matches_statistics():
    theta, y, _, _ = _linear_problem(64, 3, 12, noise=0.05, seed=12, dtype=torch.float32)
    fit = fit_ridge([(theta, y)], ridge=0.0)
    reg = fit.to_module(2, "vector")
    before = evaluate_regression(reg, _batches(theta, y, 10))
    stats = fit.report["train"]
    assert math.isclose(before["mse"], stats["mse"], rel_tol=1e-3)
    report = fit_adam(reg, lambda: _batches(theta, y, 16), epochs=3, lr=1e-4, reset=False)
    assert report["train"]["mse"] < 1.05 * before["mse"]  # starts at the optimum and stays there
    assert len(report["epochs"]) == 3


def test_split_holdout_rules():
    assert split_holdout(10, 0.2) == (list(range(8)), [8, 9], 0)
    assert split_holdout(2, 0.9) == ([0], [1], 0)
    assert split_holdout(1, 0.25) == ([0], [], 4)
    assert split_holdout(4, 0.0) == ([0, 1, 2, 3], [], 0)
    assert split_holdout(4, 0.2, holdout_shards=[0, -1]) == ([1, 2], [0, 3], 0)
    with pytest.raises(ValueError):
        split_holdout(1, 0.5, holdout_shards=[0])


@pytest.fixture(scope="module")
def small_model():
    from momoprt_torch.morphable.synthetic import synthetic_model

    return synthetic_model(resolution=12, population=40, num_shape=6, num_expression=4)


@pytest.mark.parametrize("kind", ["vector", "matrix"])
def test_fit_from_a_real_baked_training_set_matches_a_dense_solve(tmp_path, small_model, kind):
    from momoprt_torch.prt.dataset import TrainingSet, bake_training_set

    model = small_model
    verts = torch.arange(0, model.num_vertices, 3)  # the bake covers a subset of the vertices
    bake_training_set(model, tmp_path / "set", bands=2, kind=kind, num_rays=64, n=24, k=2, shard_size=6,
                      vertex_mask=verts, progress=False)
    ts = TrainingSet(tmp_path / "set")
    params = {"shape": 2, "expression": 2}
    reg, report = fit_from_training_set(str(tmp_path / "set"), params=params, ridge=0.0, holdout_fraction=0.0,
                                        model=model, kind=kind, progress=False)
    assert reg.kind == kind and reg.model_hash == model.model_hash() and torch.equal(reg.vertex_index, verts)
    # the streamed solve equals a dense least-squares solve on all data at once
    data = ts.load_all()
    theta = theta_from_coefficients(data["shape"], data["expression"], parse_coefficients(params)).double()
    x = np.concatenate([theta.numpy(), np.ones((len(theta), 1))], 1)
    sol, *_ = np.linalg.lstsq(x, data["transfer"].reshape(len(theta), -1).double().numpy(), rcond=None)
    np.testing.assert_allclose(reg.basis.reshape(5, -1).double().numpy(), sol, rtol=1e-4, atol=1e-5)
    assert report["num_train"] == 24 and report["train"]["relative"] < 0.1
    json.dumps(report)  # the report is plain JSON
    np.testing.assert_allclose(report["theta_std"], theta.std(0, unbiased=False).numpy(), rtol=1e-6)
    # a ridge search on held-out shards, checkpoint bound to the model
    reg2, report2 = fit_from_training_set(ts, params=params, ridge_grid=[0.0, 1e-3, 1e-1], progress=False)
    assert report2["holdout"]["validation_shards"] == [3] and len(report2["curve"]) == 3
    path = reg2.save(tmp_path / "transfer.safetensors", metadata={"report": report2})
    assert TransferRegression.load(path,
                                   model=model).metadata["training"]["bake_settings"]["bake"]["kind"] == kind
    with pytest.raises(ModelMismatchError):
        TransferRegression.load(path, model=_tiny_model())
    with pytest.raises(ModelMismatchError):
        fit_from_training_set(ts, params=params, ridge=0.0, model=_tiny_model(), progress=False)


# ---------------------------------------------------------------------------------------------- persistence
def test_save_load_round_trip_with_metadata(tmp_path):
    model = _tiny_model(0)
    reg = _random_regression(12, "matrix", bands=2, dtype=torch.float32)
    reg.model_hash = model.model_hash()
    reg.metadata["training"] = {"ridge": 1e-4}
    sub = reg.subset(torch.tensor([1, 5, 7]))
    path = sub.save(tmp_path / "ckpt" / "transfer.safetensors", metadata={"note": "test"})
    meta = TransferRegression.read_metadata(path)
    assert meta["model_hash"] == model.model_hash() and meta["kind"] == "matrix" and meta["bands"] == 2
    assert meta["coefficients"] == sub.coefficient_names and meta["metadata"]["note"] == "test"
    assert meta["metadata"]["training"]["ridge"] == 1e-4 and "torch" in meta["versions"]
    back = TransferRegression.load(path, model=model)
    assert torch.equal(back.basis, sub.basis) and back.vertex_index.tolist() == [1, 5, 7]
    assert TransferRegression.load(path, dtype=F64).dtype == F64


def test_loading_against_another_model_is_refused(tmp_path):
    model, other = _tiny_model(0), _tiny_model(1)
    reg = TransferRegression(12, 2, model_hash=model.model_hash())
    path = reg.save(tmp_path / "t.safetensors")
    with pytest.raises(ModelMismatchError) as err:
        TransferRegression.load(path, model=other)
    assert model.model_hash() in str(err.value) and other.model_hash() in str(err.value)
    with pytest.raises(ModelMismatchError):
        TransferRegression.load(path, model="0000000000000000")
    with pytest.raises(ModelMismatchError, match="vertices"):
        # covers too many vertices
        TransferRegression(20, 2, model_hash=model.model_hash()).check_model(model)
    (tmp_path / "junk.safetensors").write_bytes(b"")
    save_file({"x": torch.zeros(1)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(ValueError, match="not a"):
        TransferRegression.load(tmp_path / "other.safetensors")


# ---------------------------------------------------------------------------------------------- guide example
GUIDE = Path(__file__).resolve().parents[1] / "docs" / "guide.md"


def _example_code():
    """The user guide's regression example (marked ``<!-- example: transfer-regression -->``)."""
    pattern = r"<!-- example: transfer-regression -->\s*```python\n(.*?)```"
    m = re.search(pattern, GUIDE.read_text(), re.DOTALL)
    return m.group(1) if m else None


def test_readme_example_runs(tmp_path, monkeypatch):
    code = _example_code()
    assert code is not None, "docs/guide.md: example marker '<!-- example: transfer-regression -->' not found"
    from momoprt_torch import load_model

    model = load_model("synthetic")
    # A real (unshadowed) training set of the model: the local transfer of 40 random shapes.
    coeffs = list(DEFAULT_COEFFICIENTS)
    batches = []
    for i in range(4):
        c = model.sample(_gen(i), batch=10)
        normals = model.vertex_normals(model(c["shape"], c["expression"]))
        batches.append(
            (
                theta_from_coefficients(c["shape"], c["expression"], coeffs),
                local_transfer(normals, 3).reshape(10, -1),
            )
        )
    fit = fit_ridge(batches, ridge=1e-6)
    fit.to_module(3, "vector", coeffs, model_hash=model.model_hash()).save(tmp_path / "momoprt.safetensors")
    monkeypatch.chdir(tmp_path)
    # The example builds the same synthetic model; hand it the one built above (it is deterministic)
    # instead of building it a second time.
    from momoprt_torch import morphable

    real_load = morphable.load_model
    monkeypatch.setattr(
        morphable,
        "load_model",
        lambda *a, **k: model if (a, k) == (("synthetic",), {}) else real_load(*a, **k),
    )
    scope = {}
    exec(compile(code, "docs/guide.md example", "exec"), scope)  # noqa: S102 (running the documented example is the test)
    assert scope["loss"].item() < 1e-3 * scope["first_loss"]
    torch.testing.assert_close(scope["shape"][0, :3].detach(), scope["true_shape"][0, :3], atol=0.05, rtol=0)


# ------------------------------------------------------------------------------------------- configs, scripts
REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["ridge", "adam"])
def test_regression_configs_instantiate_and_fit(tmp_path, name):
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    truth = _random_regression(
        5, "vector", bands=2, coefficients=["shape:0", "expression:1"], seed=13, dtype=torch.float32
    )
    ts = _write_training_set(tmp_path / "set", truth, num_samples=30, shard_size=10)
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        # adam inherits ridge's
        cfg = compose(config_name="train", overrides=[f"regression={name}"]).regression
    OmegaConf.set_struct(cfg, False)
    cfg.params = ["shape:0", "expression:1"]
    cfg.progress = False
    if name == "adam":
        cfg.adam.epochs = 100
    fit = instantiate(cfg)
    reg, report = fit(ts)
    assert report["method"] == name and reg.coefficient_names == ["shape:0", "expression:1"]
    assert report["validation"]["relative"] < (1e-5 if name == "ridge" else 2e-2)


def test_benchmark_script_writes_json_and_table(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "run"
    cmd = [
        sys.executable,
        str(REPO / "scripts" / "benchmark_regression.py"),
        "vertices=[300]",
        "params=[6]",
        "batch=[1,2]",
        "repeats=2",
        "warmup=1",
        "min_time=0",
        "threads=1",
        f"hydra.run.dir={out}",
    ]
    res = subprocess.run(cmd, check=False, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    result = json.loads((out / "benchmark_regression.json").read_text())
    assert len(result["rows"]) == 4 and {r["kind"] for r in result["rows"]} == {"vector", "matrix"}
    assert all(
        r["seconds"]["matmul"] > 0 and r["auto_order"] in ("theta_first", "light_first")
        for r in result["rows"]
    )
    table = (out / "benchmark_regression.md").read_text()
    assert table.startswith("| kind | V | P | B |") and table.count("\n| vector") == 2
