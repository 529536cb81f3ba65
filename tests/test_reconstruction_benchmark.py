"""The independent reconstruction benchmark (issue #11): metrics, target folders, masks, the tiny protocol."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from momoprt_torch.experiments import reconstruction as R
from momoprt_torch.fitting import FitLoss, Schedule
from momoprt_torch.fitting.landmarks import landmark_face_mask
from momoprt_torch.rendering import mitsuba as mb

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_thread")
AVAILABLE, REASON = mb.mitsuba_available()
needs_mitsuba = pytest.mark.skipif(not AVAILABLE, reason=f"mitsuba unavailable: {REASON}")


def _rotation(axis, angle):
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    a = torch.tensor(axis, dtype=torch.float64)
    return axis_angle_to_rotation_matrix((a / a.norm() * angle)[None])[0]


def test_kabsch_undoes_a_rigid_motion_and_keeps_the_rest():
    g = torch.Generator().manual_seed(0)
    ref = torch.randn(200, 3, generator=g, dtype=torch.float64) * 50
    moved = ref @ _rotation([0.3, 1.0, -0.2], 0.4).T + torch.tensor([5.0, -3.0, 12.0], dtype=torch.float64)
    mask = torch.ones(200, dtype=torch.bool)
    assert float(R.aligned_vertex_errors(moved, ref, mask).max()) < 1e-9
    # a non-rigid change survives the alignment: scaling by 1.1 leaves about 10 % of the spread
    err = R.aligned_vertex_errors(ref * 1.1, ref, mask)
    spread = (ref - ref.mean(0)).norm(dim=-1).square().mean().sqrt()
    assert float(err.square().mean().sqrt() / spread) == pytest.approx(0.1, rel=1e-6)
    # ... which a similarity alignment removes, recovering the scale (Umeyama)
    assert float(R.aligned_vertex_errors(moved * 1.1, ref, mask, scale=True).max()) < 1e-9
    _, _, c = R.similarity_transform(moved * 0.9, ref)
    assert c == pytest.approx(1 / 0.9, rel=1e-12)
    # the scale does not absorb a non-uniform stretch
    stretch = ref * torch.tensor([1.1, 1.0, 1.0], dtype=torch.float64)
    left = R.aligned_vertex_errors(stretch, ref, mask, scale=True).square().mean().sqrt()
    assert float(left) > 0.02 * spread  # about 0.047 of the spread for isotropic points
    # reflections are not rotations
    r, _ = R.kabsch(ref * torch.tensor([-1.0, 1, 1], dtype=torch.float64), ref)
    assert float(torch.linalg.det(r)) == pytest.approx(1.0)
    r, _, _ = R.similarity_transform(ref * torch.tensor([-1.0, 1, 1], dtype=torch.float64), ref)
    assert float(torch.linalg.det(r)) == pytest.approx(1.0)


def test_size_modes_find_the_mode_that_scales_the_head():
    g = torch.Generator().manual_seed(1)
    mean = torch.randn(300, 3, generator=g, dtype=torch.float64) * torch.tensor([60.0, 80.0, 40.0],
                                                                               dtype=torch.float64)
    centred = mean - mean.mean(0)
    basis = torch.stack([
        torch.randn(300, 3, generator=g, dtype=torch.float64),  # noise: nearly no scale
        2.0 * centred,  # a pure uniform scale (2 mm per mm of radius)
        torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).expand(300, 3),  # a translation: no shape at all
    ], dim=-1)
    model = SimpleNamespace(mean=mean, shape_basis=basis)  # the two tensors size_modes reads
    modes = R.size_modes(model, torch.ones(300, dtype=torch.bool))
    assert modes[0]["mode"] == 1 and modes[0]["scale_share"] == pytest.approx(1.0, rel=1e-12)
    assert modes[0]["rms_mm"] == pytest.approx(float(2.0 * centred.square().sum(1).mean().sqrt()), rel=1e-12)
    rest = {m["mode"]: m["scale_share"] for m in modes[1:]}
    assert rest[0] < 0.05 and rest[2] == 0.0


def test_apparent_light_error_ignores_the_albedo_light_ambiguity():
    from momoprt_torch.sh import side_light

    light = side_light(3).double()
    alb = torch.tensor([0.6, 0.4, 0.3], dtype=torch.float64)
    assert R.apparent_light_error(light * 2, alb / 2, light, alb) == pytest.approx(0.0, abs=1e-12)
    assert R.apparent_light_error(light, alb, light, alb * 1.1) > 0.005


def _model_landmarks(model, width=96):
    cam = R.benchmark_camera(model, R.TargetSettings(width=width))
    return cam, cam.project_points(model.mean[model.landmarks.clamp_min(0)][None])[0]


def test_landmark_face_mask_covers_the_face_not_eyes_or_background(model):
    _, lms = _model_landmarks(model)
    mask = landmark_face_mask(lms, None, 96, 96)
    nose = lms[30].long().tolist()  # nose tip: inside
    eye = lms[36:42].mean(0).long().tolist()  # right eye centre: a hole
    assert bool(mask[nose[1], nose[0]]) and not bool(mask[eye[1], eye[0]])
    assert not bool(mask[0, 0]) and not bool(mask[-1, -1])
    assert 0.1 < float(mask.float().mean()) < 0.8
    grown = landmark_face_mask(lms, None, 96, 96, forehead=0.3)
    assert bool((grown | ~mask).all()) and int(grown.sum()) > int(mask.sum())
    invisible = torch.zeros(68, dtype=torch.bool)
    invisible[[0, 1]] = True
    with pytest.raises(ValueError, match="at least 3 visible contour"):
        landmark_face_mask(lms, invisible, 96, 96)


def test_smooth_albedo_basis(model):
    from momoprt_torch.morphable.albedo import polynomial_basis, with_smooth_albedo

    assert polynomial_basis(torch.rand(5, 3), 2).shape == (5, 9)
    m = with_smooth_albedo(model, degree=1, std=0.2)
    assert m.num_color == model.num_color + 9 and m.model_hash() == model.model_hash()
    face = m.region_mask(["face"])
    c = torch.zeros(1, m.num_color)
    base = m.albedo(c)[0]
    c[0, model.num_color] = 1.0  # red channel, first polynomial
    d = (m.albedo(c)[0] - base) / base
    assert float(d[face, 0].square().mean().sqrt()) == pytest.approx(0.2, rel=1e-4)
    assert float(d[:, 1:].abs().max()) == 0 and float(d[~face].abs().max()) == 0
    assert abs(float(d[face, 0].mean())) < 1e-4  # no constant part: the light owns the global scale
    with pytest.raises(ValueError, match="std"):
        with_smooth_albedo(model, std=0)


def test_fit_pixel_mask_is_the_loss_support(model):
    from momoprt_torch.fitting import Fitter

    cam, _ = _model_landmarks(model, 32)
    f = Fitter(model, cam, image_regions=["face"])
    target = torch.full((1, 32, 32, 3), 0.3)
    own = f(target, weights={"image": 1.0})
    pm = torch.zeros(32, 32)
    pm[:, :16] = 1.0  # left half of the image, background included
    step = f(target, weights={"image": 1.0}, pixel_mask=pm)
    assert torch.equal(step.image_weight[0], pm) and not torch.equal(own.image_weight[0], pm)
    with pytest.raises(ValueError, match="selects no pixel"):
        f.fit(target, schedule="fast", progress=False, pixel_mask=torch.zeros(32, 32))


def _fake_target(width=32, seed=0):
    """A target in the benchmark's folder format, without rendering (for the folder checks)."""
    g = torch.Generator().manual_seed(seed)
    lms = torch.rand(68, 2, generator=g) * width
    return {"image": torch.rand(width, width, 3, generator=g),
            "face_mask": torch.ones(width, width, dtype=torch.bool),
            "landmarks": lms, "visible": torch.ones(68, dtype=torch.bool),
            "truth": {"seed": seed, "coefficients": {"shape": [], "expression": []}, "light": {}, "pose": {},
                      "camera": {"width": width}, "albedo": {}}}


def test_target_folder_errors_name_the_file(tmp_path):
    folder = R.write_target(tmp_path / "seed_000000", _fake_target())
    assert sorted(p.name for p in folder.iterdir()) == sorted([*R.TARGET_FILES, "preview.png"])
    assert R.load_target(folder)["image"].shape == (32, 32, 3)
    with pytest.raises(R.TargetError, match=r"image\.exr: expected a 64 x 64"):
        R.load_target(folder, width=64)
    t = _fake_target()
    t["visible"][:] = False
    with pytest.raises(R.TargetError, match=r"landmarks\.json: all 68 landmarks are invisible"):
        R.load_target(R.write_target(tmp_path / "blind", t))
    (folder / "truth.json").write_text("{")
    with pytest.raises(R.TargetError, match=r"truth\.json: not valid JSON"):
        R.load_target(folder)
    (folder / "face_mask.png").unlink()
    with pytest.raises(R.TargetError, match=r"face_mask\.png: missing"):
        R.load_target(folder)


def test_fit_settings_hashes_are_those_of_earlier_runs():
    """Cached fits are found by these hashes, so a field added to the settings later (a stage's own
    ``optimizer``) must leave them as they were at its default: the values pinned here are those of the
    code before it (commit 397faca)."""
    h = R.fit_settings_hashes(Schedule.default(), FitLoss(), {"antialias": True},
                              {"coefficients": ["shape_0"], "kind": "matrix", "fingerprint": "x"},
                              ["local", "momo_prt"], {"loss_pixels": "landmarks"})
    assert h == {"mean_shape": "mean_shape", "landmarks": "e6620f27c9b3", "local": "014a38476c6d",
                 "momo_prt": "da6ceb57d586"}
    lbfgs = Schedule.default()
    lbfgs.stages[1] = replace(lbfgs.stages[1], optimizer="lbfgs")
    h2 = R.fit_settings_hashes(lbfgs, FitLoss(), {"antialias": True},
                               {"coefficients": ["shape_0"], "kind": "matrix", "fingerprint": "x"},
                               ["local", "momo_prt"], {"loss_pixels": "landmarks"})
    assert h2["landmarks"] == h["landmarks"] and h2["local"] != h["local"]


def test_settings_validation():
    with pytest.raises(ValueError, match="overlap"):
        R.BenchmarkSettings(splits={"validation": {"seed": 0, "count": 10}, "test": {"seed": 5, "count": 30}})
    with pytest.raises(ValueError, match="methods"):
        R.BenchmarkSettings(methods=["shadowy"])
    with pytest.raises(ValueError, match="loss_pixels"):
        R.BenchmarkSettings(loss_pixels="everything")
    with pytest.raises(ValueError, match="spp"):
        R.TargetSettings(spp=1)
    a, b = R.TargetSettings(), R.TargetSettings(max_spp=None)
    assert R.BenchmarkSettings().seeds() == list(range(1000, 1010))
    assert R.BenchmarkSettings(split="test", num_targets=3).seeds() == [2000, 2001, 2002]
    assert a.to_dict()["hardness"] == [2.0, 32.0] and b.max_spp is None


def test_sampled_lights_are_positive_and_span_hardness():
    settings = R.TargetSettings()
    seen = []
    for s in range(12):
        light, info = R.sample_light(torch.Generator().manual_seed(s), settings, torch.float64)
        assert mb.negative_radiance(light)["fraction"] == 0.0
        assert light.shape == (info["bands"] ** 2, 3) and 2 <= info["hardness"] <= 32
        seen.append(info["hardness"])
    assert min(seen) <= 4 and max(seen) >= 12


@needs_mitsuba
def test_points_visible_and_primitives(mi):
    from momoprt_torch.rendering import face_camera

    # two parallel squares: the back one's centre is hidden from a camera in front
    v = torch.tensor([[-50.0, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]])
    v = torch.cat([v, v - torch.tensor([0.0, 0, 40])])
    f = torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    cam = face_camera(16, distance=300.0, field_of_view_mm=300.0)
    scene = mb.load_scene(mb.mitsuba_scene(v, f, torch.full((8, 3), 0.5), cam, R.sample_light(
        torch.Generator().manual_seed(0), R.TargetSettings())[0]))
    pts = torch.tensor([[0.0, 0, 0], [0, 0, -40], [0, 0, 10]])
    assert mb.mitsuba_points_visible(scene, cam.center[0], pts).tolist() == [True, False, True]
    prim = mb.mitsuba_primitives(scene)
    assert prim.shape == (16, 16) and set(prim.unique().tolist()) <= {-1, 0, 1}
    assert int(prim[8, 8]) in (0, 1) and int(prim[0, 0]) == -1


@pytest.fixture(scope="module")
def mi():
    if not AVAILABLE:
        pytest.skip(f"mitsuba unavailable: {REASON}")
    return mb.import_mitsuba(threads=1)


# ------------------------------------------------------------------------------------------ the tiny protocol
def _tiny_cfg(tmp_path, run="run", *overrides):
    import warnings

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"),
                               version_base="1.3"), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return compose(config_name="reconstruction", overrides=[
            "experiment=benchmark_tiny", "progress=false", f"paths.output_dir={tmp_path / run}",
            f"paths.cache_dir={tmp_path / 'cache'}", *overrides])


def _script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_bench_script", ROOT / "scripts" / "reconstruction.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@needs_mitsuba
def test_tiny_benchmark_protocol_resumes_and_refuses_bad_targets(tmp_path, mi):
    """experiment=benchmark_tiny end to end (Mitsuba targets, landmarks-only, local, MoMo-PRT, full PRT), then
    a rerun into the same directory that refits nothing, then a broken cached target."""
    script = _script()
    out = script.run(_tiny_cfg(tmp_path))
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["seeds"] == [0, 1, 2] and metrics["protocol"] == "independent"
    # the targets: path-traced, noise measured per target (about 1 % of white at 32 spp)
    assert out["noise"]["below_max_noise"] and 0.002 < out["noise"]["max"] < 0.03
    means = out["means"]
    ms = means["mean_shape"]["shape"]
    # Measured (3 targets): landmarks 0.91 of the mean shape's error, photometric fits 0.73-0.76, and
    # 16-19 % below the landmarks-only fit; the bounds leave about 0.1 of margin.
    assert means["landmarks"]["shape"] < 0.97 * ms
    for method in ("mean_shape", "landmarks", "local", "momo_prt", "full_prt"):
        # the size-aligned error is never above the rigid one (the rigid alignment is its scale-1 case)
        assert means[method]["shape_similarity"] <= means[method]["shape"] + 1e-9
    for method in ("local", "momo_prt", "full_prt"):
        assert means[method]["shape"] < 0.85 * ms, (method, means[method]["shape"], ms)
        assert means[method]["shape"] < 0.95 * means["landmarks"]["shape"]
        assert 0 < means[method]["image"] < 0.1 and means[method]["cpu_seconds"] > 0
    assert out["tests"]["momo_prt_vs_local:shape"]["n"] == 3
    for name in ("benchmark.md", "per_target.json", "shape_scatter.png", "error_maps.png",
                 "vertex_errors.npz"):
        assert (tmp_path / "run" / name).is_file(), name
    # a rerun into the same run dir refits nothing and reports the same numbers
    fits = sorted((tmp_path / "run" / "fits").rglob("*.json"))
    assert len(fits) == 3 * 6  # mean shape, landmarks, local, MoMo-PRT, full PRT, transfer at the truth
    assert 0 < out["transfer_at_truth"]["momo_prt"] < out["transfer_at_truth"]["local"]
    stamps = [p.stat().st_mtime_ns for p in fits]
    again = script.run(_tiny_cfg(tmp_path))
    assert [p.stat().st_mtime_ns for p in fits] == stamps and again["means"] == means
    # ... and says so, with the fitting time of the run that made the fits (landmarks + 3 methods, 3 targets)
    made = metrics["timings"]["fitting"]
    read = json.loads((tmp_path / "run" / "metrics.json").read_text())["timings"]["fitting"]
    assert (made["fits"], made["made"], made["read"]) == (12, 12, 0)
    assert (read["made"], read["read"]) == (0, 12) and read["wall_minutes"] == made["wall_minutes"] > 0
    assert "0 made by this run and 12 read" in (tmp_path / "run" / "benchmark.md").read_text()
    # a run with a smooth albedo basis keeps the landmark fits of a run without one (they fit no colour)
    for fit_json in (tmp_path / "run" / "fits").glob("*/landmarks.json"):
        dest = tmp_path / "albedo" / "fits" / fit_json.parent.name
        dest.mkdir(parents=True)
        for name in ("landmarks.json", "landmarks_errors.npy"):
            (dest / name).write_bytes((fit_json.parent / name).read_bytes())
    albedo = script.run(_tiny_cfg(tmp_path, "albedo", "benchmark.methods=[local]",
                                  "benchmark.fit_albedo={degree:1,std:0.1,regions:[face]}"))
    fitting = json.loads((tmp_path / "albedo" / "metrics.json").read_text())["timings"]["fitting"]
    assert (fitting["made"], fitting["read"]) == (3, 3), fitting
    assert albedo["means"]["landmarks"] == means["landmarks"]
    # fits started at the truth (benchmark.init=truth, an oracle diagnostic) keep the landmark fits and end
    # far nearer the truth than those started at the landmark fit (measured 1.79 against 4.75 mm: a ratio of
    # 0.38, bound 0.6)
    for fit_json in (tmp_path / "run" / "fits").glob("*/landmarks.json"):
        dest = tmp_path / "truth" / "fits" / fit_json.parent.name
        dest.mkdir(parents=True)
        for name in ("landmarks.json", "landmarks_errors.npy"):
            (dest / name).write_bytes((fit_json.parent / name).read_bytes())
    oracle = script.run(_tiny_cfg(tmp_path, "truth", "benchmark.methods=[local]", "benchmark.init=truth"))
    fitting = json.loads((tmp_path / "truth" / "metrics.json").read_text())["timings"]["fitting"]
    assert (fitting["made"], fitting["read"]) == (3, 3), fitting
    assert oracle["means"]["local"]["shape"] < 0.6 * means["local"]["shape"], oracle["means"]["local"]
    with pytest.raises(ValueError, match="init: expected one of"):
        R.BenchmarkSettings(init="mean")
    # a compressed regression (benchmark.transfer_rank) refits MoMo-PRT alone and recomputes the transfer
    # error at the truth, which is cached with the regression's fingerprint
    for target_dir in (tmp_path / "run" / "fits").iterdir():
        dest = tmp_path / "rank" / "fits" / target_dir.name
        dest.mkdir(parents=True)
        for name in ("mean_shape.json", "mean_shape_errors.npy", "landmarks.json", "landmarks_errors.npy",
                     "transfer_at_truth.json"):
            (dest / name).write_bytes((target_dir / name).read_bytes())
        for name in ("mean_shape.json", "landmarks.json"):  # as stored before the size-aligned error
            data = json.loads((dest / name).read_text())
            del data["shape_similarity"]
            (dest / name).write_text(json.dumps(data))
    ranked = script.run(_tiny_cfg(tmp_path, "rank", "benchmark.methods=[momo_prt]",
                                  "benchmark.transfer_rank=1"))
    rank_metrics = json.loads((tmp_path / "rank" / "metrics.json").read_text())
    assert (rank_metrics["timings"]["fitting"]["made"], rank_metrics["timings"]["fitting"]["read"]) == (3, 3)
    assert rank_metrics["transfer"]["rank"] == 1
    for name in ("mean_shape", "landmarks"):  # recomputed from the stored coefficients
        assert ranked["means"][name]["shape_similarity"] == pytest.approx(means[name]["shape_similarity"],
                                                                          rel=1e-6)
    assert rank_metrics["transfer"]["fingerprint"] != metrics["transfer"]["fingerprint"]
    assert ranked["transfer_at_truth"]["momo_prt"] != out["transfer_at_truth"]["momo_prt"]
    saved = json.loads(next((tmp_path / "rank" / "fits").glob("*/transfer_at_truth.json")).read_text())
    assert saved["fingerprint"] == rank_metrics["transfer"]["fingerprint"]
    with pytest.raises(ValueError, match="transfer_rank"):
        R.BenchmarkSettings(transfer_rank=0)
    # other fit settings in the same run dir are refused instead of mixed in
    with pytest.raises(R.TargetError, match="other fit settings"):
        script.run(_tiny_cfg(tmp_path, "run", "fitter.per_pixel=false"))
    # a broken cached target is named before any fitting starts
    folder = Path(metrics["target_cache"]) / "seed_000001"
    (folder / "landmarks.json").unlink()
    with pytest.raises(R.TargetError, match=r"seed_000001/landmarks\.json: missing"):
        script.run(_tiny_cfg(tmp_path, "broken"))
    assert not (tmp_path / "broken" / "fits").exists()


def _landmark_fit_errors(model, schedule, seeds):
    """Face-region shape RMS (mm) of landmarks-only fits of benchmark-drawn faces (every identity mode
    N(0, 1), 1-4 blendshapes, random pose) from their 68 projected landmarks + N(0, 1 px) noise."""
    from momoprt_torch.fitting import fit

    settings = R.TargetSettings()
    face = model.region_mask(["face"]).cpu()
    errors = []
    for seed in seeds:
        gen = torch.Generator().manual_seed(seed)
        coeffs, _ = R.sample_coefficients(model, gen, settings)
        pose = R.sample_pose(gen, settings)
        dt = model.dtype
        with torch.no_grad():
            verts = model(coeffs["shape"][None].to(dt), coeffs["expression"][None].to(dt))[0]
        cam = R.benchmark_camera(model, settings)
        posed = cam.with_pose(torch.tensor(pose["axis_angle"], dtype=dt),
                              torch.tensor(pose["translation"], dtype=dt))
        lms = posed.project_points(verts[model.landmarks.clamp_min(0)][None])[0]
        lms = lms + torch.randn(lms.shape, generator=gen, dtype=lms.dtype)
        res = fit(None, model, cam, lms, model.landmarks >= 0, shading="local", schedule=schedule,
                  init_pose="landmarks", progress=False)
        errors.append(float(R.aligned_vertex_errors(res.vertices[0], verts, face).square().mean().sqrt()))
    return torch.tensor(errors)


def test_default_landmark_prior_recovers_shape_better_than_the_former_strong_prior():
    """The landmark stage's shape prior 0.02 (near the MAP weight for 1 px noise on 68 landmarks) against
    the former 0.5 on the embedded ICT-FaceKit: measured mean errors 4.09 vs 4.65 mm over seeds 0-5 (ratio
    0.88), the default lower in 5 of 6; bounds: ratio <= 0.93, lower in >= 4."""
    from dataclasses import replace

    from momoprt_torch import load_model
    from momoprt_torch.fitting import Schedule

    model = load_model("ict")
    default, _ = R.split_schedule(Schedule.default())
    stage = default.stages[0]
    assert stage.weights["shape"] == 0.02
    strong = replace(default, stages=[replace(stage, weights={**stage.weights, "shape": 0.5})])
    seeds = range(6)
    new, old = _landmark_fit_errors(model, default, seeds), _landmark_fit_errors(model, strong, seeds)
    assert float(new.mean() / old.mean()) <= 0.93, (new, old)
    assert int((new < old).sum()) >= 4, (new, old)
