"""The real fitting-step benchmark (momoprt_torch.experiments.benchmark_fit) on a tiny head: every stage
label of the fitter is seen by the profiler, the step schedule runs exactly its iterations, the report is
written."""

from __future__ import annotations

import json

import pytest

from momoprt_torch import load_model
from momoprt_torch.experiments.benchmark_fit import benchmark_fit_step, stand_in_regression, step_schedule
from momoprt_torch.fitting import Schedule
from momoprt_torch.fitting.fitter import STEP_STAGES


@pytest.fixture(scope="module")
def small():
    return load_model("synthetic", resolution=24)


def test_step_schedule_is_the_photometric_stage_without_early_stop():
    s = step_schedule(7)
    assert len(s.stages) == 1 and s.stages[0].iterations == 7 and s.min_iterations > 7
    assert s.stages[0].weights == Schedule.default().stages[-1].weights


def test_benchmark_times_every_stage_and_writes_its_report(small, tmp_path):
    reg = stand_in_regression(small, "shape:0-3", num_rays=8)
    m = benchmark_fit_step(small, reg, tmp_path, width=32, iterations=3, warmup=1, whole_fit=False,
                           fitter={"antialias": True}, batch=0)
    for shading in ("local", "momo_prt"):
        stages = m["modes"][shading]["stages_cpu_ms"]
        assert set(stages) == set(STEP_STAGES)
        # every stage of a photometric iteration ran under its label (the optimizer step is sub-ms)
        assert all(stages[k] > 0 for k in ("model", "normals", "rasterize", "light", "shading", "antialias",
                                           "loss", "backward")), stages
        assert sum(m["modes"][shading]["stages_ms"].values()) == pytest.approx(
            m["modes"][shading]["iteration_cpu_ms"]
        )
    # MoMo-PRT evaluates its regression in the transfer stage, the local model does nothing there
    # (measured 3-4x the local stage's bookkeeping on small heads)
    assert (
        m["modes"]["momo_prt"]["stages_cpu_ms"]["transfer"]
        > 1.5 * m["modes"]["local"]["stages_cpu_ms"]["transfer"]
    )
    saved = json.loads((tmp_path / "fit_speed.json").read_text())
    assert saved["iteration_ms/momo_prt"] == m["iteration_ms/momo_prt"]
    assert "| backward, CPU ms |" in (tmp_path / "fit_speed.md").read_text()


def test_batch_fits_match_single_fits_and_cost_less(small, tmp_path):
    reg = stand_in_regression(small, "shape:0-3", num_rays=8)
    m = benchmark_fit_step(small, reg, tmp_path, width=32, iterations=4, warmup=1, whole_fit=True,
                           fitter={"antialias": True}, batch=4, shadings=["momo_prt"])
    b = m["modes"]["momo_prt"]["batch"]
    # Batch elements are independent fits (per-image loss means, per-element Adam), so they agree with single
    # fits up to rounding, which Adam's sign-like first steps amplify to a fraction of one step (0.05 x 0.5
    # sigma): measured 4e-4 sigma here (2e-3 on ICT-FaceKit at 256 px); the bound is a tenth of a step.
    assert b["batch"] == 4 and b["max_shape_difference"] < 0.1 * 0.05 * 0.5
    # On a tiny head per-call overheads dominate, which one batch pays once: measured 2.3x; bound 1.3x.
    assert b["throughput_ratio"] > 1.3
    assert m["fit_memory_mb/momo_prt"] >= 0
    assert "| batch throughput gain (x) |" in (tmp_path / "fit_speed.md").read_text()


def test_bad_input(small, tmp_path):
    reg = stand_in_regression(small, "shape:0", num_rays=4)
    with pytest.raises(ValueError, match="iterations"):
        benchmark_fit_step(small, reg, tmp_path, iterations=0)
    with pytest.raises(ValueError, match="shadings"):
        benchmark_fit_step(small, reg, tmp_path, shadings=["full_prt"])
    with pytest.raises(ValueError, match="mask"):
        benchmark_fit_step(small, reg, tmp_path, mask="skin")
