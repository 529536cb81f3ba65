"""The analysis-by-synthesis fitter (momoprt_torch.fitting.fitter)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.checks import ShapeError
from momoprt_torch.fitting import (
    FitLoss,
    FitResult,
    Fitter,
    Schedule,
    Stage,
    default_camera,
    fit,
    pose_from_landmarks,
)
from momoprt_torch.prt import bake_training_set, bake_transfer
from momoprt_torch.regression import fit_from_training_set
from momoprt_torch.rendering import render
from momoprt_torch.sh import side_light
from momoprt_torch.transfer import TransferRegression

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SIZE = 32


@pytest.fixture(scope="module")
def model():
    # Built before the thread count changes: the model's numbers (and hash) may depend on it.
    m = load_model("synthetic", resolution=24)
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield m
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def regression(model, tmp_path_factory):
    """A real (tiny) MoMo-PRT regression: a 6-shape matrix training set of the face, ridge fit."""
    folder = tmp_path_factory.mktemp("ts")
    ts = bake_training_set(model, folder, kind="matrix", num_rays=32, n=6, k=1, shard_size=3,
                           vertex_mask=model.region_mask(["face"]), progress=False)
    reg, _ = fit_from_training_set(ts, params=["shape:0", "expression:0"], model=model, ridge=1e-3,
                                   holdout_fraction=0.0, progress=False)
    return reg


@pytest.fixture(scope="module")
def scene(model):
    """A face sample at the default camera with its full-PRT bake and projected landmarks."""
    cam = default_camera(model, SIZE)
    c = model.sample(torch.Generator().manual_seed(3), sigma=0.8)
    v = model(c["shape"], c["expression"])
    baked = bake_transfer(v[0], model.faces, kind="matrix", num_rays=64, progress=False, return_ao=False)
    lm = cam.project_points(v[:, model.landmarks])[0]
    return {"camera": cam, "coefficients": c, "vertices": v, "albedo": model.albedo(c["color"]),
            "transfer": baked.transfer, "landmarks": lm}


def tiny_schedule(iterations=8, landmarks=4, **kw):
    return Schedule(stages=[
        Stage("landmarks", landmarks, ("rotation", "translation", "shape"), {"image": 0.0, "landmarks": 1.0}),
        Stage("photometric", iterations, ("shape", "expression", "color", "rotation", "translation", "light"),
              {"image": 1.0, "landmarks": 1e-4, "shape": 1e-4, "expression": 1e-4, "color": 1e-4}),
    ], min_iterations=1000, **kw)


def _finite_history(res: FitResult) -> bool:
    """Every total is finite; other terms are finite or NaN (= not evaluated in that stage), never inf."""
    if not all(math.isfinite(v) for v in res.history["total"]):
        return False
    return all(math.isfinite(v) or math.isnan(v) for vals in res.history.values() for v in vals)


# --------------------------------------------------------------------------------------------- light
@pytest.mark.parametrize("shading", ["local", "momo_prt", "full_prt"])
def test_closed_form_light_recovers_the_true_light_exactly(model, regression, scene, shading):
    light = side_light(3)
    c = scene["coefficients"]
    if shading == "local":
        kw, fkw = {}, {}
    elif shading == "momo_prt":
        kw = {"transfer": regression,
              "theta": regression.theta_from_coefficients(c["shape"], c["expression"])}
        fkw = {"transfer": regression}
    else:
        kw = fkw = {"transfer": scene["transfer"]}
    target = render(scene["vertices"], model.faces, scene["albedo"], light, scene["camera"], shading=shading,
                    cull_backfaces=True, **kw).image
    fitter = Fitter(model, scene["camera"], shading=shading,
                    illumination={"prior_weight": 0.0, "saturation": None}, **fkw).initialise(**c)
    step = fitter(target)
    assert torch.allclose(step.light[0], light, atol=2e-4, rtol=1e-4)
    assert torch.allclose(step.image, target, atol=1e-4)
    assert float(step.terms["image"]) < 1e-5


@pytest.mark.filterwarnings("ignore:MoMo-PRT with vector transfer")
@pytest.mark.parametrize("kind", ["matrix", "vector"])
def test_light_and_shading_from_transfer_rows_equal_the_expanded_transfer(model, regression, scene, kind):
    """The fit shades and solves the light from the regression's own rows (the unshadowed rest never
    materialised): the same light, radiance and shape gradients as the transfer expanded to every vertex."""
    from momoprt_torch.mesh import vertex_normals
    from momoprt_torch.rendering import interpolate_pixels, rasterize, shade_fragments
    from momoprt_torch.rendering.renderer import expand_transfer

    reg = regression
    if kind == "vector":  # the matrix regression's first row: a real vector transfer of the same rows
        reg = TransferRegression(reg.num_vertices, 3, "vector", coefficients=reg.coefficients,
                                 vertex_index=reg.vertex_index)
        with torch.no_grad():
            reg.basis.copy_(regression.basis.view(*regression.basis.shape[:2], 9, 9)[:, :, 0])
    c = scene["coefficients"]
    target = render(scene["vertices"], model.faces, scene["albedo"], side_light(3), scene["camera"],
                    cull_backfaces=True).image  # a local target: the light solve has residuals to fit
    fitter = Fitter(model, scene["camera"], shading="momo_prt", transfer=reg,
                    illumination={"prior_weight": 1e-3, "saturation": None}).initialise(**c)
    t, index = fitter.transfer_rows()
    assert index is not None and 0 < index.numel() < model.num_vertices
    verts = fitter.vertices()
    normals = vertex_normals(verts, model.faces)
    frags = rasterize(verts, model.faces, fitter.camera(), cull_backfaces=True)
    pw = interpolate_pixels(fitter.region_weight, frags)[:, 0].clamp(0.0, 1.0)
    albedo = fitter.albedo()
    full = expand_transfer(t, index, normals)
    outs = []
    for tt, ii in ((t, index), (full, None)):
        light = fitter.closed_form_light(frags, normals, albedo, tt, target, pw, ii)
        radiance, _ = shade_fragments(frags, normals, albedo, light, tt, True, transfer_vertices=ii)
        g = torch.autograd.grad(radiance.square().sum() + light.square().sum(), fitter.shape,
                                retain_graph=True)[0]
        outs.append((light, radiance, g))
    (l_rows, r_rows, g_rows), (l_full, r_full, g_full) = outs
    torch.testing.assert_close(l_rows, l_full, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(r_rows, r_full, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(g_rows, g_full, rtol=1e-4, atol=1e-4 * float(g_full.abs().max()))
    assert float(g_full.abs().max()) > 0
    # and the public transfer() still gives every vertex
    assert torch.equal(fitter.transfer(normals), full)


def test_closed_form_light_ignores_saturated_pixels(model, scene):
    light = side_light(3)
    target = render(scene["vertices"], model.faces, scene["albedo"], 3.0 * light, scene["camera"],
                    cull_backfaces=True).image
    clipped = target.clamp_max(0.6)
    assert float((target > 0.6).float().mean()) > 0.01
    fitter = Fitter(model, scene["camera"], illumination={"prior_weight": 0.0, "saturation": 0.6}).initialise(
        **scene["coefficients"])
    assert torch.allclose(fitter(clipped).light[0], 3.0 * light, atol=1e-3, rtol=1e-3)


def test_closed_form_light_is_finite_with_few_or_no_pixels(model, scene):
    # The face is far off to the side: only a sliver (or nothing) is visible.
    fitter = Fitter(model, scene["camera"]).initialise(translation=[160.0, 0.0, 0.0])
    step = fitter(torch.rand(1, SIZE, SIZE, 3))
    assert torch.isfinite(step.light).all() and torch.isfinite(step.total)
    fitter.initialise(translation=[5000.0, 0.0, 0.0])
    step = fitter(torch.rand(1, SIZE, SIZE, 3))
    assert not step.mask.any() and torch.isfinite(step.light).all() and float(step.terms["image"]) == 0.0
    step.total.backward()
    assert all(torch.isfinite(p.grad).all() for p in (fitter.shape, fitter.color) if p.grad is not None)


@pytest.mark.parametrize("part", ["color", "shape"])
def test_objective_gradcheck_through_the_closed_form_light(part):
    """float64: the image loss through the differentiable closed-form light (and, for the shape, the
    normals and barycentrics) matches finite differences."""
    m64 = load_model("synthetic", resolution=12, dtype=torch.float64)
    cam = default_camera(m64, 12)
    target = torch.rand(1, 12, 12, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    loss = FitLoss(weights={"shape": 0.0, "expression": 0.0, "color": 0.0, "landmarks": 0.0},
                   image={"robust": "l2"})
    fitter = Fitter(m64, cam, num_shape=2, num_color=2, loss=loss, illumination={"differentiable": True})
    del fitter._parameters[part]

    def objective(x):
        setattr(fitter, part, x)
        return fitter(target).total

    x = torch.tensor([[0.3, -0.2]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(objective, (x,), eps=1e-6, atol=1e-6, rtol=1e-4)


# --------------------------------------------------------------------------------------------- fitting
@pytest.mark.parametrize("shading", ["local", "momo_prt", "full_prt"])
def test_fit_each_shading_mode_decreases_the_loss(model, regression, scene, shading):
    target = render(scene["vertices"], model.faces, scene["albedo"], side_light(3), scene["camera"],
                    shading="full_prt", transfer=scene["transfer"]).image
    res = fit(target, model, scene["camera"], scene["landmarks"], shading=shading,
              transfer=regression if shading == "momo_prt" else None, schedule=tiny_schedule(),
              full_prt={"num_rays": 16, "rebake_every": 3}, progress=False)
    img = [v for v in res.history["image"] if math.isfinite(v)]
    assert len(img) == 8 and img[-1] < img[0]
    assert _finite_history(res)
    assert res.image.shape == (1, SIZE, SIZE, 3) and res.mask.dtype == torch.bool
    assert res.shape.shape == (1, model.num_shape) and res.light.shape == (1, 9, 3)
    assert torch.isfinite(res.vertices).all() and torch.isfinite(res.light).all()
    assert res.timings["iterations"] == 12 and len(res.history["seconds"]) == 12
    assert res.shading == shading
    if shading == "full_prt":
        assert res.timings["bakes"] == 3 + 1  # iterations 4, 7, 10 of the run (rebake_every 3) + final
    d = res.to_dict()
    assert set(d["coefficients"]) == {"shape", "expression", "color"} and "final_loss" in d


def test_fit_optimised_light_and_lbfgs(model, scene):
    target = render(scene["vertices"], model.faces, scene["albedo"], side_light(3), scene["camera"]).image
    for kw in ({"light_mode": "optimise"}, {"optimizer": "lbfgs"}):
        res = fit(target, model, scene["camera"], scene["landmarks"], schedule=tiny_schedule(5, 2),
                  progress=False, **kw)
        img = [v for v in res.history["image"] if math.isfinite(v)]
        assert img[-1] < img[0] and _finite_history(res), kw


def test_a_stage_optimizer_overrides_the_schedules(model, scene):
    """``Stage.optimizer`` picks the stage's optimiser: an L-BFGS stage inside an Adam schedule is exactly
    the same fit as that stage in an L-BFGS schedule, and not Adam's."""
    target = render(scene["vertices"], model.faces, scene["albedo"], side_light(3), scene["camera"]).image
    sched = tiny_schedule(3, 3)
    photometric = replace(sched.stages[-1], optimizer="lbfgs")
    own = replace(sched, stages=[photometric])
    whole = replace(sched, stages=[sched.stages[-1]], optimizer="lbfgs")
    adam = replace(sched, stages=[sched.stages[-1]])
    res = {k: fit(target, model, scene["camera"], scene["landmarks"], schedule=s, progress=False)
           for k, s in (("own", own), ("whole", whole), ("adam", adam))}
    assert torch.equal(res["own"].shape, res["whole"].shape)
    assert not torch.allclose(res["own"].shape, res["adam"].shape)
    with pytest.raises(ValueError, match=r"stage 'p': optimizer: expected one of"):
        Stage("p", optimizer="sgd")


def test_fit_recovers_a_shape_better_than_the_mean(model, scene):
    """A local-model target is explained exactly at the truth: the fitted face is much closer to it than
    the mean face the fit starts from (a tiny image constrains the 24 shape components only loosely)."""
    target = render(scene["vertices"], model.faces, scene["albedo"], side_light(3), scene["camera"]).image
    sched = Schedule(stages=[Stage("photometric", 100, ("shape", "expression", "color"),
                                   {"image": 1.0, "landmarks": 1e-3, "shape": 2e-5, "expression": 2e-5,
                                    "color": 2e-5})],
                     lr={"shape": 0.1}, min_iterations=1000)
    res = fit(target, model, scene["camera"], scene["landmarks"], schedule=sched, init_pose="none",
              image_regions=["face"], progress=False)
    face = model.region_mask(["face"])
    truth = scene["vertices"][0]
    err = (res.vertices[0] - truth).norm(dim=-1)[face].square().mean().sqrt()
    err0 = (model.mean - truth).norm(dim=-1)[face].square().mean().sqrt()
    assert float(err) < 0.7 * float(err0)
    aerr = (res.albedo[0] - scene["albedo"][0])[face].square().mean().sqrt()
    aerr0 = (model.albedo()[0] - scene["albedo"][0])[face].square().mean().sqrt()
    assert float(aerr) < 0.7 * float(aerr0)


def test_landmarks_outside_the_image_or_missing(model, scene):
    target = render(scene["vertices"], model.faces, scene["albedo"], side_light(3), scene["camera"]).image
    lm = scene["landmarks"].clone()
    lm[:10] = float("nan")                      # missing
    lm[10:20] = torch.tensor([-50.0, 5 * SIZE])  # outside the image
    vis = torch.ones(68, dtype=torch.bool)
    vis[20:25] = False
    res = fit(target, model, scene["camera"], lm, vis, schedule=tiny_schedule(4, 4), progress=False)
    assert _finite_history(res) and torch.isfinite(res.translation).all()
    # nothing usable: the pose initialisation is skipped with a warning, the landmark stage does nothing
    with pytest.warns(UserWarning, match="no pose from the landmarks"):
        res = fit(target, model, scene["camera"], torch.full((68, 2), float("nan")),
                  schedule=tiny_schedule(4, 4), progress=False)
    assert _finite_history(res)
    assert all(v == 0.0 for v, s in zip(res.history["landmarks"], res.history["stage"]) if s == 0)


def test_fit_a_target_the_model_cannot_explain(model, scene):
    noise = torch.rand(1, SIZE, SIZE, 3, generator=torch.Generator().manual_seed(1))
    res = fit(noise, model, scene["camera"], schedule=tiny_schedule(10, 0), progress=False)
    img = [v for v in res.history["image"] if math.isfinite(v)]
    assert img[-1] < img[0] and _finite_history(res)
    assert torch.isfinite(res.light).all() and torch.isfinite(res.shape).all()


def test_fit_is_deterministic_and_module_equals_function(model, scene):
    target = render(scene["vertices"], model.faces, scene["albedo"], side_light(3), scene["camera"]).image
    runs = [fit(target, model, scene["camera"], scene["landmarks"], schedule=tiny_schedule(4, 3),
                progress=False, seed=7) for _ in range(2)]
    assert runs[0].history["total"] == runs[1].history["total"]
    for name in ("shape", "expression", "color", "axis_angle", "translation", "light", "image"):
        assert torch.equal(getattr(runs[0], name), getattr(runs[1], name)), name
    fitter = Fitter(model, scene["camera"])
    fitter.initialise_pose_from_landmarks(scene["landmarks"])
    res = fitter.fit(target, scene["landmarks"], schedule=tiny_schedule(4, 3), progress=False)
    assert torch.equal(res.shape, runs[0].shape) and torch.equal(res.image, runs[0].image)


def test_early_stopping(model, scene):
    target = render(scene["vertices"], model.faces, scene["albedo"], side_light(3), scene["camera"]).image
    sched = Schedule(stages=[Stage("photometric", 200, ("color",), {"image": 1.0})], tolerance=0.5, window=3,
                     min_iterations=6)
    res = fit(target, model, scene["camera"], schedule=sched, init={"shape": scene["coefficients"]["shape"]},
              progress=False)
    assert res.stages[0]["stopped_early"] and res.stages[0]["iterations"] < 200


def test_blendshape_expressions_stay_in_range(model, scene):
    blend = load_model("synthetic", resolution=16)
    blend.expression_range = (0.0, 1.0)
    cam = default_camera(blend, 24)
    c = {"shape": torch.zeros(1, blend.num_shape),
         "expression": torch.tensor([[0.9, 0.0, 0.6, 0, 0, 0, 0, 0]])}
    v = blend(c["shape"], c["expression"])
    target = render(v, blend.faces, blend.albedo(), side_light(3), cam).image
    sched = Schedule(stages=[Stage("p", 15, ("expression",), {"image": 1.0})], lr={"expression": 0.3},
                     min_iterations=100)
    for mode in ("project", "sigmoid"):
        res = fit(target, blend, cam, schedule=sched, expression_mode=mode, init_pose="none", progress=False)
        assert float(res.expression.min()) >= 0.0 and float(res.expression.max()) <= 1.0, mode
        img = [x for x in res.history["image"] if math.isfinite(x)]
        assert img[-1] < img[0]


def test_pose_from_landmarks_recovers_a_known_pose(model):
    cam = default_camera(model, 256)
    aa = torch.tensor([0.05, -0.25, 0.08])
    tr = torch.tensor([8.0, -5.0, 30.0])
    pts = model.mean[model.landmarks]
    uv = cam.with_pose(aa, tr).project_points(pts)[0]
    est_aa, est_tr = pose_from_landmarks(pts, uv, cam)
    # POSIT is exact for noise-free perspective projections
    assert torch.allclose(est_aa, aa, atol=1e-3)
    assert torch.allclose(est_tr, tr, atol=0.5)
    # the landmark stage keeps it there; from a wrong start it gets close
    noisy = uv + torch.randn(uv.shape, generator=torch.Generator().manual_seed(0))
    fitter = Fitter(model, cam).initialise(axis_angle=est_aa + 0.05, translation=est_tr + 5.0)
    res = fitter.fit(None, noisy, schedule=Schedule(stages=[Stage("lm", 60, ("rotation", "translation"),
                                                                {"landmarks": 1.0})], min_iterations=1000),
                     progress=False)
    assert torch.allclose(res.axis_angle[0], aa, atol=0.02) and torch.allclose(res.translation[0], tr,
                                                                               atol=5.0)


def test_batch_of_targets(model, scene):
    target = render(scene["vertices"], model.faces, scene["albedo"], side_light(3), scene["camera"]).image
    batch = torch.cat([target, target.flip(2)])
    res = fit(batch, model, scene["camera"], schedule=tiny_schedule(3, 0), progress=False)
    assert res.image.shape == (2, SIZE, SIZE, 3) and res.light.shape == (2, 9, 3)
    assert not torch.equal(res.light[0], res.light[1])


def test_bad_input(model, regression, scene):
    cam = scene["camera"]
    with pytest.raises(ShapeError, match="target"):
        fit(torch.zeros(SIZE, SIZE + 1, 3), model, cam, progress=False)
    with pytest.raises(ValueError, match="shading"):
        Fitter(model, cam, shading="phong")
    with pytest.raises(ValueError, match="needs transfer"):
        Fitter(model, cam, shading="momo_prt")
    with pytest.raises(TypeError, match="full_prt"):
        Fitter(model, cam, shading="full_prt", transfer=regression)
    with pytest.raises(ValueError, match="light_mode"):
        Fitter(model, cam, light_mode="guess")
    with pytest.raises(ValueError, match="unknown parameter groups"):
        Stage("x", 3, ("nose",))
    with pytest.raises(ValueError, match="unknown loss terms"):
        Stage("x", 3, ("shape",), {"beauty": 1.0})
    with pytest.raises(ValueError, match="finite"):
        fit(torch.full((1, SIZE, SIZE, 3), float("nan")), model, cam, progress=False)
    with pytest.raises(ShapeError, match="landmarks"):
        fit(torch.zeros(1, SIZE, SIZE, 3), model, cam, torch.zeros(5, 2), progress=False)
    with pytest.raises(ValueError, match="at least 4"):
        pose_from_landmarks(model.mean[:3], torch.zeros(3, 2), cam)


def test_schedule_presets_are_the_fit_group_options():
    """fit=default / fit=fast compose the library's presets (one home); a YAML schedule extends them."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    from momoprt_torch.config_store import register_configs

    register_configs()
    for name, preset in (("default", Schedule.default()), ("fast", Schedule.fast())):
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
            cfg = compose(config_name="fit", overrides=[f"fit={name}", "fit.stages.1.iterations=7"])
        got = Schedule.from_dict(OmegaConf.to_container(cfg.fit, resolve=True))
        assert got == replace(preset, stages=[preset.stages[0], replace(preset.stages[1], iterations=7)])
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose(config_name="fit", overrides=["fit=reconstruction"])
        with pytest.raises(Exception, match="iterations"):
            compose(config_name="fit", overrides=["fit.stages.0.iterations=many"])
    recon = Schedule.from_dict(OmegaConf.to_container(cfg.fit, resolve=True))
    assert [s.name for s in recon.stages] == ["photometric"] and recon.lr == Schedule.default().lr
    assert Schedule.coerce("fast") == Schedule.fast() and Schedule.coerce(None) == Schedule.default()
    with pytest.raises(ValueError, match="schedule"):
        Schedule.coerce("slowest")


def test_a_step_without_an_image_projects_the_landmark_vertices_alone(model, scene):
    """A landmark step evaluates the 68 landmark vertices (MorphableModel.vertices_at), not the whole mesh:
    the same projections, validity, loss and gradients as from the full vertices, batch of two."""
    fitter = Fitter(model, scene["camera"], batch_size=2)
    g = torch.Generator().manual_seed(5)
    fitter.initialise(shape=torch.randn(2, model.num_shape, generator=g, dtype=model.dtype),
                      expression=0.3 * torch.rand(2, model.num_expression, generator=g, dtype=model.dtype),
                      translation=torch.tensor([[1.0, -2.0, 3.0], [0.0, 0.0, -5.0]], dtype=model.dtype))
    lms = scene["landmarks"][None].expand(2, -1, -1)
    step = fitter(landmarks=lms)
    uv, valid = fitter.project_landmarks(fitter.vertices(), fitter.camera())
    assert torch.allclose(step.landmarks, uv, atol=1e-5) and torch.equal(step.landmarks_valid, valid)
    step.total.backward()
    grad = fitter.shape.grad.clone()
    fitter.zero_grad()
    full = fitter(landmarks=lms, render_image=True, target=torch.zeros(2, SIZE, SIZE, 3, dtype=model.dtype),
                  weights={"image": 0.0})
    assert torch.allclose(full.total, step.total, rtol=1e-5)
    full.total.backward()
    assert torch.allclose(fitter.shape.grad, grad, rtol=1e-4, atol=1e-7)
