"""Regenerate every published result: run each experiment, then write ``docs/results.md``, ``docs/figures/``
and the README's results summary from the runs' own outputs.

``python scripts/reproduce.py`` runs the experiments listed in ``configs/reproduce.yaml`` one after the other
(``jobs=2``: two at a time, each after the runs it reads), each as its own script invocation
(``python scripts/<script>.py <overrides> hydra.run.dir=<run>/<name>``), so
every run has its Hydra config, log and ``metrics.json`` as if typed by hand. Then, for every experiment,
``docs/results.md`` gets a section with the exact command, the run's machine line and the experiment's own
markdown report (which the experiment code writes from its metrics); its figures are copied to
``docs/figures/<name>_<file>``; and the README block between ``<!-- results:begin -->`` and
``<!-- results:end -->`` is rewritten from the listed metrics. Nothing in these places is typed by hand.

A rerun skips experiments whose run finished (``metrics.json`` present and ``job_status.json`` completed),
so a crashed reproduction resumes. Run folders are not in git: on a fresh clone, ``only=[name]`` reruns one
experiment and every other section of ``docs/results.md`` (and its README rows) is kept as published, with
its own "Made:" line, instead of being replaced by "not run". ``quick=true`` (or ``--quick``) runs every
experiment with tiny settings and writes the documents into the run dir instead of ``docs/`` (CI runs it so
the pipeline cannot rot).
"""

from __future__ import annotations

import importlib.metadata as md
import json
import logging
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from ..checks import check_number
from ..timing import machine_info
from .collect import METRICS_FILES, STATUS_FILE, flatten_metrics

log = logging.getLogger(__name__)

__all__ = [
    "README_BEGIN",
    "README_END",
    "Experiment",
    "environment",
    "experiment_command",
    "experiment_needs",
    "kept_experiments",
    "provenance",
    "published_rows",
    "published_sections",
    "read_run",
    "results_markdown",
    "run_experiment",
    "run_reproduction",
    "shown_command",
    "summary_markdown",
    "update_readme",
]

README_BEGIN = "<!-- results:begin -->"
README_END = "<!-- results:end -->"
REPO = Path(__file__).resolve().parents[2]
#: written into a run folder when the run finished: command, commit, date, seconds, load
PROVENANCE_FILE = "reproduce.json"


@dataclass
class Experiment:
    """One published experiment (an entry of ``configs/reproduce.yaml``).

    Attributes:
        name: its key; also the run folder's and the figures' prefix.
        title: the section heading in ``docs/results.md``.
        script: ``scripts/<script>.py``.
        overrides: the command line of the published run.
        quick: extra overrides for ``quick=true`` (tiny sizes), appended after ``overrides``.
        report: the markdown file the experiment writes into its run dir (included in the section), or
            ``None`` (figures only).
        figures: files of the run dir copied to ``docs/figures/<name>_<file>``.
        summary: README rows: ``{label: dotted metrics key}`` (see :func:`~.collect.flatten_metrics`).
        about: a sentence on what the experiment measures and how (shown above the report).
    """

    name: str
    title: str
    script: str
    overrides: Sequence[str] = ()
    quick: Sequence[str] = ()
    report: str | None = "report.md"
    figures: Sequence[str] = ()
    summary: Mapping[str, str] = field(default_factory=dict)
    about: str = ""


def _override_key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def experiment_command(exp: Experiment, quick: bool = False) -> list[str]:
    """The command line (without the run dir) of an experiment. In quick mode, an override whose key the
    quick overrides also set is replaced by them (Hydra refuses a group chosen twice, e.g. ``experiment=``).

    Example:
        >>> exp = Experiment("r", "R", "reconstruction", overrides=["experiment=benchmark_ict", "a=1"],
        ...                  quick=["experiment=benchmark_tiny"])
        >>> experiment_command(exp, quick=True)[2:]
        ['a=1', 'experiment=benchmark_tiny']
    """
    quick_over = list(exp.quick) if quick else []
    replaced = {_override_key(o) for o in quick_over}
    kept = [o for o in exp.overrides if _override_key(o) not in replaced]
    return ["python", f"scripts/{exp.script}.py", *kept, *quick_over]


def experiment_needs(exp: Experiment, names: Sequence[str], quick: bool = False) -> list[str]:
    """The experiments among ``names`` whose run folder the command of ``exp`` reads (``{runs}/<name>``), so
    that :func:`run_reproduction` starts it only after they finished.

    Example:
        >>> exp = Experiment("t", "T", "transfer_limit", overrides=["momo_prt.checkpoint={runs}/train/m"],
        ...                  quick=["momo_prt.checkpoint=null"])
        >>> experiment_needs(exp, ["train", "t"]), experiment_needs(exp, ["train", "t"], quick=True)
        (['train'], [])
    """
    used = set(re.findall(r"\{runs\}/([^/\s'\",\]]+)", " ".join(experiment_command(exp, quick))))
    return [n for n in names if n in used and n != exp.name]


def _metrics_file(run_dir: Path, script: str) -> Path | None:
    for name in METRICS_FILES:
        f = run_dir / name.format(job=script)
        if f.is_file():
            return f
    return None


def _finished(run_dir: Path, script: str) -> bool:
    status = run_dir / STATUS_FILE
    if _metrics_file(run_dir, script) is None or not status.is_file():
        return False
    try:
        return json.loads(status.read_text()).get("status") == "completed"
    except ValueError:
        return False


def shown_command(exp: Experiment, run_root: Path, quick: bool = False) -> str:
    """The command as the documents show it: ``{runs}`` replaced by the runs folder, relative to the
    repository when it lies inside it.

    Example:
        >>> exp = Experiment("t", "T", "transfer_limit", overrides=["momo_prt.checkpoint={runs}/train/m"])
        >>> shown_command(exp, REPO / "outputs" / "reproduce" / "full")
        'python scripts/transfer_limit.py momo_prt.checkpoint=outputs/reproduce/full/train/m'
    """
    try:
        runs = str(Path(run_root).resolve().relative_to(REPO))
    except ValueError:
        runs = str(run_root)
    return " ".join(shlex.quote(c.replace("{runs}", runs)) for c in experiment_command(exp, quick))


def run_experiment(exp: Experiment, run_dir: Path, quick: bool = False, timeout_s: float | None = None,
                   env: Mapping[str, str] | None = None) -> dict:
    """Run one experiment as a subprocess into ``run_dir`` (skipped when it already finished there).

    A finished run gets ``reproduce.json`` beside its metrics: command, commit, start date, minutes and the
    load average before and after, so that its section says which code made it and when.

    Returns ``{"name", "status" (ok | skipped | failed), "seconds", "command", "error"}`` (a skipped run
    also carries its earlier ``provenance``).
    """
    cmd = [c.replace("{runs}", str(run_dir.parent)) for c in experiment_command(exp, quick)]
    record = {"name": exp.name, "command": shown_command(exp, run_dir.parent, quick), "run_dir": str(run_dir)}
    if _finished(run_dir, exp.script):
        prov = provenance(run_dir)
        return {**record, "status": "skipped", "seconds": prov.get("seconds", 0.0), "error": "",
                "provenance": prov}
    run_dir.mkdir(parents=True, exist_ok=True)
    full = [sys.executable, str(REPO / "scripts" / f"{exp.script}.py"), *cmd[2:], f"hydra.run.dir={run_dir}"]
    started = {"commit": environment_commit(), "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
               "started_unix": time.time(), "loadavg_start": os.getloadavg()[0]}
    t0 = time.perf_counter()
    with open(run_dir / "reproduce.log", "w") as logfile:
        try:
            proc = subprocess.run(full, cwd=REPO, stdout=logfile, stderr=subprocess.STDOUT, timeout=timeout_s,
                                  env={**os.environ, **(env or {})}, check=False)
            code, error = proc.returncode, ""
        except subprocess.TimeoutExpired:
            code, error = -1, f"timed out after {timeout_s} s"
    seconds = time.perf_counter() - t0
    if code != 0 and not error:
        tail = (run_dir / "reproduce.log").read_text(errors="replace").strip().splitlines()[-3:]
        error = f"exit status {code}: " + " | ".join(tail)
    ok = code == 0 and _metrics_file(run_dir, exp.script) is not None
    if code == 0 and not ok:
        error = "finished without writing its metrics"
    if ok:
        prov = {"command": record["command"], **started, "seconds": seconds,
                "loadavg_end": os.getloadavg()[0]}
        (run_dir / PROVENANCE_FILE).write_text(json.dumps(prov, indent=1))
    return {**record, "status": "ok" if ok else "failed", "seconds": seconds, "error": error,
            "provenance": provenance(run_dir) if ok else {}}


def provenance(run_dir: Path) -> dict:
    """Where a finished run came from: its ``reproduce.json`` (command, commit, date, seconds, load), or
    for a run made before that file existed, the end date and seconds of its ``job_status.json``."""
    for name, keys in ((PROVENANCE_FILE, None), (STATUS_FILE, ("ended", "seconds"))):
        try:
            data = json.loads((run_dir / name).read_text())
        except (OSError, ValueError):
            continue
        return data if keys is None else {k: data[k] for k in keys if k in data}
    return {}


def read_run(run_dir: Path, script: str) -> dict:
    """The run's metrics, nested and flattened; ``{}`` when it has none."""
    metrics_file = _metrics_file(run_dir, script)
    if metrics_file is None:
        return {}
    metrics = json.loads(metrics_file.read_text())
    return {"metrics": metrics, "flat": flatten_metrics(metrics, max_list=64)}


def environment() -> dict:
    """Machine, versions, threads, load, commit and date of a reproduction (the header of the results)."""
    versions = {}
    for pkg in ("torch", "numpy", "embreex", "kornia", "mitsuba", "drjit", "hydra-core", "trimesh",
                "OpenImageIO"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = "absent"
    return {"machine": machine_info(), "versions": versions, "commit": environment_commit(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


#: what "+dirty" looks at: the code and configs, not the documents a reproduction itself rewrites
CODE_PATHS = ("momoprt_torch", "scripts", "configs", "pyproject.toml")


def environment_commit() -> str:
    """``git rev-parse HEAD`` of the repository, with ``+dirty`` when tracked code or configs
    (:data:`CODE_PATHS`) have changed."""
    dirty = bool(_git("status", "--porcelain", "--untracked-files=no", "--", *CODE_PATHS))
    return _git("rev-parse", "HEAD") + ("+dirty" if dirty else "")


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True,
                              check=False).stdout.strip()
    except OSError:
        return "unknown"


def _format(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, (int, float)):
        return f"{value:.4g}"
    return str(value)


def _made(prov: Mapping[str, Any]) -> str:
    """One line on where a run came from (see :func:`provenance`)."""
    parts = []
    if prov.get("commit"):
        commit = prov["commit"]
        parts.append(f"commit {commit[:12]}" + ("+dirty" if commit.endswith("+dirty") else ""))
    if prov.get("started") or prov.get("ended"):
        parts.append(f"started {prov['started']}" if prov.get("started") else f"ended {prov['ended']}")
    if isinstance(prov.get("seconds"), (int, float)):
        parts.append(f"{prov['seconds'] / 60:.1f} min")
    if "loadavg_end" in prov:
        parts.append(f"load average {prov['loadavg_start']:.2f} at the start, "
                     f"{prov['loadavg_end']:.2f} at the end")
    return "Made: " + ", ".join(parts) + "."


_IMAGE = re.compile(r"!\[([^\]]*)\]\(([^)\s]+)\)")


def _section(exp: Experiment, run: dict, record: dict, run_dir: Path, figure_prefix: str) -> list[str]:
    lines = [f"## {exp.title}", "", f"Command: `{record['command']}`", ""]
    if run and record.get("provenance"):
        lines += [_made(record["provenance"]), ""]
    if exp.about:
        lines += [exp.about, ""]
    if not run:
        return [*lines, f"**Not available**: {record.get('status')} ({record.get('error') or 'no metrics'}).",
                ""]
    machine = run["metrics"].get("machine") if isinstance(run["metrics"], Mapping) else None
    if isinstance(machine, Mapping):
        lines += ["Run on: " + ", ".join(f"{k} {_format(v)}" for k, v in machine.items()), ""]
    report = run_dir / exp.report if exp.report else None
    if report is not None and report.is_file():
        text = report.read_text()
        # the report's own title is replaced by the section heading; its images point at docs/figures
        text = re.sub(r"\A#[^\n]*\n", "", text).strip()
        text = re.sub(r"^(#+)", r"#\1", text, flags=re.MULTILINE)
        text = _IMAGE.sub(
            lambda m: f"![{m.group(1)}]({figure_prefix}{exp.name}_{Path(m.group(2)).name})", text
        )
        lines += [text, ""]
    for fig in exp.figures:
        if fig not in (report.read_text() if report is not None and report.is_file() else ""):
            lines += [f"![{exp.title}]({figure_prefix}{exp.name}_{Path(fig).name})", ""]
    return lines


def summary_markdown(experiments: Sequence[Experiment], runs: Mapping[str, dict],
                     published: Mapping[tuple[str, str], str] | None = None, kept: Sequence[str] = ()) -> str:
    """The README's results table: one row per listed metric, with the experiment it comes from.

    ``published`` (``{(experiment title, label): value}``, see :func:`published_rows`) supplies the rows of
    the experiments in ``kept``: those without a run here whose published section is kept (a fresh clone),
    so that a partial rerun keeps them."""
    rows = ["| result | value | experiment |", "|---|---|---|"]
    for exp in experiments:
        flat = runs.get(exp.name, {}).get("flat", {})
        for label, key in exp.summary.items():
            value = _format(flat[key]) if key in flat else "not run"
            if exp.name in kept and published:
                value = published.get((exp.title, label), "not run")
            rows.append(f"| {label} | {value} | "
                        f"[{exp.title}](docs/results.md#{_anchor(exp.title)}) |")
    return "\n".join(rows)


def published_rows(readme_text: str) -> dict[tuple[str, str], str]:
    """``{(experiment title, label): value}`` of the README's results block (what :func:`summary_markdown`
    wrote last).

    Example:
        >>> published_rows(f"{README_BEGIN}\\n| result | value | experiment |\\n|---|---|---|\\n"
        ...                f"| side error | 0.12 | [Fig. 3 (ICT)](docs/results.md#fig-3) |\\n{README_END}")
        {('Fig. 3 (ICT)', 'side error'): '0.12'}
    """
    if README_BEGIN not in readme_text or README_END not in readme_text:
        return {}
    block = readme_text.split(README_BEGIN, 1)[1].split(README_END, 1)[0]
    rows = {}
    for line in block.splitlines()[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        title = re.match(r"\[(.*)\]\(docs/results\.md#[^)]*\)$", cells[-1]) if len(cells) == 3 else None
        if title:
            rows[(title.group(1), cells[0])] = cells[1]
    return rows


def published_sections(results_text: str, titles: Sequence[str] | None = None) -> dict[str, dict]:
    """The sections of an earlier ``docs/results.md`` that hold results: ``{title: {"lines", "minutes"}}``
    (sections marked "Not available" are left out). With ``titles``, only ``## <title>`` lines of those
    titles start a section (a report's own ``## `` line stays inside its section).

    Example:
        >>> text = ("# Results\\n\\n| experiment | status | minutes |\\n|---|---|---|\\n"
        ...         "| [A](#a) | ok | 2.5 |\\n| [B](#b) | not run | 0.0 |\\n\\n## A\\n\\nCommand: `x`\\n\\n"
        ...         "### table\\n1\\n\\n## B\\n\\n**Not available**: not run (no metrics).\\n")
        >>> sections = published_sections(text)
        >>> list(sections), sections["A"]["lines"][-2:], sections["A"]["minutes"]
        (['A'], ['### table', '1'], 2.5)
    """
    minutes = {}
    for m in re.finditer(r"^\| \[(.+?)\]\(#[^)]*\) \| ([^|]+) \| ([0-9.]+) \|$", results_text, re.MULTILINE):
        minutes[m.group(1)] = float(m.group(3))
    chunks: list[list[str]] = []
    for line in results_text.split("\n"):
        if line.startswith("## ") and (titles is None or line[3:].strip() in titles):
            chunks.append([line])
        elif chunks:
            chunks[-1].append(line)
    sections = {}
    for lines in chunks:
        while lines and not lines[-1].strip():
            lines.pop()
        title = lines[0][3:].strip()
        if not any("**Not available**" in line for line in lines):
            sections[title] = {"lines": lines, "minutes": minutes.get(title, 0.0)}
    return sections


def _relative(path: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def _anchor(title: str) -> str:
    return re.sub(r"[^a-z0-9 -]", "", title.lower()).replace(" ", "-")


def kept_experiments(experiments: Sequence[Experiment], runs: Mapping[str, dict], records: Mapping[str, dict],
                     published: Mapping[str, dict]) -> set[str]:
    """Names whose published section (and README rows) a rewrite keeps: no run here, a published section,
    and not failed in this reproduction."""
    return {e.name for e in experiments if not runs.get(e.name) and e.title in published
            and records.get(e.name, {}).get("status") != "failed"}


def results_markdown(experiments: Sequence[Experiment], runs: Mapping[str, dict], records: Mapping[str, dict],
                     run_root: Path, env: dict, quick: bool, figure_prefix: str = "figures/",
                     published: Mapping[str, dict] | None = None) -> str:
    """``docs/results.md``: the environment, then one section per experiment. An experiment without a run
    here keeps its section from ``published`` (see :func:`published_sections`) when there is one."""
    published = published or {}
    m = env["machine"]
    head = [
        "# Results", "",
        "Written by `python scripts/reproduce.py`" + (" (quick: tiny settings, not the published numbers)"
                                                      if quick else "") + "; do not edit by hand.", "",
        f"- commit {env['commit']}, {env['date']}",
        (f"- machine: {m.get('cpu_count')} CPUs ({m.get('processor')}), {m.get('platform')}; torch threads "
        f"{m.get('torch_threads')}; load average at the start {_format(m.get('loadavg_1m'))} (1 min)"),
        "- versions: " + ", ".join(f"{k} {v}" for k, v in env["versions"].items()),
        (f"- runs: `{_relative(run_root)}`; each section says which commit made its run, when, and how long "
        "it took"),
        "",
        "| experiment | status | minutes |", "|---|---|---|",
    ]
    kept = kept_experiments(experiments, runs, records, published)
    for exp in experiments:
        rec = records.get(exp.name, {})
        status = {"skipped": "ok (earlier run)"}.get(rec.get("status"), rec.get("status", "not run"))
        minutes = rec.get("seconds", 0.0) / 60
        if exp.name in kept:
            status, minutes = "ok (published; run folder absent)", published[exp.title]["minutes"]
        head.append(f"| [{exp.title}](#{_anchor(exp.title)}) | {status} | {minutes:.1f} |")
    body: list[str] = [""]
    for exp in experiments:
        if exp.name in kept:
            body += [*published[exp.title]["lines"], ""]
            continue
        body += _section(exp, runs.get(exp.name, {}), records.get(exp.name, {"command": shown_command(
            exp, run_root, quick)}), run_root / exp.name, figure_prefix)
    return "\n".join(head + body) + "\n"


def update_readme(readme: Path, table: str) -> bool:
    """Replace the block between the results markers of ``readme``; returns whether it was found."""
    text = readme.read_text()
    if README_BEGIN not in text or README_END not in text:
        return False
    start, end = text.index(README_BEGIN) + len(README_BEGIN), text.index(README_END)
    readme.write_text(text[:start] + "\n" + table + "\n" + text[end:])
    return True


def _copy_figures(exp: Experiment, run_dir: Path, figures_dir: Path) -> list[str]:
    copied = []
    report = run_dir / exp.report if exp.report else None
    linked = ([Path(m.group(2)).name for m in _IMAGE.finditer(report.read_text())]
              if report is not None and report.is_file() else [])
    for name in dict.fromkeys([*exp.figures, *linked]):
        src = run_dir / name
        if src.is_file():
            figures_dir.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, figures_dir / f"{exp.name}_{Path(name).name}")
            copied.append(str(figures_dir / f"{exp.name}_{Path(name).name}"))
    return copied


def _run_one(exp: Experiment, run_root: Path, quick: bool, timeout_s: float | None) -> dict:
    log.info("%s: %s", exp.name, " ".join(experiment_command(exp, quick)))
    try:
        record = run_experiment(exp, run_root / exp.name, quick, timeout_s)
    except Exception as err:  # noqa: BLE001 - one experiment's crash must not lose the others' records
        record = _not_run(exp, run_root, quick, f"{type(err).__name__}: {err}")
    log.info("%s: %s in %.1f min %s", exp.name, record["status"], record["seconds"] / 60, record["error"])
    return record


def _not_run(exp: Experiment, run_root: Path, quick: bool, error: str) -> dict:
    return {"name": exp.name, "status": "failed", "seconds": 0.0,
            "command": shown_command(exp, run_root, quick), "run_dir": str(run_root / exp.name),
            "error": error, "provenance": {}}


def _check_acyclic(needs: Mapping[str, Sequence[str]]) -> None:
    """Refuse needs that form a cycle before anything runs (they could never start)."""
    done: set[str] = set()
    left = dict(needs)
    while left:
        ready = [n for n, ns in left.items() if all(m in done for m in ns)]
        if not ready:
            raise ValueError(f"experiments: {sorted(left)} need each other's runs")
        done.update(ready)
        for n in ready:
            del left[n]


def _run_all(todo: Sequence[Experiment], run_root: Path, quick: bool, timeout_s: float | None,
             progress: bool, jobs: int) -> dict[str, dict]:
    """Run ``todo`` with up to ``jobs`` at once, in list order, each after the experiments it needs; one
    whose need failed fails without running (unless its own run already finished: it is kept)."""
    names = [e.name for e in todo]
    needs = {e.name: experiment_needs(e, names, quick) for e in todo}
    _check_acyclic(needs)
    waiting, running, records = list(todo), {}, {}
    with ThreadPoolExecutor(max_workers=jobs) as pool, tqdm(total=len(todo), desc="reproduce",
                                                            disable=not progress) as bar:
        while waiting or running:
            started = True
            while started and len(running) < jobs:  # rescan: a need failed here can release others
                started = False
                for exp in list(waiting):
                    if len(running) >= jobs:
                        break
                    if any(n not in records for n in needs[exp.name]):
                        continue
                    waiting.remove(exp)
                    started = True
                    failed = [n for n in needs[exp.name] if records[n]["status"] == "failed"]
                    if failed and not _finished(run_root / exp.name, exp.script):
                        records[exp.name] = _not_run(exp, run_root, quick,
                                                     f"not run: it needs {failed}, which failed")
                        bar.update()
                        continue
                    running[pool.submit(_run_one, exp, run_root, quick, timeout_s)] = exp.name
            if not running:
                continue
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                records[running.pop(future)] = future.result()
                bar.update()
    return {n: records[n] for n in names}


def run_reproduction(experiments: Sequence[Experiment], run_root: str | Path, *, quick: bool = False,
                     docs_dir: str | Path | None = None, readme: str | Path | None = None,
                     only: Sequence[str] | None = None, force: Sequence[str] = (),
                     timeout_s: float | None = None, progress: bool = True, jobs: int = 1) -> dict:
    """Run the experiments (all, or ``only`` these names) and write the documents.

    Args:
        experiments: what to run, in order.
        run_root: one run folder per experiment below it (reused by a rerun: finished runs are skipped).
        quick: tiny settings (each experiment's ``quick`` overrides).
        docs_dir: where ``results.md`` and ``figures/`` go (default: ``run_root/docs``).
        readme: a README whose results block is rewritten (``None``: none).
        only: names to run (the others still get their sections from earlier runs in ``run_root``, or,
            without a run there, keep their sections of the existing ``results.md`` and README rows).
        force: names to run again even when their run finished.
        timeout_s: per experiment.
        jobs: experiments run at once (each is its own process; one that reads another's run folder,
            :func:`experiment_needs`, waits for it). Timed experiments measure each other's load: more than
            one job suits the quick mode, not published timings.

    Returns:
        ``{"records", "failed", "results", "figures", "readme_updated", "environment"}``.
    """
    run_root = Path(run_root)
    docs = Path(docs_dir) if docs_dir is not None else run_root / "docs"
    names = [e.name for e in experiments]
    unknown = sorted((set(only or ()) | set(force)) - set(names))
    if unknown:
        raise ValueError(f"only: unknown experiments {unknown}; expected names from {names}")
    env = environment()
    records: dict[str, dict] = {}
    todo = [e for e in experiments if not only or e.name in only]
    for exp in todo:
        if exp.name in force and (run_root / exp.name / STATUS_FILE).is_file():
            (run_root / exp.name / STATUS_FILE).unlink()  # not finished any more: it runs again
    records.update(_run_all(todo, run_root, quick, timeout_s, progress, check_number(
        jobs, "jobs", minimum=1, integer=True)))
    for exp in experiments:
        if exp.name not in records:
            done = _finished(run_root / exp.name, exp.script)
            prov = provenance(run_root / exp.name) if done else {}
            records[exp.name] = {"name": exp.name, "status": "ok (earlier run)" if done else "not run",
                                 "seconds": prov.get("seconds", 0.0), "error": "", "provenance": prov,
                                 "command": shown_command(exp, run_root, quick)}
    runs = {e.name: read_run(run_root / e.name, e.script) for e in experiments}
    figures = [f for e in experiments for f in _copy_figures(e, run_root / e.name, docs / "figures")]
    docs.mkdir(parents=True, exist_ok=True)
    results = docs / "results.md"
    titles = [e.title for e in experiments]
    earlier = published_sections(results.read_text(), titles) if results.is_file() else {}
    results.write_text(results_markdown(experiments, runs, records, run_root, env, quick, published=earlier))
    kept = kept_experiments(experiments, runs, records, earlier)
    earlier_rows = published_rows(Path(readme).read_text()) if readme and Path(readme).is_file() else {}
    updated = (update_readme(Path(readme), summary_markdown(experiments, runs, earlier_rows, kept))
               if readme else False)
    failed = [n for n, r in records.items() if r["status"] == "failed"]
    summary = {"records": records, "failed": failed, "results": str(results), "figures": figures,
               "readme_updated": updated, "environment": env}
    (run_root / "metrics.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary
