"""Speed against error across the pipeline (momoprt_torch.experiments.pareto, scripts/pareto.py)."""

import csv
import json
import math
import random
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from momoprt_torch import load_model
from momoprt_torch.checks import ShapeError
from momoprt_torch.experiments.pareto import (
    FULL,
    MOMO,
    box_downsample,
    pareto_front,
    recommend,
    recommend_per_knob,
    run_pareto,
)
from momoprt_torch.metrics import masked_rms

ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------------------------ Pareto front
def _front_reference(times, errors):
    """The definition, one pair at a time."""
    out = []
    for i, (ti, ei) in enumerate(zip(times, errors)):
        if not (math.isfinite(ti) and math.isfinite(ei)):
            out.append(False)
            continue
        dominated = any(tj <= ti and ej <= ei and (tj < ti or ej < ei)
                        for j, (tj, ej) in enumerate(zip(times, errors))
                        if j != i and math.isfinite(tj) and math.isfinite(ej))
        out.append(not dominated)
    return out


def test_pareto_front_known_points():
    times = [1.0, 2.0, 3.0, 2.0, 4.0, 1.0]
    errors = [3.0, 1.0, 2.0, 1.0, 0.5, 3.5]
    # (3, 2) is beaten by (2, 1); (1, 3.5) by (1, 3) at equal time; the duplicate (2, 1) stays with its twin
    assert pareto_front(times, errors) == [True, True, False, True, True, False]


def test_pareto_front_single_empty_and_bad_input():
    assert pareto_front([5.0], [1.0]) == [True]
    assert pareto_front([], []) == []
    with pytest.raises(ShapeError, match="same length"):
        pareto_front([1.0, 2.0], [1.0])


def test_pareto_front_drops_nan_with_a_warning():
    with pytest.warns(UserWarning, match="non-finite"):
        front = pareto_front([0.5, 1.0, 2.0, float("inf")], [float("nan"), 2.0, 1.0, 0.1])
    # the NaN point (fastest) and the infinite-time point (most accurate) neither join nor block the front
    assert front == [False, True, True, False]


def test_pareto_front_matches_the_definition_on_random_points():
    rng = random.Random(0)
    times = [float(rng.randint(1, 8)) for _ in range(60)]  # small integers: many ties
    errors = [float(rng.randint(1, 8)) for _ in range(60)]
    errors[7] = float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert pareto_front(times, errors) == _front_reference(times, errors)


# ------------------------------------------------------------------------------------------ image helpers
def test_box_downsample_against_avg_pool_and_bad_sizes():
    img = torch.rand(12, 12, 3, dtype=torch.float64)
    for size in (1, 3, 4, 6, 12):
        ref = torch.nn.functional.avg_pool2d(img.permute(2, 0, 1)[None], 12 // size)[0].permute(1, 2, 0)
        assert torch.allclose(box_downsample(img, size), ref)
    assert box_downsample(torch.ones(4, 4, dtype=torch.bool).double(), 2).eq(1).all()
    with pytest.raises(ValueError, match="multiple of 5"):
        box_downsample(img, 5)
    with pytest.raises(ShapeError):
        box_downsample(torch.zeros(4), 2)


def test_masked_rms_known_values_and_empty_mask():
    a = torch.zeros(4, 4, 3)
    b = torch.zeros(4, 4, 3)
    b[0, 0] = torch.tensor([0.3, 0.0, 0.4])
    mask = torch.zeros(4, 4, dtype=torch.bool)
    mask[0, :2] = True  # 2 pixels x 3 channels, squares 0.09 + 0.16
    assert masked_rms(a, b, mask) == pytest.approx(math.sqrt(0.25 / 6))
    assert masked_rms(a, b, mask, white=0.5) == pytest.approx(2 * math.sqrt(0.25 / 6))
    assert math.isnan(masked_rms(a, b, torch.zeros(4, 4, dtype=torch.bool)))
    with pytest.raises(ShapeError):
        masked_rms(a, b[:2], mask)


# ------------------------------------------------------------------------------------------ recommendations
def _table():
    return [
        {"knob": "baseline", "setting": "B", "pipeline": MOMO, "frame_ms": 20.0, "fit_ms": 40.0,
         "error": 0.80},
        {"knob": "resolution", "setting": "128 px", "pipeline": MOMO, "frame_ms": 8.0, "fit_ms": 15.0,
         "error": 1.5},
        {"knob": "resolution", "setting": "512 px", "pipeline": MOMO, "frame_ms": 60.0, "fit_ms": 120.0,
         "error": 0.5},
        {"knob": "precision", "setting": "float64", "pipeline": MOMO, "frame_ms": 30.0, "fit_ms": 50.0,
         "error": 0.799},
        {"knob": "bake rays (full PRT)", "setting": "4096", "pipeline": FULL, "frame_ms": 5000.0,
         "fit_ms": 600.0, "error": 0.1},
        {"knob": "bake rays (full PRT)", "setting": "64", "pipeline": FULL, "frame_ms": 200.0, "fit_ms": 30.0,
         "error": float("nan")},
    ]


def test_recommend_rules_on_a_known_table():
    rec = recommend(_table(), frame_budget_ms=33, error_tolerance=1.0, ground_truth_budget_s=60)
    # float64 is 0.1 % more accurate than the baseline: within the tie margin, so the faster baseline wins
    assert rec["interactive"]["name"] == "baseline (B)"
    assert rec["fitting"]["name"] == "baseline (B)"            # fastest iteration with error <= 1 %
    assert rec["ground_truth"]["name"] == "bake rays (full PRT): 4096"
    assert "33 ms" in rec["interactive"]["rule"] and "1 %" in rec["fitting"]["rule"]
    exact = recommend(_table(), error_tie=0.0)
    assert exact["interactive"]["name"] == "precision: float64"
    gt_short = recommend(_table(), ground_truth_budget_s=1.0)    # 5 s full PRT is over a 1 s budget
    assert gt_short["ground_truth"]["name"] == "resolution: 512 px"


def test_recommend_says_so_when_nothing_qualifies():
    rec = recommend(_table(), frame_budget_ms=1.0, error_tolerance=0.01, ground_truth_budget_s=0.001)
    for use in ("interactive", "fitting", "ground_truth"):
        assert rec[use]["pick"] is None and rec[use]["name"] is None
    assert "no setting meets the 1 ms frame budget" in rec["interactive"]["message"]
    assert "resolution: 128 px" in rec["interactive"]["message"]  # names the fastest instead
    assert "no setting meets the 0.01 % error tolerance" in rec["fitting"]["message"]
    assert "4096" in rec["fitting"]["message"]                   # the most accurate
    empty = recommend([])
    assert empty["fitting"]["pick"] is None and "no setting was measured" in empty["fitting"]["message"]


def test_recommend_restricted_to_an_output_resolution():
    rows = [dict(r,
                 resolution=int(r["setting"].split()[0]) if r["knob"] == "resolution" else 256)
                 for r in _table()]
    rec = recommend(rows, ground_truth_budget_s=1.0, resolution=256)
    assert rec["ground_truth"]["name"] == "baseline (B)"   # 512 px no longer qualifies; float64 is a tie
    assert rec["ground_truth"]["rule"].endswith("at 256 px")
    assert recommend(rows, ground_truth_budget_s=1.0)["ground_truth"]["name"] == "resolution: 512 px"


def test_recommend_per_knob():
    per = recommend_per_knob(_table(), frame_budget_ms=33, error_tolerance=1.0, ground_truth_budget_s=60)
    assert set(per) == {"resolution", "precision", "bake rays (full PRT)"}
    assert per["resolution"] == {"interactive": "baseline", "fitting": "baseline", "ground_truth": "512 px"}
    # full PRT rows are not compared with the MoMo-PRT baseline; 4096 rays are over the frame budget
    full = per["bake rays (full PRT)"]
    assert (full["interactive"].startswith("none (fastest: 4096")
            and full["fitting"] == full["ground_truth"] == "4096")
    strict = recommend_per_knob(_table(), error_tolerance=0.3)
    assert strict["resolution"]["fitting"] == "none (most accurate: 512 px, 0.5 %)"


def test_recommend_per_knob_with_explicit_baseline_rows():
    rows = _table()
    rows[0]["baseline_of"] = ["precision"]                 # the baseline stands for precision only
    rows[4]["baseline_of"] = ["resolution"]                # an odd choice, to see that it is followed
    per = recommend_per_knob(rows, ground_truth_budget_s=60)
    assert per["precision"]["ground_truth"] == "baseline"  # 0.8 vs 0.799: a tie, the faster wins
    assert per["resolution"]["ground_truth"] == "baseline"  # the full PRT row (0.1 %) now holds the value
    assert per["resolution"]["interactive"] == "128 px"


# ------------------------------------------------------------------------------------------ the experiment
def _tiny_run(tmp_path, **overrides):
    model = load_model("synthetic", resolution=20)
    kw = {
        "baseline": {"kind": "vector", "bands": 3, "num_rays": 16, "n": 8, "resolution": 24},
        "training": {"k": 1, "shard_size": 4},
        "ground_truth": {"kind": "vector", "bands": 3, "num_rays": 256, "resolution": 24},
        "evaluation": {"distances": [1.0], "per_distance": 2},
        "knobs": {"full_prt_rays": [4, 64], "full_prt_bands": [], "full_prt_kinds": [], "training_rays": [],
                  "bands": [],
               "kinds": [], "coefficients": [],
               "training_sizes": [], "ridges": [], "per_pixel": [], "resolutions": [],
               "dtypes": ["float32", "float64"], "references": ["local"]},
        "timing": {"repeats": 3, "warmup": 1},
        "workers": 1, "progress": False,
    }
    kw.update(overrides)
    return run_pareto(model, tmp_path / "run", tmp_path / "cache", **kw)


def test_run_pareto_tiny_sanity(tmp_path):
    m = _tiny_run(tmp_path)
    rows = {(r["knob"], r["setting"]): r for r in m["rows"]}
    assert {k for k, _ in rows} == {"baseline", "bake rays (full PRT)", "precision", "reference"}
    for r in m["rows"]:
        assert r["frame_ms"] > 0 and math.isfinite(r["frame_ms"]) and math.isfinite(r["fit_ms"]), r
        assert (0 <= r["error"] < 50 and math.isfinite(r["error_side"])
                and math.isfinite(r["error_ambient"])), r
        assert math.isfinite(r["error_filtered"]) and math.isfinite(r["filtered_side"]), r
        assert isinstance(r["pareto"], bool)
    # Same kind and bands as the ground truth: the full-PRT error is Monte Carlo noise, 64 rays << 4 rays
    few, many = rows[("bake rays (full PRT)", "4")], rows[("bake rays (full PRT)", "64")]
    assert many["error"] < 0.7 * few["error"]
    assert many["bake_ms"] > few["bake_ms"] > 0 and many["frame_ms"] > many["render_ms"]
    # float64 renders the same image as float32 up to rounding
    base = rows[next(k for k in rows if k[0] == "baseline")]
    assert abs(rows[("precision", "float64")]["error"] - base["error"]) < 1e-3
    assert base["offline_s"] == pytest.approx(8 * base["offline_bake_s_per_shape"] + base["offline_fit_s"])
    assert any(r["pareto"] for r in m["rows"])
    # outputs
    run = tmp_path / "run"
    for name in ("pareto.csv", "pareto.md", "recommendations.md", "metrics.json"):
        assert (run / name).stat().st_size > 100, name
    assert (run / "pareto.png").stat().st_size > 5000
    assert len((run / "pareto.csv").read_text().strip().splitlines()) == len(m["rows"]) + 1
    flat = json.loads((run / "metrics.json").read_text())
    assert all(not isinstance(v, (dict, list)) for v in flat.values())
    assert (flat["settings_measured"] == len(m["rows"])
            and flat["baseline/error"] == pytest.approx(base["error"]))
    assert flat["pick_interactive"] != ""


def test_ridge_knob_shows_an_unregularised_fit_overfitting(tmp_path):
    # 8 noisy training shapes for 6 driving coefficients: without a ridge the fit chases the noise. Measured:
    # 6.9 % against 2.9 % for the held-out choice of the baseline (2.4x); the bound leaves a margin to 1.5x.
    knobs = {"full_prt_rays": [], "full_prt_bands": [], "full_prt_kinds": [], "training_rays": [],
             "bands": [], "kinds": [], "coefficients": [], "training_sizes": [], "ridges": [0.0],
             "per_pixel": [], "resolutions": [], "dtypes": [], "references": []}
    rows = {r["knob"]: r for r in _tiny_run(tmp_path, knobs=knobs)["rows"]}
    assert rows["ridge weight"]["setting"] == "0" and rows["ridge weight"]["ridge"] == 0.0
    assert rows["ridge weight"]["error"] > 1.5 * rows["baseline"]["error"]
    # the same per-frame work: timed as the baseline
    assert rows["ridge weight"]["frame_ms"] == rows["baseline"]["frame_ms"]


def test_run_pareto_rejects_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="multiple of every tested resolution"):
        _tiny_run(tmp_path, ground_truth={"resolution": 30})
    with pytest.raises(ValueError, match="at least the largest tested band count"):
        _tiny_run(tmp_path, ground_truth={"bands": 2})
    with pytest.raises(ValueError, match=r"timing: unknown option\(s\) \['repeat'\]"):
        _tiny_run(tmp_path, timing={"repeat": 3})


TINY = ["model=synthetic", "model.resolution=20", "baseline.n=8", "baseline.num_rays=16",
        "baseline.resolution=24", "training.k=1",
        "training.shard_size=4", "ground_truth.num_rays=128", "ground_truth.resolution=48",
        "evaluation.distances=[1.0]", "evaluation.per_distance=1", "knobs.full_prt_rays=[8]",
        "knobs.full_prt_knob_rays=8",
        "knobs.training_rays=[8]", "knobs.bands=[2,3]", "knobs.training_sizes=[6,8]",
        "knobs.coefficients=[2,6]", "knobs.ridges=[1.0]",
        "knobs.resolutions=[12,24]", "timing.repeats=2", "timing.warmup=1", "workers=1", "progress=false"]


def test_script_runs_with_tiny_overrides(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "scripts" / "pareto.py"), "experiment=pareto_synthetic", *TINY,
           f"hydra.run.dir={run}", f"paths.cache_dir={tmp_path / 'cache'}"]
    out = subprocess.run(cmd, check=False, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    with open(run / "pareto.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["knob"] for r in rows} == {"baseline", "training shapes", "bake rays (training)",
                                         "driving coefficients", "ridge weight",
                                        "transfer kind", "SH bands", "shading", "resolution", "precision",
                                        "reference", "bake rays (full PRT)", "SH bands (full PRT)",
                                        "transfer kind (full PRT)"}
    assert {r["setting"] for r in rows if r["knob"] == "resolution"} == {"12 px"}
    md = (run / "pareto.md").read_text()
    assert "| knob | setting | pipeline | frame [ms] |" in md and "Pareto front" in md
    rec = (run / "recommendations.md").read_text()
    assert "lowest error among settings with a frame time <= 33 ms" in rec and "## Per knob" in rec
    flat = json.loads((run / "metrics.json").read_text())
    assert flat["gt_resolution"] == 48 and flat["threads"] == 1 and "resolution/12_px/error" in flat


def _compose(overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="pareto", overrides=list(overrides), return_hydra_config=True)


@pytest.mark.parametrize("preset,model", [("pareto_synthetic", "synthetic"), ("pareto_ict", "ict")])
def test_presets_compose(preset, model):
    cfg = _compose([f"experiment={preset}"])
    assert cfg.model.name_or_path == model and cfg.threads == 1
    assert cfg.baseline.kind == "matrix" and cfg.baseline.bands == 3 and cfg.baseline.resolution == 256
    assert (list(cfg.regions) == ["face"] and cfg.ground_truth.num_rays == 4096
            and 5 in cfg.knobs.full_prt_bands)
    tiny = _compose([f"experiment={preset}", *TINY[2:]])
    assert tiny.baseline.n == 8 and list(tiny.knobs.resolutions) == [12, 24]


@pytest.mark.slow
def test_ict_preset_runs_tiny(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "scripts" / "pareto.py"), "experiment=pareto_ict",
           *TINY[2:], f"hydra.run.dir={run}", f"paths.cache_dir={tmp_path / 'cache'}"]
    out = subprocess.run(cmd, check=False, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    flat = json.loads((run / "metrics.json").read_text())
    assert flat["model"] == "ict-facekit" and flat["baked_vertices"] == 9409


@pytest.mark.parametrize("kind", ["matrix", "vector"])
def test_fewer_bands_are_the_truncation_of_a_bake(kind):
    """run_pareto trains lower-band models on the truncated training set: that must equal a real bake."""
    from momoprt_torch.experiments.pareto import _truncated
    from momoprt_torch.prt import bake_transfer

    model = load_model("synthetic", resolution=20)
    baked = bake_transfer(model.mean, model.faces, bands=4, kind=kind, num_rays=64, progress=False)
    four = baked.transfer
    two = bake_transfer(model.mean, model.faces, bands=2, kind=kind, num_rays=64, progress=False).transfer
    assert float(baked.ao.min()) < 0.95  # some vertices are occluded, so the bands interact
    nv = four.shape[0]
    theta = torch.zeros(1, 3)
    (_, cut), = list(_truncated([(theta, four.reshape(1, -1))], nv, kind, 4, 2))
    assert torch.equal(cut.view(two.shape), two)
