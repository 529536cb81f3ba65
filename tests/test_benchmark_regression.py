"""The regression-cost benchmark (forward pass against a plain matmul over the same bytes): its bookkeeping,
summary fits, plot and files. The script end to end is tested in test_transfer.py."""

import json
import statistics

import pytest
import torch

from momoprt_torch.regression.benchmark import (
    GOAL_RATIO,
    _growth,
    benchmark_table,
    bytes_moved,
    plot_benchmark,
    run_benchmark,
    summarise,
)


def test_bytes_moved_known_value():
    # (P + 1) V D basis read + B V D output written, float32
    assert bytes_moved(v=1000, p=6, b=1, d=81) == (7 + 1) * 1000 * 81 * 4
    assert bytes_moved(v=10, p=2, b=8, d=9, itemsize=8) == 11 * 10 * 9 * 8


def _row(kind, v, p, b, fwd, mm):
    d = 9 if kind == "vector" else 81
    return {"kind": kind, "V": v, "P": p, "B": b, "D": d, "bytes": bytes_moved(v, p, b, d),
            "seconds": {"forward": fwd, "matmul": mm}, "ratio": {"forward": fwd / mm, "forward_vdp": 1.0,
            "forward_addmm": 1.0, "matmul_p": 1.0, "auto": 1.0, "auto_grad": 1.0},
            "forward_within_goal": fwd / mm <= GOAL_RATIO, "auto_vs_fastest": 1.0}


def test_growth_of_time_proportional_to_bytes():
    # time = bytes / bandwidth: slope 1; a cache regime (faster below 32 MiB) shows in the bandwidths
    rows = [_row("matrix", v, p, 1, bytes_moved(v, p, 1, 81) / (20e9 if bytes_moved(v, p, 1, 81) < 32 * 2**20
                                                                   else 6e9), 1.0)
            for v in (1000, 5000, 20000, 50000) for p in (6, 20)]
    g = _growth(rows, "forward", large_mb=32)
    assert g["n"] == 8 and g["n_large"] == sum(r["bytes"] >= 32 * 2**20 for r in rows) == 5
    assert g["loglog_slope_large"] == pytest.approx(1.0, abs=1e-9) and g["loglog_slope"] > 1.0
    assert g["median_gb_s_small"] == pytest.approx(20.0) and g["median_gb_s_large"] == pytest.approx(6.0)
    one = _growth(rows[:1], "forward")
    assert one["loglog_slope"] is None  # one size has no slope
    assert _growth([], "forward") is None


def test_summarise_goal_groups():
    rows = [_row("vector", 1000, 6, 1, 2.0, 1.0), _row("vector", 50000, 6, 1, 1.1, 1.0),
            _row("matrix", 1000, 6, 1, 1.3, 1.0), _row("matrix", 1000, 6, 8, 0.9, 1.0)]
    s = summarise({"rows": rows})
    groups = {(g["kind"], g["B"]): g for g in s["goal_by_group"]}
    assert groups[("vector", 1)]["within"] == 1 and groups[("vector", 1)]["max_ratio"] == 2.0
    assert groups[("vector", 1)]["worst"] == "(1000, 6)"
    assert groups[("matrix", 1)]["within"] == 1  # exactly at the goal counts as within
    assert s["forward_within_goal"] == 0.75 and s["goal_ratio"] == GOAL_RATIO


def test_run_benchmark_tiny_writes_files(tmp_path):
    res = run_benchmark(tmp_path, threads=1, vertices=[200, 800], params=[3], batch=[1],
                        kinds=["vector", "matrix"], repeats=2, warmup=1, min_time=0.0, progress=False)
    assert len(res["rows"]) == 4
    for r in res["rows"]:
        # forward and matmul stream the same bytes, so their time ratio is the inverse of their bandwidths
        assert r["ratio"]["forward"] == pytest.approx(r["matmul_gb_s"] / r["forward_gb_s"], rel=1e-6)
        # bandwidths in a plausible range for one CPU core (unit errors are off by 1e3 or more): measured
        # 0.3-27 GB/s at these sizes
        assert 0.01 < r["forward_gb_s"] < 500 and 0.01 < r["matmul_gb_s"] < 500
        assert r["bytes"] == bytes_moved(r["V"], r["P"], r["B"], r["D"])
        assert r["weight_mb"] == pytest.approx((r["P"] + 1) * r["V"] * r["D"] * 4 / 2**20, abs=0.01)
    for name in ("benchmark_regression.json", "benchmark_regression.md", "benchmark_regression.png",
                 "metrics.json"):
        assert (tmp_path / name).stat().st_size > 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    rows = res["rows"]
    within = sum(r["ratio"]["forward"] <= 1.3 for r in rows) / len(rows)
    assert metrics["goal/forward_within_1.3x_fraction"] == pytest.approx(within)
    matrix = sorted(r["ratio"]["forward"] for r in rows if r["kind"] == "matrix" and r["B"] == 1)
    assert metrics["ratio_median/forward_matrix_B1"] == pytest.approx(statistics.median(matrix))
    assert "loglog_slope/forward_vector_B1" in metrics
    md = benchmark_table(res)
    assert "forward GB/s" in md and "within 1.3x" in md and "## Growth" in md
    assert plot_benchmark(res, tmp_path / "again.png").exists()


def test_run_benchmark_skips_oversized(tmp_path):
    res = run_benchmark(tmp_path, vertices=[100], params=[2], batch=[1], kinds=["matrix"], repeats=1,
                        warmup=1, min_time=0.0, max_weight_mb=1e-6, progress=False)
    assert res["rows"] == [] and len(res["skipped"]) == 1
    assert not (tmp_path / "benchmark_regression.png").exists()
    assert torch.get_num_threads() >= 1
