"""scripts/reproduce.py: every published experiment runs (tiny, --quick) and the documents are written from
the runs; a rerun resumes; failures are reported, not hidden."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from momoprt_torch.experiments.reproduce import (
    README_BEGIN,
    README_END,
    Experiment,
    run_reproduction,
    summary_markdown,
    update_readme,
)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = OmegaConf.load(ROOT / "configs" / "reproduce.yaml")


# The default suite runs these (about 1.5 min); every experiment runs in `--slow` and in .ci/run, which
# calls `python scripts/reproduce.py --quick jobs=2` itself (about 5 min on 2 cores).
SUBSET = ["train", "fig3_ict", "table1_ict", "table1_synthetic", "regression_cost", "transfer_limit"]


@pytest.mark.parametrize("names", [pytest.param(SUBSET, id="subset"),
                                   pytest.param(None, id="all", marks=pytest.mark.slow)])
def test_quick_reproduction_runs_every_experiment_and_resumes(tmp_path, names):
    run = tmp_path / "quick"
    only = [] if names is None else [f"only=[{','.join(names)}]"]
    cmd = [sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--quick", "progress=false", *only,
           f"hydra.run.dir={run}"]
    out = subprocess.run(cmd, check=False, cwd=tmp_path, capture_output=True, text=True, timeout=1800)
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads((run / "metrics.json").read_text())
    names = list(CONFIG.experiments) if names is None else names
    assert [summary["records"][n]["status"] for n in names] == ["ok"] * len(names)
    results = (run / "docs" / "results.md").read_text()
    for name in names:
        spec = CONFIG.experiments[name]
        assert f"## {spec.title}" in results, name
        assert spec.report is None or (run / name / spec.report).is_file(), name
        section = results.split(f"## {spec.title}", 1)[1].split("\n## ", 1)[0]
        assert "Not available" not in section, name
    assert "quick: tiny settings" in results
    figures = sorted(p.name for p in (run / "docs" / "figures").iterdir())
    assert "train_error_vs_distance.png" in figures and "table1_ict_table1.png" in figures
    for link in [line for line in results.splitlines() if line.startswith("![")]:
        assert (run / "docs" / link.split("](")[1].rstrip(")")).is_file(), link
    again = subprocess.run(cmd, check=False, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    resumed = json.loads((run / "metrics.json").read_text())
    assert {resumed["records"][n]["status"] for n in names} == {"skipped"}


def test_a_failing_experiment_is_reported_and_fails_the_run(tmp_path):
    good = Experiment("cost", "Regression cost", "benchmark_regression",
                      quick=["vertices=[100]", "params=[2]",
                      "batch=[1]", "kinds=[vector]", "repeats=1", "warmup=0", "min_time=0"],
                      report="benchmark_regression.md", summary={"rows": "rows.len"})
    bad = Experiment("broken", "A broken one", "benchmark_regression", quick=["no_such_key=1"])
    summary = run_reproduction([good, bad], tmp_path, quick=True, progress=False)
    assert summary["failed"] == ["broken"] and summary["records"]["cost"]["status"] == "ok"
    assert "exit status" in summary["records"]["broken"]["error"]
    text = Path(summary["results"]).read_text()
    assert ("## A broken one" in text and "**Not available**: failed" in text
            and "| kind | V | P | B |" in text)
    # the finished run says which code made it: the commit in its section and in its own folder
    made = json.loads((tmp_path / "cost" / "reproduce.json").read_text())
    assert made["command"].startswith("python scripts/benchmark_regression.py") and made["seconds"] > 0
    assert f"Made: commit {made['commit'][:12]}" in text and f"started {made['started']}" in text


def _cost(name: str, *extra: str) -> Experiment:
    """A seconds-long real experiment (the regression cost benchmark at one tiny size)."""
    return Experiment(name, name.title(), "benchmark_regression", quick=[
        "vertices=[100]", "params=[2]", "batch=[1]", "kinds=[vector]", "repeats=1", "warmup=0", "min_time=0",
        *extra], report="benchmark_regression.md")


def test_two_jobs_run_at_once_and_a_run_that_reads_another_waits_for_it(tmp_path):
    # b reads a's run folder; c is independent, so with two jobs it runs beside a
    exps = [_cost("a"), _cost("b", "+after={runs}/a/benchmark_regression.json"), _cost("c")]
    summary = run_reproduction(exps, tmp_path, quick=True, progress=False, jobs=2)
    assert summary["failed"] == [] and list(summary["records"]) == ["a", "b", "c"]
    made = {n: json.loads((tmp_path / n / "reproduce.json").read_text()) for n in "abc"}
    starts = {n: m["started_unix"] for n, m in made.items()}
    ends = {n: m["started_unix"] + m["seconds"] for n, m in made.items()}
    assert starts["b"] >= ends["a"], (starts, ends)
    assert starts["c"] < ends["a"], (starts, ends)  # c did not wait for a


def test_a_run_whose_need_failed_is_failed_without_running_and_cycles_are_refused(tmp_path):
    exps = [_cost("a", "no_such_key=1"), _cost("b", "+after={runs}/a/x")]
    summary = run_reproduction(exps, tmp_path, quick=True, progress=False, jobs=2)
    assert summary["failed"] == ["a", "b"]
    assert "it needs ['a'], which failed" in summary["records"]["b"]["error"]
    assert not (tmp_path / "b").exists()
    # a chain behind a failure fails whole, in whatever order it is listed (not a "cycle")
    chain = [_cost("x", "+after={runs}/y/m"), _cost("y", "+after={runs}/z/m"), _cost("z", "no_such_key=1")]
    summary = run_reproduction(chain, tmp_path / "chain", quick=True, progress=False, jobs=2)
    assert summary["failed"] == ["x", "y", "z"]
    assert "needs ['y']" in summary["records"]["x"]["error"]
    # a finished run is kept when a rerun of what it needs fails (force=[a] with a now broken)
    first = run_reproduction([_cost("a"), _cost("b", "+after={runs}/a/m")], tmp_path / "keep", quick=True,
                             progress=False, jobs=2)
    assert first["failed"] == []
    broken = [_cost("a", "no_such_key=1"), _cost("b", "+after={runs}/a/m")]
    again = run_reproduction(broken, tmp_path / "keep", quick=True, progress=False, jobs=2, force=["a"])
    assert again["failed"] == ["a"] and again["records"]["b"]["status"] == "skipped"
    loop = [_cost("x", "+after={runs}/y/m"), _cost("y", "+after={runs}/x/m")]
    with pytest.raises(ValueError, match=r"\['x', 'y'\] need each other's runs"):
        run_reproduction(loop, tmp_path / "loop", quick=True, progress=False, jobs=2)
    assert not (tmp_path / "loop" / "x").exists()
    with pytest.raises(ValueError, match="jobs: expected"):
        run_reproduction(exps, tmp_path / "none", quick=True, progress=False, jobs=0)


def test_a_partial_rerun_keeps_the_published_sections_whose_runs_are_absent(tmp_path):
    # a fresh clone has docs/results.md and the README block but no run folders (outputs/ is not in git)
    cost = Experiment("cost", "Regression cost", "benchmark_regression",
                      quick=["vertices=[100]", "params=[2]", "batch=[1]", "kinds=[vector]", "repeats=1",
                             "warmup=0", "min_time=0"], report="benchmark_regression.md",
                      summary={"cost rows": "summary.goal_by_group.0.B"})
    earlier = Experiment("earlier", "An earlier one", "benchmark_regression", summary={"old value": "x"})
    never = Experiment("never", "Never run", "benchmark_regression", summary={"never value": "y"})
    broken = Experiment("broken", "Broken now", "benchmark_regression", quick=["no_such_key=1"],
                        summary={"broken value": "z"})
    docs, readme = tmp_path / "docs", tmp_path / "README.md"
    docs.mkdir()
    (docs / "results.md").write_text(
        "# Results\n\n| experiment | status | minutes |\n|---|---|---|\n"
        "| [Regression cost](#regression-cost) | ok | 1.0 |\n"
        "| [An earlier one](#an-earlier-one) | ok | 12.5 |\n"
        "| [Never run](#never-run) | not run | 0.0 |\n| [Broken now](#broken-now) | ok | 3.0 |\n\n"
        "## Regression cost\n\nstale cost section\n\n"
        "## An earlier one\n\nCommand: `python scripts/x.py`\n\nMade: commit abc.\n\n"
        "### its table\n| 42 |\n\n## a report's own heading, not a section\n\n"
        "## Never run\n\n**Not available**: not run (no metrics).\n\n"
        "## Broken now\n\nMade: commit old.\n\n| 7 |\n")
    readme.write_text(f"intro\n{README_BEGIN}\n| result | value | experiment |\n|---|---|---|\n"
                      "| cost rows | 99 | [Regression cost](docs/results.md#regression-cost) |\n"
                      "| old value | 0.5 | [An earlier one](docs/results.md#an-earlier-one) |\n"
                      "| never value | not run | [Never run](docs/results.md#never-run) |\n"
                      f"| broken value | 7 | [Broken now](docs/results.md#broken-now) |\n{README_END}\n")
    summary = run_reproduction([cost, earlier, never, broken], tmp_path / "runs", quick=True, docs_dir=docs,
                               readme=readme, only=["cost", "broken"], progress=False)
    assert summary["failed"] == ["broken"] and summary["records"]["cost"]["status"] == "ok"
    text = (docs / "results.md").read_text()
    # the rerun replaces its own section, keeps the earlier one verbatim, and still says what never ran
    assert "stale cost section" not in text and "| kind | V | P | B |" in text
    kept = ("## An earlier one\n\nCommand: `python scripts/x.py`\n\nMade: commit abc.\n\n"
            "### its table\n| 42 |\n\n## a report's own heading, not a section\n")
    assert kept in text
    # an experiment that failed now loses its published section and README row: they would not be its own
    assert "## Broken now" in text and "**Not available**: failed" in text and "| 7 |" not in text
    assert "| [An earlier one](#an-earlier-one) | ok (published; run folder absent) | 12.5 |" in text
    assert "## Never run" in text and "**Not available**: not run" in text
    rows = readme.read_text()
    assert "| old value | 0.5 |" in rows and "| never value | not run |" in rows
    assert "| broken value | not run |" in rows
    assert "| cost rows | 1 |" in rows and "| cost rows | 99 |" not in rows


def test_readme_block_is_rewritten_between_the_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{README_BEGIN}\nold numbers\n{README_END}\nafter\n")
    exp = Experiment("train", "Main job", "train", summary={"side error": "a.b"})
    table = summary_markdown([exp], {"train": {"flat": {"a.b": 0.123456}}})
    assert update_readme(readme, table)
    text = readme.read_text()
    assert ("old numbers" not in text
            and "| side error | 0.1235 | [Main job](docs/results.md#main-job) |" in text)
    assert text.startswith("intro\n") and text.endswith(f"{README_END}\nafter\n")
    plain = tmp_path / "plain.md"
    plain.write_text("no markers\n")
    assert not update_readme(plain, table) and plain.read_text() == "no markers\n"
