"""The transfer at its limit: low-rank compression, pruning of unshadowed rows, and the renderer's
shadow-residual path for transfers of some vertices only."""

from __future__ import annotations

import pytest
import torch

from momoprt_torch import TransferRegression, load_model
from momoprt_torch.rendering import face_camera, render
from momoprt_torch.rendering.renderer import expand_transfer
from momoprt_torch.sh import light_preset

EYE = torch.eye(9).reshape(81)


def _regression(rank: int | None = None, num_vertices: int = 120, params: int = 12, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    coeffs = {"shape": params - 4, "expression": 4}
    if rank is None:
        w = torch.randn(params, num_vertices, 81, generator=g) * 0.01
    else:  # exactly rank-`rank` weights
        w = torch.einsum("rvd,rp->pvd", torch.randn(rank, num_vertices, 81, generator=g) * 0.01,
                         torch.randn(rank, params, generator=g))
    offset = EYE + torch.randn(num_vertices, 81, generator=g) * 0.02
    return TransferRegression(num_vertices, 3, "matrix", coeffs, weight=w, offset=offset)


def test_compress_is_exact_at_the_weights_rank_and_keeps_the_api(tmp_path):
    reg = _regression(rank=3)
    small = reg.compress(3)
    assert (small.rank, small.num_params, small.compressed) == (3, 12, True)
    theta = torch.randn(5, 12, requires_grad=True)
    torch.testing.assert_close(small(theta), reg(theta), atol=2e-6, rtol=0)
    light, n = torch.randn(9, 3), torch.nn.functional.normalize(torch.randn(5, 120, 3), dim=-1)
    torch.testing.assert_close(small.irradiance(theta, light, n), reg.irradiance(theta, light, n), atol=1e-5,
                               rtol=0)
    small.irradiance(theta, light, n).sum().backward()
    assert theta.grad is not None and bool(torch.isfinite(theta.grad).all())
    torch.testing.assert_close(small.W, reg.W, atol=2e-6, rtol=0)
    again = TransferRegression.load(small.save(tmp_path / "small.safetensors"))
    assert again.rank == 3 and torch.equal(again.mixing, small.mixing)
    torch.testing.assert_close(again(theta.detach()), small(theta.detach()), atol=0, rtol=0)
    assert reg.compress(50).rank == 12  # a rank >= P keeps every direction


def test_compress_error_is_the_eckart_young_bound():
    """The weights' truncation error equals the discarded singular values of an independent SVD."""
    reg = _regression()
    w = reg.weight.reshape(12, -1).double()
    s = torch.linalg.svdvals(w)
    for rank in (1, 4, 8):
        err = (reg.compress(rank).W.double() - reg.W.double()).pow(2).sum().sqrt()
        assert float(err) == pytest.approx(float(s[rank:].pow(2).sum().sqrt()), rel=1e-4)
    # weighting by the coefficients' RMS (scale) optimises the error at that RMS instead
    scale = torch.linspace(0.2, 2.0, 12)
    theta = torch.randn(2000, 12, generator=torch.Generator().manual_seed(1)) * scale
    plain, weighted = reg.compress(4), reg.compress(4, scale=scale)
    err = [float((m(theta) - reg(theta)).pow(2).mean()) for m in (plain, weighted)]
    assert err[1] < err[0]
    with pytest.raises(ValueError, match="rank"):
        reg.compress(0)
    with pytest.raises(ValueError, match="scale"):
        reg.compress(2, scale=[1.0, -1.0])


def test_shadow_bound_bounds_and_prune_keeps_the_shadowed_rows():
    reg = _regression()
    with torch.no_grad():
        reg.basis[:, :40] = 0.0
        reg.basis[-1, :40] = EYE  # 40 rows unshadowed for every theta
    bound = reg.shadow_bound(ranges=2.0)
    theta = (torch.rand(500, 12, generator=torch.Generator().manual_seed(2)) * 4 - 2)
    dev = (reg(theta).reshape(500, 120, 81) - EYE).abs().amax(-1).amax(0)
    assert bool((dev <= bound + 1e-6).all()) and float(bound[:40].max()) == 0.0
    pruned = reg.prune(0.0, ranges=2.0)
    assert pruned.num_vertices == 80 and torch.equal(pruned.vertex_index, torch.arange(40, 120))
    assert pruned.metadata["pruned"] == {"tolerance": 0.0, "kept": 80, "of": 120, "by": "bound"}
    # measured on samples: the deviation is the maximum over them, never above the worst-case bound
    dev = reg.shadow_deviation(theta)
    torch.testing.assert_close(dev, (reg(theta).reshape(500, 120, 81) - EYE).abs().amax(-1).amax(0))
    assert bool((dev <= bound + 1e-6).all()) and float(dev[40:].min()) > 0
    by_samples = reg.prune(float(dev[40:].median()), theta=theta)
    assert by_samples.num_vertices == int((dev > dev[40:].median()).sum())
    with pytest.raises(ValueError, match="tolerance"):
        reg.prune(float("nan"))
    vec = TransferRegression(10, 3, "vector")
    with pytest.raises(ValueError, match="matrix transfer only"):
        vec.prune(0.1)


@pytest.fixture(scope="module")
def head():
    model = load_model("synthetic", resolution=32)
    v = model.mean[None]
    return model, v, model.vertex_normals(v), face_camera(64, distance=600.0, field_of_view_mm=260.0)


@pytest.mark.parametrize("regions", [["face"], ["nose"]])  # most pixels touched / few: both branches
def test_render_with_a_transfer_of_some_vertices_equals_the_expanded_transfer(head, regions):
    model, v, n, cam = head
    idx = model.region_indices(regions)
    g = torch.Generator().manual_seed(3)
    basis = torch.randn(3, idx.numel(), 81, generator=g) * 0.05
    basis[-1] += EYE
    reg = TransferRegression(idx.numel(), 3, "matrix", {"shape": 2}, basis=basis, vertex_index=idx)
    theta = torch.randn(1, 2, generator=g)
    for light in (light_preset("side"), torch.stack([light_preset("side"), light_preset("ambient")])):
        a = render(v.expand(light.dim() - 1, -1, -1), model.faces, model.albedo(), light, cam,
                   shading="momo_prt", transfer=reg, theta=theta)
        full = expand_transfer(reg(theta), idx, n.expand(light.dim() - 1, -1, -1))
        b = render(v.expand(light.dim() - 1, -1, -1), model.faces, model.albedo(), light, cam,
                   shading="momo_prt", transfer=full)
        torch.testing.assert_close(a.image, b.image, atol=2e-6, rtol=0)
        torch.testing.assert_close(a.pixel_irradiance, b.pixel_irradiance, atol=2e-5, rtol=0)


def test_transfer_limit_study_runs_tiny_and_measures(tmp_path, checkpoint):
    """The study end to end on the tiny synthetic checkpoint: every variant measured, outputs written."""
    from momoprt_torch.experiments.transfer_limit import TransferLimitSettings, run_transfer_limit

    model = load_model("synthetic", resolution=24)
    reg = TransferRegression.load(checkpoint, model=model)
    settings = TransferLimitSettings(ranks=[1], tolerances=[0.05], faces=1, width=32, lights=["side"],
                                     bake_rays=16, reference_rays=32, prune_samples=4, repeats=2)
    m = run_transfer_limit(model, reg, tmp_path, settings, checkpoint=str(checkpoint))
    rows = {r["variant"]: r for r in m["rows"]}
    assert list(rows) == ["local", "full", "rank 1", "prune 0.05", "rank 1, prune 0.05",
                          "full | vertex shadow",
                          "rank 1 | vertex shadow", "prune 0.05 | vertex shadow",
                          "rank 1, prune 0.05 | vertex shadow"]
    assert rows["full | vertex shadow"]["error_side"] > 0.0  # not the same shading as per pixel
    full = rows["full"]
    assert full["error_side"] == 0.0 and full["cost"] == 0.0 and full["rows"] == reg.num_vertices
    assert full["rank"] == reg.num_params and full["error_side_truth"] > 0.0
    assert rows["local"]["error_side_truth"] > full["error_side_truth"]  # the regression beats no shadows
    assert rows["prune 0.05"]["rows"] < full["rows"]
    assert all(r["bake_ms"] > r["regression_ms"] > 0 for name, r in rows.items() if name != "local")
    for f in ("transfer_limit.json", "transfer_limit.md", "transfer_limit.png", "metrics.json"):
        assert (tmp_path / f).stat().st_size > 100


def test_transferred_light_contracts_the_light_once_and_matches_forming_t():
    reg = _regression()
    theta = torch.randn(3, 12, generator=torch.Generator().manual_seed(4))
    light = torch.randn(9, 3, generator=torch.Generator().manual_seed(5))
    formed = reg(theta) @ light
    with torch.no_grad():
        cached = reg.transferred_light(theta, light)
        again = reg.transferred_light(theta, light)
    torch.testing.assert_close(cached, formed, atol=1e-5, rtol=0)
    assert torch.equal(cached, again)
    with torch.no_grad():
        reg.basis[0] += 0.1  # an in-place change of the basis invalidates the cached contraction
        torch.testing.assert_close(reg.transferred_light(theta, light), reg(theta) @ light, atol=1e-5, rtol=0)
    th = theta.clone().requires_grad_(True)
    reg.transferred_light(th, light).sum().backward()
    assert th.grad is not None and bool(torch.isfinite(th.grad).all())
    lit = light.clone().requires_grad_(True)  # a light that wants gradients is never cached
    reg.transferred_light(theta, lit).sum().backward()
    assert lit.grad is not None


def test_shadow_per_vertex_is_close_to_per_pixel_and_exact_without_shadows(head):
    model, v, _, cam = head
    idx = model.region_indices(["face"])
    g = torch.Generator().manual_seed(6)
    basis = torch.randn(3, idx.numel(), 81, generator=g) * 0.02
    basis[-1] += EYE
    reg = TransferRegression(idx.numel(), 3, "matrix", {"shape": 2}, basis=basis, vertex_index=idx)
    theta = torch.randn(1, 2, generator=g)
    light = light_preset("side")
    kw = {"shading": "momo_prt", "transfer": reg, "theta": theta}
    exact = render(v, model.faces, model.albedo(), light, cam, **kw)
    cheap = render(v, model.faces, model.albedo(), light, cam, shadow_per_pixel=False, **kw)
    local = render(v, model.faces, model.albedo(), light, cam)
    shadow = (exact.image - local.image).abs().max()
    diff = (cheap.image - exact.image).abs().max()
    assert 0 < diff < 0.25 * shadow  # measured 0.157 of the (random) shadow term on this seeded head
    nothing = TransferRegression.from_constant(EYE.view(9, 9).expand(idx.numel(), 9, 9), {"shape": 2},
                                               vertex_index=idx)
    flat = render(v, model.faces, model.albedo(), light, cam, shading="momo_prt", transfer=nothing,
                  theta=theta, shadow_per_pixel=False)
    torch.testing.assert_close(flat.image, local.image, atol=1e-6, rtol=0)
