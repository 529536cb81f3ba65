"""Table 1 (speed): ray-count selection, the staged sample renderer against render(), the experiment and
its script on a tiny synthetic head, and the presets."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import trimesh

from momoprt_torch import load_model
from momoprt_torch.experiments.table1 import (
    STAGES,
    SampleRenderer,
    ray_count_errors,
    run_table1,
    select_ray_count,
    table1_markdown,
    train_small_regression,
)
from momoprt_torch.prt import bake_transfer
from momoprt_torch.rendering import face_camera, render
from momoprt_torch.rendering.camera import framing_camera
from momoprt_torch.sh import side_light
from momoprt_torch.transfer import TransferRegression

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


@pytest.fixture(scope="module")
def tiny():
    return load_model("synthetic", resolution=16)


# ------------------------------------------------------------------------------------ select_ray_count
def test_select_ray_count_smallest_within_tolerance():
    sel = select_ray_count({64: 0.02, 128: 0.009, 256: 0.004, 512: 0.003}, 0.01)
    assert sel["num_rays"] == 128 and sel["met"] is True and sel["error"] == 0.009
    assert sel["counts"] == [64, 128, 256, 512]


def test_select_ray_count_unsorted_and_boundary_and_non_monotone():
    # exactly at the tolerance counts as within; a later count above it does not matter
    sel = select_ray_count({512: 0.001, 64: 0.05, 256: 0.011, 128: 0.01}, 0.01)
    assert sel["num_rays"] == 128 and sel["met"]


def test_select_ray_count_none_meets_picks_largest_and_flags():
    with pytest.warns(UserWarning, match="no ray count"):
        sel = select_ray_count({64: 0.05, 128: 0.03, 256: 0.02}, 0.01)
    assert sel["num_rays"] == 256 and sel["met"] is False and sel["error"] == 0.02


@pytest.mark.parametrize("errors,tol", [
    ({}, 0.01),
    ({0: 0.001}, 0.01),
    ({True: 0.001}, 0.01),
    ({64.5: 0.001}, 0.01),
    ({64: float("nan")}, 0.01),
    ({64: -0.1}, 0.01),
    ({64: 0.001}, 0.0),
    ({64: 0.001}, float("inf")),
])
def test_select_ray_count_bad_input(errors, tol):
    with pytest.raises(ValueError):
        select_ray_count(errors, tol)


# ------------------------------------------------------------------------------------ ray_count_errors
def test_ray_count_errors_known_values():
    # a convex mesh is unoccluded: the control-variate estimator is exact at every ray count
    s = trimesh.creation.icosphere(subdivisions=2)
    v, f = torch.tensor(s.vertices, dtype=torch.float32), torch.tensor(s.faces)
    res = ray_count_errors(v, f, kind="matrix", ray_counts=[8, 32], reference_rays=64, progress=False)
    assert res["errors"] == {8: 0.0, 32: 0.0} and res["shadowed_fraction"] == 0.0


def test_ray_count_errors_same_seed_as_reference_is_zero_and_noise_falls(tiny):
    v = tiny.mean
    res = ray_count_errors(v, tiny.faces, kind="vector", ray_counts=[16, 256, 64], reference_rays=64,
                           seed=5, reference_seed=5, progress=False)
    assert [r["num_rays"] for r in res["rows"]] == [16, 256, 64]
    assert res["errors"][64] == 0.0  # the same rays as the reference
    assert res["errors"][16] > 0 and res["errors"][256] > 0
    assert 0 < res["shadowed_fraction"] < 1 and res["vertices"] == tiny.num_vertices
    # against a converged reference with its own seed, more rays give less noise
    res = ray_count_errors(v, tiny.faces, kind="vector", ray_counts=[16, 256], reference_rays=4096,
                           progress=False)
    assert res["errors"][16] > 2 * res["errors"][256] > 0


# ------------------------------------------------------------------------------------ SampleRenderer
def _random_regression(model, kind, index, seed=0):
    reg = TransferRegression(index.numel(), 3, kind, vertex_index=index)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        reg.basis.normal_(0.0, 0.02, generator=g)
        if kind == "matrix":
            reg.basis[-1] += torch.eye(9).reshape(-1)
        else:
            reg.basis[-1, :, 0] += 2.0
    return reg


def test_stage_coverage_pairs_each_call_with_its_own_total(tiny):
    r = SampleRenderer(tiny, framing_camera(tiny.mean, 24), side_light(3), "local", seed=0)
    r.stage_seconds = {name: [1e-3, 2e-3, 3e-3] for name in STAGES}  # stage sums 5, 10, 15 ms
    # per call 5/10, 10/10, 15/20 -> median 0.75; the sum of per-stage medians over the median total is 1.0
    assert r.stage_coverage([0.010, 0.010, 0.020]) == pytest.approx(0.75)
    assert r.stage_coverage([0.020, 0.020]) == pytest.approx(0.625)  # the last two calls
    with pytest.raises(ValueError, match="expected 1..3 totals"):
        r.stage_coverage([0.01] * 4)
    with pytest.raises(ValueError, match="got 0"):
        r.stage_coverage([])


@pytest.mark.parametrize("per_pixel", [True, False])
def test_sample_renderer_equals_render(tiny, per_pixel):
    cam = framing_camera(tiny.mean, 40)
    light = side_light(3)
    index = torch.nonzero(tiny.region_mask(["face"])).squeeze(1)
    assert 0 < index.numel() < tiny.num_vertices  # exercises the unshadowed rest
    kw = {"per_pixel": per_pixel, "background": torch.tensor([0.1, 0.2, 0.3])}
    for method, extra in [("local", {}),
                          ("momo_prt", {"regression": _random_regression(tiny, "matrix", index)}),
                          ("momo_prt", {"regression": _random_regression(tiny, "vector", index)}),
                          ("full_prt", {"bake": {"kind": "matrix", "num_rays": 32}, "vertex_index": index})]:
        r = SampleRenderer(tiny, cam, light, method, seed=3, **kw, **extra)
        out = r()
        c = r.last["coefficients"]
        v = tiny(c["shape"], c["expression"])
        albedo = tiny.albedo(c["color"], clamp=True)
        tkw = {}
        if method == "momo_prt":
            reg = extra["regression"]
            tkw = {"transfer": reg, "theta": reg.theta_from_coefficients(c["shape"], c["expression"])}
        elif method == "full_prt":
            res = bake_transfer(v[0], tiny.faces, tiny.vertex_normals(v)[0], kind="matrix", num_rays=32,
                                vertex_mask=index, progress=False)
            tkw = {"transfer": res.transfer, "transfer_vertices": res.vertex_index}
        with torch.no_grad():
            ref = render(v, tiny.faces, albedo, light, cam, shading=method, per_pixel=per_pixel,
                         background=kw["background"], **tkw)
        torch.testing.assert_close(out.image, ref.image, rtol=1e-5, atol=1e-6)
        assert all(len(r.stage_seconds[s]) == 1 and r.stage_seconds[s][0] >= 0 for s in STAGES)


def test_sample_renderer_sequence_and_reset(tiny):
    cam, light = face_camera(16), side_light(3)
    a = SampleRenderer(tiny, cam, light, "local", seed=7)
    b = SampleRenderer(tiny, cam, light, "local", seed=7)
    a()
    first = a.last["coefficients"]["shape"].clone()
    a()
    second = a.last["coefficients"]["shape"]
    b()
    assert torch.equal(b.last["coefficients"]["shape"], first) and not torch.equal(first, second)
    a.reset()
    assert a.stage_seconds["shading"] == []
    a()
    assert torch.equal(a.last["coefficients"]["shape"], first)
    med = a.stage_medians()
    assert set(med) == set(STAGES) and all(math.isfinite(x) for x in med.values())


def test_sample_renderer_bad_input(tiny):
    with pytest.raises(ValueError, match="method"):
        SampleRenderer(tiny, face_camera(8), side_light(3), "raytrace")
    with pytest.raises(ValueError, match="regression"):
        SampleRenderer(tiny, face_camera(8), side_light(3), "momo_prt")


# ------------------------------------------------------------------------------------ the experiment
_TINY = {"width": 32, "repeats": 2, "warmup": 1, "progress": False,
         "full_prt": {"workers": 1, "repeats": 1, "default_rays": 32},
         "ray_selection": {"ray_counts": [8, 16], "reference_rays": 128},
         "momo_prt": {"train": {"num_rays": 16, "n": 8, "k": 1, "shard_size": 4, "workers": 1}}}


def test_train_small_regression_is_real(tiny, tmp_path):
    index = torch.arange(tiny.num_vertices)
    with pytest.warns(UserWarning):  # 8 shapes for 6 coefficients: the ridge path warns, as it should
        reg, info = train_small_regression(tiny, tmp_path, index, kind="matrix", num_rays=16, n=8, k=1,
                                           shard_size=4, workers=1)
    assert info["trained"] and reg.kind == "matrix" and reg.num_vertices == tiny.num_vertices
    # the mean shape's transfer is close to its own bake (the regression learnt something real)
    t = reg(torch.zeros(1, reg.num_params))[0]
    b = bake_transfer(tiny.mean, tiny.faces, kind="matrix", num_rays=256, progress=False).transfer
    assert float((t - b).norm() / b.norm()) < 0.1


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_run_table1_tiny(tiny, tmp_path):
    # a checkpoint for the vector kind; the matrix kind is trained in the run; a face-only region
    index = torch.nonzero(tiny.region_mask(["face"])).squeeze(1)
    reg = _random_regression(tiny, "vector", index)
    reg.model_hash = tiny.model_hash()
    ckpt = reg.save(tmp_path / "vector.safetensors")
    # 96 px: big enough that per-call bookkeeping outside the five stages is negligible (at 32 px it was up
    # to 26 % of a ~1 ms local sample), so the stage sums can be held to the total
    # 5 rounds (3 for full PRT): a median of 2 is a mean, and one stall skewed it to 0.79 on CI
    m = run_table1(tiny, tmp_path / "run", cache_dir=tmp_path / "cache", regions=["face"],
                   **{**_TINY, "width": 96, "repeats": 5, "full_prt": {**_TINY["full_prt"], "repeats": 3},
                      "momo_prt": {**_TINY["momo_prt"], "checkpoint": str(ckpt)}})
    names = ["local", "momo_prt_vector", "momo_prt_matrix", "full_prt", "full_prt_32rays"]
    for n in names:
        assert m[f"time_ms/{n}"] > 0 and math.isfinite(m[f"time_ms/{n}"])
        assert m[f"speedup/{n}"] > 0 and math.isfinite(m[f"speedup_32rays/{n}"])
        stages = m["methods"][n]["stages_ms"]
        assert set(stages) == set(STAGES) and all(x >= 0 for x in stages.values())
        # Table 1's stages add up to the whole sample, paired per call: measured 0.985-0.994 at 96 px on a
        # quiet machine; 0.83-1.00 with two busy-loop processes on the 2 cores (full PRT lowest, 3 rounds),
        # where the sum of per-stage medians fell to 0.74 (the check that failed on CI); 20 % is the
        # issue's bound
        assert 0.8 < m["methods"][n]["stage_coverage"] <= 1.0, (n, stages, m["methods"][n])
    # speedups are ratios of the medians (not t/t of one timing): recompute them from the stored medians
    for n in names:
        assert m[f"speedup/{n}"] == pytest.approx(m["time_ms/full_prt"] / m[f"time_ms/{n}"], rel=1e-9)
    assert m["methods"]["local"]["stages_ms"]["transfer"] < m["methods"]["full_prt"]["stages_ms"]["transfer"]
    for k in ("vector", "matrix"):
        name = f"momo_prt_{k}"
        # the regression is cheaper than tracing rays even at 8-16 rays on this tiny head (measured 5-30x;
        # timings of ms-scale stages on a shared 2-core machine are noisy, hence the margin)
        assert m[f"speedup_transfer/{name}"] > 2
        assert 1e-4 < m[f"image_rmse/local_vs_full_prt_{k}"] < 0.05
    # the trained matrix regression is closer to full PRT than the local model (measured 0.0058 vs 0.0078 of
    # white, deterministic); the vector checkpoint of this test holds random weights, so it is far off (0.31)
    assert m["image_rmse/momo_prt_matrix_vs_full_prt"] < 0.9 * m["image_rmse/local_vs_full_prt_matrix"]
    assert m["image_rmse/momo_prt_vector_vs_full_prt"] > 0.1
    for k in ("vector", "matrix"):
        assert isinstance(m[f"goal/momo_prt_{k}_1000x_full_prt"], bool)
    assert m["full_prt/num_rays"] in (8, 16) and m["mesh/shadowed_vertices"] == index.numel()
    assert m["time_ms_cpu/full_prt"] > 0 and all(m[f"speedup_cpu/{n}"] > 0 for n in names[:3])
    assert m["momo_prt"]["regressions"]["vector"]["trained"] is False
    assert m["momo_prt"]["regressions"]["matrix"]["trained"] is True
    assert m["methods"]["local"]["time_ms"]["repeats"] == 5
    out = tmp_path / "run"
    for f in ("table1.json", "table1.md", "table1.png", "renders.png", "renders/momo_prt_matrix.png",
              "renders/full_prt_vector.png"):
        assert (out / f).stat().st_size > 0
    saved = json.loads((out / "table1.json").read_text())
    assert saved["time_ms/local"] == m["time_ms/local"]
    md = (out / "table1.md").read_text()
    assert md.count("\n| full PRT") == 2 and "MoMo-PRT, 9x9 matrix" in md and "685x" in md


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_run_table1_flags_unmet_tolerance_and_given_rays(tiny, tmp_path):
    with pytest.warns(UserWarning, match="no ray count"):
        m = run_table1(tiny, tmp_path / "a", cache_dir=tmp_path / "cache", save_images=False, cpu_clock=False,
                       **{**_TINY, "repeats": 1,
                          "ray_selection": {**_TINY["ray_selection"], "tolerance": 1e-9},
                          "momo_prt": {**_TINY["momo_prt"], "kinds": ["matrix"]}})
    assert m["full_prt/num_rays"] == 16 and m["full_prt/selection_met"] is False
    assert "NO count meets" in (tmp_path / "a" / "table1.md").read_text()
    assert "momo_prt_vector" not in m["methods"] and "ratio_cpu/momo_prt_matrix_vs_local" not in m
    m = run_table1(tiny, tmp_path / "b", cache_dir=tmp_path / "cache", save_images=False, cpu_clock=False,
                   **{**_TINY, "repeats": 1, "full_prt": {**_TINY["full_prt"], "num_rays": 32},
                      "momo_prt": {**_TINY["momo_prt"], "kinds": ["vector"]}})
    # the selected count equals the default: one full-PRT row, no sweep
    assert m["full_prt/num_rays"] == 32 and m["ray_selection"]["sweep"] is None
    assert [n for n in m["methods"] if n.startswith("full")] == ["full_prt"]
    assert "Given: 32 rays" in table1_markdown(m)


def test_run_table1_bad_input(tiny, tmp_path):
    with pytest.raises(ValueError, match="kind"):
        run_table1(tiny, tmp_path, **{**_TINY, "full_prt": {"kind": "tensor"}})
    with pytest.raises(ValueError, match="repeats"):
        run_table1(tiny, tmp_path, **{**_TINY, "repeats": 0})
    with pytest.raises(FileNotFoundError):
        run_table1(tiny, tmp_path,
                   **{**_TINY, "momo_prt": {"checkpoint": str(tmp_path / "missing.safetensors")}})


# ------------------------------------------------------------------------------------ script and presets
_TINY_OVERRIDES = ["render.width=24", "repeats=2", "warmup=1", "cpu_clock=false", "full_prt.repeats=1",
                   "full_prt.default_rays=16", "ray_selection.ray_counts=[8,16]",
                   "ray_selection.reference_rays=64",
                   "momo_prt.train.num_rays=16", "momo_prt.train.n=8", "momo_prt.train.k=1",
                   "momo_prt.train.shard_size=4", "momo_prt.train.workers=1", "progress=false",
                   "save_images=false"]


def test_table1_script(tmp_path):
    # the paper-size preset with a tiny mesh, through the script (spawned bake pool: the main guard)
    out = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "scripts" / "table1.py"), "experiment=table1_synthetic",
           "model=synthetic", "model.resolution=16",
           *_TINY_OVERRIDES, "save_images=true", "full_prt.workers=2",
           f"paths.cache_dir={tmp_path / 'cache'}", f"hydra.run.dir={out}"]
    res = subprocess.run(cmd, check=False, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["full_prt/workers"] == 2 and metrics["mesh/vertices"] == load_model("synthetic",
                                                                                       resolution=16).num_vertices
    assert metrics["speedup/momo_prt_matrix"] > 0 and metrics["time_ms/full_prt"] > 0
    # the bake ran in the two workers: their CPU time is counted (this process alone would see ~0). CPU
    # over the transfer stage's wall time: measured 3.4 on a quiet machine, 0.53-1.5 with the suite and
    # two or three busy loops on the 2 cores (load stretches the wall side only), hence 0.1
    cpu = metrics["methods"]["full_prt"]["cpu_time_ms"]["median"]
    assert cpu > 0.1 * metrics["methods"]["full_prt"]["stages_ms"]["transfer"]
    assert (out / "table1.png").exists() and (out / "table1.md").exists()


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_ict_preset_runs_tiny(tmp_path):
    cfg = _compose(["experiment=table1_ict", *_TINY_OVERRIDES, "full_prt.workers=1",
                    "momo_prt.kinds=[matrix]",
                    "ray_selection.ray_counts=[8]", "repeats=1", f"paths.cache_dir={tmp_path / 'cache'}"])
    from omegaconf import open_dict

    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / "run")
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import table1 as script
    finally:
        sys.path.pop(0)
    m = script.run(cfg)
    assert m["mesh/shadowed_vertices"] == 9409 and m["mesh/faces"] == 30168
    assert m["time_ms/momo_prt_matrix"] > 0 and (tmp_path / "run" / "metrics.json").exists()


def _compose(overrides):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(config_name="table1", overrides=list(overrides))


def test_presets_compose():
    ict = _compose(["experiment=table1_ict"])
    assert ict.model.name_or_path == "ict" and list(ict.regions) == ["face"] and ict.threads == 1
    syn = _compose(["experiment=table1_synthetic"])
    assert syn.model.name_or_path == "synthetic" and syn.model.resolution == 194 and syn.regions is None
    # 194 latitude rows is the paper's size: 50,248 vertices / 100,492 triangles (checked in the run's
    # metrics; building it takes seconds, so only a smaller one is built here)
    base = _compose(["model=synthetic", "model.resolution=16", "render.width=24"])
    assert base.full_prt.kind == "matrix" and base.full_prt.workers == 2 and base.repeats >= 10
    assert base.ray_selection.tolerance == 0.01 and list(base.momo_prt.kinds) == ["vector", "matrix"]
