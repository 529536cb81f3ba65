"""momoprt_torch.experiments.collect and scripts/collect.py on hand-built Hydra run trees: complete, failed
(traceback in the log, job_status.json), missing, corrupt, running, nested and mixed-type metrics."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from momoprt_torch.experiments.collect import (
    collect_runs,
    expected_sweep_jobs,
    flatten_metrics,
    select_metrics,
    write_collection,
)

ROOT = Path(__file__).resolve().parents[1]
SWEEPER = "hydra._internal.core_plugins.basic_sweeper.BasicSweeper"
TRACEBACK = """[2026-01-01 10:00:00,000][train][INFO] - model synthetic: 300 vertices
Traceback (most recent call last):
  File "scripts/train.py", line 20, in main
    raise RuntimeError("embree ran out of rays")
RuntimeError: embree ran out of rays
"""


def _job(path: Path, overrides, *, name="train", num=0, experiment=None, metrics=None, log="", status=None,
         raw_metrics=None):
    """A run dir as Hydra writes it: .hydra/{config,hydra,overrides}.yaml, <name>.log, metrics.json."""
    (path / ".hydra").mkdir(parents=True)
    (path / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(list(overrides)))
    (path / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"seed": 0}))
    hydra = {"hydra": {"job": {"name": name, "num": num},
                       "runtime": {"choices": {"experiment": experiment, "model": "synthetic"}}}}
    (path / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump(hydra))
    (path / f"{name}.log").write_text(log)
    if metrics is not None:
        (path / "metrics.json").write_text(json.dumps(metrics))
    if raw_metrics is not None:
        (path / "metrics.json").write_text(raw_metrics)
    if status is not None:
        (path / "job_status.json").write_text(json.dumps(status))
    return path


def _multirun_yaml(root: Path, params: dict, task: list, name="train", target=SWEEPER):
    root.mkdir(parents=True, exist_ok=True)
    cfg = {"seed": 0, "hydra": {"job": {"name": name}, "sweeper": {"_target_": target, "max_batch_size": None,
                                                                    "params": params},
                                "overrides": {"task": task, "hydra": ["hydra/launcher=joblib"]},
                                "run": {"dir": "outputs/${now:%Y}"}}}
    (root / "multirun.yaml").write_text(yaml.safe_dump(cfg))


def _metrics(side, ambient, n):
    return {"error_within_2sigma": {"momo_prt/side": side, "momo_prt/ambient": ambient},
            "error_by_distance": {"momo_prt/side": {"distance": [1.0, 2.0], "mean": [side / 2, side]}},
            "per_sample": [0.1 * i for i in range(40)], "kind": "matrix", "converged": True, "note": None,
            "training_set": {"samples": n}}


@pytest.fixture()
def sweep(tmp_path):
    """6 expected jobs (dataset.n = 8, 16, 32 x seed = 0, 1): 0, 1, 5 ok; 2 failed (traceback); 3 missing;
    4 corrupt metrics.json; plus job 6, a leftover not in the sweep definition, still running."""
    root = tmp_path / "multirun" / "train" / "2026-01-01_10-00-00"
    _multirun_yaml(root, {"dataset.n": "8,16,32"},
                   ["seed=0,1", "progress=false", "experiment=sweep_training_size"])
    common = ["progress=False", "experiment=sweep_training_size"]
    combos = [(n, s) for n in (8, 16, 32) for s in (0, 1)]

    def ov(i):
        n, s = combos[i]
        return [f"dataset.n={n}", f"seed={s}", *common]

    _job(root / "0", ov(0), num=0, experiment="sweep_training_size", metrics=_metrics(0.03, 0.05, 8))
    _job(root / "1", ov(1), num=1, experiment="sweep_training_size", metrics=_metrics(0.025, 0.045, 8))
    _job(root / "2", ov(2), num=2, experiment="sweep_training_size", log=TRACEBACK)
    _job(root / "4", ov(4), num=4, experiment="sweep_training_size",
         raw_metrics='{"error_within_2sigma": {"mom')
    m5 = _metrics(0.01, 0.02, 32)
    m5["error_within_2sigma"]["momo_prt/side"] = "n/a"  # mixed types in one column
    m5["extra"] = {"only": 1}
    _job(root / "5", ov(5), num=5, experiment="sweep_training_size", metrics=m5)
    _job(root / "6", ["dataset.n=64", "seed=0", *common], num=6, experiment="sweep_training_size",
         log="[2026-01-01 10:00:00,000][train][INFO] - baking 64 shapes\n"
             "[2026-01-01 10:00:01,000][train][INFO] - error within 2 sigma is computed last\n")
    return root


def test_flatten_metrics_nested_lists_and_types():
    flat = flatten_metrics({"a": {"b": 1.5, "c": [1, 2]}, "t": "x", "f": False, "n": None, "e": [], "d": {},
                            "long": list(range(20)) + [float("nan")], "objs": [{"k": 1}, {"k": 2}],
                            "longtext": ["s"] * 30, "path": Path("/x")}, max_list=16)
    assert flat["a.b"] == 1.5 and flat["a.c.0"] == 1 and flat["a.c.1"] == 2
    assert (flat["t"] == "x" and flat["f"] is False and flat["n"] is None and flat["e"] == "[]"
            and flat["d"] == "{}")
    # NaN left out of the statistics
    assert flat["long.len"] == 21 and flat["long.mean"] == pytest.approx(9.5)
    assert (flat["long.min"], flat["long.max"]) == (0.0, 19.0)
    assert (flat["objs.0.k"] == 1 and flat["objs.1.k"] == 2 and flat["longtext.len"] == 30
            and flat["path"] == "/x")
    assert flatten_metrics(3.0) == {"value": 3.0} and flatten_metrics([1, 2]) == {"value.0": 1, "value.1": 2}
    assert math.isnan(flatten_metrics([float("nan")] * 20)["value.mean"])


def test_expected_jobs_follow_hydra_basic_sweeper():
    jobs, note = expected_sweep_jobs({"hydra": {"sweeper": {"_target_": SWEEPER, "params": {"a": "1,2"}},
                                                "overrides": {"task": ["b=x,y,z", "c=true", "d=[1,2]"]}}})
    assert note == "" and len(jobs) == 6
    assert jobs[0] == ["a=1", "b=x", "c=True", "d=[1,2]"] and jobs[-1] == ["a=2", "b=z", "c=True", "d=[1,2]"]
    # the command line replaces a preset's sweep of the same key
    jobs, _ = expected_sweep_jobs({"hydra": {"sweeper": {"params": {"a": "1,2,3"}},
                                             "overrides": {"task": ["a=7"]}}})
    assert jobs == [["a=7"]]
    jobs, note = expected_sweep_jobs({"hydra": {"sweeper": {"_target_": "hydra_plugins.optuna.OptunaSweeper"},
                                                "overrides": {"task": []}}})
    assert jobs is None and "Optuna" in note
    jobs, note = expected_sweep_jobs({"hydra": {"sweeper": {"params": {"a": "glob(*)"}},
                                                "overrides": {"task": []}}})
    assert jobs is None and "cannot expand" in note


def test_collect_partial_sweep_statuses_and_rows(sweep):
    c = collect_runs(sweep)
    assert [r.num for r in c.runs] == [0, 1, 2, 3, 4, 5, 6]
    status = {r.num: r.status for r in c.runs}
    assert status == {0: "ok", 1: "ok", 2: "failed", 3: "missing", 4: "corrupt", 5: "ok", 6: "running"}
    by = {r.num: r for r in c.runs}
    assert by[2].reason == "RuntimeError: embree ran out of rays" and by[2].log == sweep / "2" / "train.log"
    assert by[3].dir is None and by[3].params["dataset.n"] == "16" and by[3].params["seed"] == "1"
    assert "JSONDecodeError" in by[4].reason
    assert "error within 2 sigma is computed last" in by[6].reason  # the last log line, not an "error"
    assert by[0].metrics["error_within_2sigma.momo_prt/side"] == 0.03
    assert by[0].metrics["error_by_distance.momo_prt/side.mean.1"] == 0.03
    assert by[0].metrics["per_sample.len"] == 40 and by[0].metrics["converged"] is True
    assert by[5].metrics["error_within_2sigma.momo_prt/side"] == "n/a" and by[5].metrics["extra.only"] == 1
    assert by[0].experiment == "sweep_training_size" and by[0].name == "train"
    (s,) = c.sweeps
    assert s.expected_count == 6 and s.swept == ["dataset.n", "seed"] and s.name == "train"
    assert c.parameters == ["dataset.n", "seed"]
    assert c.counts() == {"ok": 3, "corrupt": 1, "failed": 1, "running": 1, "missing": 1}
    assert "5/6 expected jobs present (+1 not in the sweep definition)" in c.summary()
    assert c.summary().startswith("7 runs: 3 ok, 1 corrupt, 1 failed, 1 running, 1 missing")
    rows = c.rows(["error_within_2sigma.momo_prt/side"])
    assert [r["status"] for r in rows] == ["ok", "ok", "failed", "missing", "corrupt", "ok", "running"]
    assert rows[0]["dataset.n"] == "8" and rows[0]["error_within_2sigma.momo_prt/side"] == 0.03
    assert rows[3]["error_within_2sigma.momo_prt/side"] is None and rows[3]["dir"] == ""
    report = c.missing_report()
    assert len(report) == 4 and any("[missing] dataset.n=16 seed=1" in line for line in report)


def test_write_collection_tables_and_plots(sweep, tmp_path):
    c = collect_runs(sweep)
    out = write_collection(c, tmp_path / "report", x="dataset.n", y=["error_within_2sigma.*", "kind"])
    assert out["metrics"] == ["error_within_2sigma.momo_prt/side", "error_within_2sigma.momo_prt/ambient",
                              "kind"]
    with open(out["csv"], newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 7 and rows[2]["status"] == "failed" and rows[3]["status"] == "missing"
    # the CSV has every metric
    assert rows[0]["training_set.samples"] == "8" and rows[0]["per_sample.mean"] != ""
    assert rows[5]["extra.only"] == "1" and rows[0]["extra.only"] == ""
    md = out["markdown"].read_text()
    assert "| status | job | dataset.n | seed | error_within_2sigma.momo_prt/side |" in md
    assert "| ok | 0 | 8 | 0 | 0.03 | 0.05 | matrix |" in md and "| missing | 3 | 16 | 1 |" in md
    missing = md.split("## Missing or failed runs")[1]
    assert (
        "2026-01-01_10-00-00/2 [failed] dataset.n=16 seed=0: RuntimeError: embree ran out of rays" in missing
    )
    assert "[missing]" in missing and "[corrupt]" in missing and "[running]" in missing
    names = sorted(p.name for p in out["plots"])
    # "n/a" in one run does not break the plot; "kind" is text: no plot
    assert names == ["error_within_2sigma.momo_prt_ambient_vs_dataset.n.png",
                     "error_within_2sigma.momo_prt_side_vs_dataset.n.png"]
    assert all(p.stat().st_size > 5000 for p in out["plots"])
    # defaults: x is the first numeric swept parameter, metrics the shallow error columns
    auto = write_collection(c, tmp_path / "auto")
    assert auto["x"] == "dataset.n"
    assert auto["metrics"][:2] == ["error_within_2sigma.momo_prt/side",
                                   "error_within_2sigma.momo_prt/ambient"]
    assert not any(m.startswith("per_sample") for m in auto["metrics"])


def test_status_files_single_runs_and_problems(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    base = tmp_path / "outputs"
    _job(base / "fit" / "a", ["seed=1"], name="fit",
         status={"status": "failed", "error": "ValueError: bad target", "traceback": "..."})
    _job(base / "fit" / "b", ["seed=2"], name="fit", status={"status": "completed"})
    _job(base / "fit" / "c", ["seed=3"], name="fit",
         status={"status": "running", "pid": dead.pid, "host": os.uname().nodename})
    _job(base / "fit" / "d", ["seed=4"], name="fit", status={"status": "running", "pid": os.getpid(),
                                                             "host": os.uname().nodename})
    _job(base / "train" / "e", [], name="train", metrics={"x": 1},
         log="[2026-01-01 10:00:00,000][train][ERROR] - a warning-level problem that did not stop the job\n")
    bench = _job(base / "benchmark_render" / "g", ["repeats=3"], name="benchmark_render")
    (bench / "benchmark_render.json").write_text(json.dumps([{"ms": 4.5}, {"ms": 5.5}]))  # <job>.json
    bad = _job(base / "train" / "f", [], name="train", metrics={"x": 2})
    (bad / ".hydra" / "overrides.yaml").write_text("[unclosed")
    (base / "cache" / "set").mkdir(parents=True)
    (base / "cache" / "set" / "shard_00000.safetensors").write_bytes(b"\0")
    c = collect_runs(base)
    status = {r.dir.name: (r.status, r.reason) for r in c.runs}
    assert status["a"] == ("failed", "ValueError: bad target")
    assert status["b"][0] == "no_metrics" and "metrics.json" in status["b"][1]
    assert status["c"][0] == "failed" and "ended without finishing" in status["c"][1]
    assert status["d"][0] == "running"  # its process (this one) is alive
    assert status["e"][0] == "ok" and status["f"][0] == "ok"  # metrics win over log noise
    assert status["g"][0] == "ok" and {r.dir.name: r for r in c.runs}["g"].metrics == {"value.0.ms": 4.5,
                                                                                       "value.1.ms": 5.5}
    assert len(c.runs) == 7 and c.sweeps == []
    assert any("overrides.yaml" in p for p in c.problems)
    assert c.parameters == ["repeats", "seed"]
    assert [r.dir.name for r in collect_runs(base, job_name="train").runs] == ["e", "f"]
    # several roots, the same run twice: collected once; an excluded folder is skipped
    two = collect_runs([base / "fit", base / "fit" / "a", base / "train"], exclude=[base / "train" / "f"])
    assert sorted(r.dir.name for r in two.runs) == ["a", "b", "c", "d", "e"]
    # no run with both a seed and metrics: no plot, no crash
    out = write_collection(c, tmp_path / "r", x="seed")
    assert out["plots"] == [] and "| failed | a |  | 1 |" in out["markdown"].read_text()
    out = write_collection(c, tmp_path / "r2")  # x: the first numeric parameter; one point is still a plot
    assert out["x"] == "repeats" and [p.name for p in out["plots"]] == ["value.0.ms_vs_repeats.png",
                                                                       "value.1.ms_vs_repeats.png"]


def test_unreadable_multirun_yaml_and_empty_roots(tmp_path):
    root = tmp_path / "sweep"
    root.mkdir()
    (root / "multirun.yaml").write_text("hydra: [unclosed")
    _job(root / "0", ["a=1"], num=0, metrics={"err": 1.0})
    _job(root / "1", ["a=2"], num=1, metrics={"err": 2.0})
    c = collect_runs(root)
    assert [r.status for r in c.runs] == ["ok", "ok"] and c.sweeps[0].expected is None
    assert "unknown" in c.sweeps[0].note and c.parameters == ["a"]
    assert write_collection(c, tmp_path / "o")["x"] == "a"
    empty = collect_runs(tmp_path / "sweep" / "0" / ".hydra")
    assert empty.runs == [] and empty.summary() == "no runs found"
    out = write_collection(empty, tmp_path / "e")
    assert out["plots"] == [] and "no runs found" in out["markdown"].read_text()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        collect_runs(tmp_path / "nope")


def test_select_metrics_patterns(sweep):
    c = collect_runs(sweep)
    assert select_metrics(c, "error_by_distance.*.mean.*") == ["error_by_distance.momo_prt/side.mean.0",
                                                              "error_by_distance.momo_prt/side.mean.1"]
    assert select_metrics(c, ["training_set.samples", "nothing*"]) == ["training_set.samples"]
    assert select_metrics(c, limit=1) == ["error_within_2sigma.momo_prt/side"]


def test_collect_script_reports_partial_sweep_and_exits_zero(sweep, tmp_path):
    run = tmp_path / "collect_run"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "collect.py"), f"root={sweep}",
                           "x=dataset.n",
                           "metrics=[error_within_2sigma.momo_prt/side]", f"hydra.run.dir={run}"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((run / "metrics.json").read_text())
    assert summary["runs"] == 7 and summary["status.ok"] == 3 and summary["status.missing"] == 1
    assert summary["sweeps"][0]["expected"] == 6 and summary["x"] == "dataset.n"
    assert len(summary["not_ok"]) == 4
    assert (run / "runs.csv").is_file() and (
        run / "error_within_2sigma.momo_prt_side_vs_dataset.n.png"
    ).is_file()
    logged = (run / "collect.log").read_text()
    assert ("WARNING" in logged and "4 of 7 runs are not ok" in logged
            and "[missing] dataset.n=16 seed=1" in logged)
    # collecting the tree that holds the collector's own run dir skips that dir
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "collect.py"), f"root={tmp_path}",
                           f"hydra.run.dir={tmp_path / 'again'}"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    again = json.loads((tmp_path / "again" / "metrics.json").read_text())
    assert again["runs"] == 8  # the 7 sweep rows and the first collect run (ok: it wrote metrics.json)
