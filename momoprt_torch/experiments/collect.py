"""Gather the runs of Hydra sweeps (or single runs, or a whole ``outputs/`` tree) into one table.

Every script writes ``metrics.json`` into its Hydra run dir, next to ``.hydra/overrides.yaml`` (what was
set on the command line or swept) and ``.hydra/hydra.yaml`` (job name, job number, config choices). A
multirun's root also holds ``multirun.yaml``: from its sweeper params and task overrides the collector
expands the cartesian product Hydra's basic sweeper launched, so jobs that never started (or whose
folder was lost) are reported as ``missing``.

Statuses (:data:`STATUSES`):

* ``ok``: ``metrics.json`` (or ``bake_metrics.json``, ``<job>.json``) read;
* ``corrupt``: the metrics file exists but is not valid JSON;
* ``failed``: no metrics, and ``job_status.json`` (written by :class:`JobStatusCallback`), the job's
  ``<job>.log`` or submitit's ``.submitit/*/..._log.err`` shows an error; the reason is the error message;
* ``running``: no metrics and no error seen yet (still running, or killed without a trace);
* ``no_metrics``: the job finished (``job_status.json``) but wrote no metrics file;
* ``missing``: expected from ``multirun.yaml`` but no job folder.

.. code-block:: python

    from momoprt_torch.experiments.collect import collect_runs, write_collection

    runs = collect_runs("outputs/multirun/train/2026-01-01_12-00-00")
    print(runs.summary())                           # "4 runs: 3 ok, 1 failed ..."
    write_collection(runs, "report", x="dataset.n", y=["error_within_2sigma.*"])

Metrics are flattened to dotted keys (``error_within_2sigma.momo_prt/side``); short lists get an index per
element (``distance.0``), long numeric lists their ``len``/``mean``/``min``/``max``; text stays text.
"""

from __future__ import annotations

import csv
import fnmatch
import json
import logging
import math
import os
import re
import socket
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.utils import JobStatus
from omegaconf import OmegaConf

log = logging.getLogger(__name__)

__all__ = [
    "STATUSES",
    "CollectedRuns",
    "JobStatusCallback",
    "Run",
    "Sweep",
    "collect_runs",
    "expected_sweep_jobs",
    "flatten_metrics",
    "select_metrics",
    "write_collection",
]

STATUSES = ("ok", "corrupt", "failed", "running", "no_metrics", "missing")
# Metrics file names tried in order; "{job}" is the Hydra job name (benchmark_render.json, ...).
METRICS_FILES = ("metrics.json", "bake_metrics.json", "{job}.json")
STATUS_FILE = "job_status.json"
# Metric columns shown by default: errors, RMS values and losses, shallowest keys first.
DEFAULT_METRIC_PATTERNS = ("*error*", "*rms*", "*loss*")
_ERROR_LINE = re.compile(r"Traceback \(most recent call "
                         r"last\)|\]\[ERROR\]|^\s*[\w.]*(Error|Exception)\b[:\s]|"
                         r"\b(TIMEOUT|CANCELLED|OUT_OF_MEMORY|oom-kill)\b", re.MULTILINE)


# ------------------------------------------------------------------------------------------------ records
@dataclass
class Run:
    """One job of a sweep or one single run."""

    status: str
    dir: Path | None
    sweep: Path | None = None
    num: int | None = None
    name: str | None = None
    experiment: str | None = None
    overrides: list[str] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    reason: str = ""
    log: Path | None = None

    @property
    def params(self) -> dict[str, str]:
        """Override key -> value text (``+``/``++``/``~`` prefixes dropped, Hydra's escapes removed)."""
        return {k: _unescape(v) for k, v in map(_split_override, self.overrides)}

    @property
    def label(self) -> str:
        if self.num is not None:
            return str(self.num)
        return self.dir.name if self.dir is not None else "?"


@dataclass
class Sweep:
    """A multirun root (the folder with ``multirun.yaml``)."""

    root: Path
    name: str | None = None
    expected: list[list[str]] | None = None   # the override list of every job, in job-number order
    swept: list[str] = field(default_factory=list)
    common: list[str] = field(default_factory=list)
    note: str = ""

    @property
    def expected_count(self) -> int | None:
        return None if self.expected is None else len(self.expected)


@dataclass
class CollectedRuns:
    """Everything :func:`collect_runs` found: runs (all statuses), sweeps and problems met on the way."""

    runs: list[Run]
    sweeps: list[Sweep]
    problems: list[str] = field(default_factory=list)

    def with_status(self, *statuses: str) -> list[Run]:
        return [r for r in self.runs if r.status in statuses]

    @property
    def ok(self) -> list[Run]:
        return self.with_status("ok")

    @property
    def incomplete(self) -> list[Run]:
        """Every run that is not ``ok`` (failed, corrupt, running, no_metrics, missing)."""
        return [r for r in self.runs if r.status != "ok"]

    def counts(self) -> dict[str, int]:
        return {s: n for s in STATUSES if (n := sum(r.status == s for r in self.runs))}

    @property
    def parameters(self) -> list[str]:
        """Swept parameters: those of the sweeps' definitions, plus any override that differs between runs."""
        keys: list[str] = []
        for s in self.sweeps:
            keys += [k for k in s.swept if k not in keys]
        values: dict[str, set] = {}
        present: dict[str, int] = {}
        for r in self.runs:
            for k, v in r.params.items():
                values.setdefault(k, set()).add(v)
                present[k] = present.get(k, 0) + 1
        keys += [k for k in values if k not in keys and (len(values[k]) > 1 or present[k] < len(self.runs))]
        return keys

    @property
    def metric_keys(self) -> list[str]:
        """Every flattened metric key, in order of first appearance."""
        seen: dict[str, None] = {}
        for r in self.runs:
            seen.update(dict.fromkeys(r.metrics))
        return list(seen)

    def rows(self, metrics: Sequence[str] | None = None) -> list[dict[str, Any]]:
        """One dict per run: status, reason, sweep, job, name, experiment, dir, overrides, parameters,
        metrics."""
        params = self.parameters
        keys = self.metric_keys if metrics is None else list(metrics)
        out = []
        for r in self.runs:
            row: dict[str, Any] = {
                "status": r.status, "reason": r.reason, "sweep": "" if r.sweep is None else str(r.sweep),
                "job": r.label, "name": r.name or "", "experiment": r.experiment or "",
                "dir": "" if r.dir is None else str(r.dir), "overrides": " ".join(r.overrides)}
            p = r.params
            row.update({k: p.get(k, "") for k in params})
            for k in keys:
                row[k if k not in row else f"metrics.{k}"] = r.metrics.get(k)
            out.append(row)
        return out

    def summary(self) -> str:
        counts = self.counts()
        text = f"{len(self.runs)} runs: " + ", ".join(f"{n} {s}" for s, n in counts.items()) if self.runs \
            else "no runs found"
        for s in self.sweeps:
            found = sum(r.sweep == s.root and r.status != "missing" for r in self.runs)
            if s.expected is None:
                text += f"; {s.root}: {found} jobs (expected count unknown)"
                continue
            present = s.expected_count - sum(r.sweep == s.root and r.status == "missing" for r in self.runs)
            text += f"; {s.root}: {present}/{s.expected_count} expected jobs present"
            if found > present:
                text += f" (+{found - present} not in the sweep definition)"
        return text

    def missing_report(self) -> list[str]:
        """One line per run that is not ``ok``."""
        lines, params = [], self.parameters
        for r in self.incomplete:
            where = f"{r.sweep.name}/{r.label}" if r.sweep is not None else str(r.dir)
            swept = _swept_text(r, params)
            lines.append(f"{where} [{r.status}]{' ' + swept if swept else ''}: {r.reason}".rstrip(": "))
        return lines


# ------------------------------------------------------------------------------------------------ parsing
def _flatten_into(out: dict[str, Any], prefix: str, v: Any, sep: str, max_list: int) -> None:
    """Add the flattened keys of ``v`` under ``prefix`` to ``out`` (see :func:`flatten_metrics`)."""
    if isinstance(v, Mapping):
        if not v:
            out[prefix or "value"] = "{}"
        for k, x in v.items():
            _flatten_into(out, f"{prefix}{sep}{k}" if prefix else str(k), x, sep, max_list)
    elif isinstance(v, (list, tuple)):
        key = prefix or "value"
        if not v:
            out[key] = "[]"
        elif len(v) <= max_list:
            for i, x in enumerate(v):
                _flatten_into(out, f"{key}{sep}{i}", x, sep, max_list)
        elif all(_is_number(x) for x in v):
            finite = [float(x) for x in v if math.isfinite(float(x))]
            out[f"{key}{sep}len"] = len(v)
            out[f"{key}{sep}mean"] = math.fsum(finite) / len(finite) if finite else math.nan
            out[f"{key}{sep}min"] = min(finite) if finite else math.nan
            out[f"{key}{sep}max"] = max(finite) if finite else math.nan
        else:
            out[f"{key}{sep}len"] = len(v)
    elif v is None or isinstance(v, (bool, int, float)):
        out[prefix or "value"] = v
    else:
        out[prefix or "value"] = str(v)


def flatten_metrics(obj: Any, *, max_list: int = 16, sep: str = ".") -> dict[str, Any]:
    """Flatten nested metrics to ``{dotted.key: value}``.

    Dicts nest with ``sep``; lists of at most ``max_list`` items get one key per index; longer lists of
    numbers become ``key.len``, ``key.mean``, ``key.min``, ``key.max`` (over finite values), longer lists
    of anything else ``key.len``. Numbers and bools are kept, ``None`` stays ``None``, anything else
    becomes text; a top-level scalar is ``{"value": obj}``.

    Example:
        >>> flatten_metrics({"a": {"b": 1.5, "c": [1, 2]}, "name": "x"})
        {'a.b': 1.5, 'a.c.0': 1, 'a.c.1': 2, 'name': 'x'}
    """
    out: dict[str, Any] = {}
    _flatten_into(out, "", obj, sep, max_list)
    return out


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _split_override(text: str) -> tuple[str, str]:
    key, _, value = str(text).partition("=")
    return key.lstrip("+~"), value


def _unescape(value: str) -> str:
    """Hydra escapes ``\\()[]{}:=,`` inside swept strings (``[shape\\:0]``); show them plainly."""
    return re.sub(r"\\(.)", r"\1", value)


def _swept_text(run: Run, params: Sequence[str]) -> str:
    p = run.params
    return " ".join(f"{k}={p[k]}" for k in params if k in p)


def expected_sweep_jobs(multirun_cfg: Any) -> tuple[list[list[str]] | None, str]:
    """The override list of every job a basic-sweeper multirun launches, from its ``multirun.yaml``.

    Args:
        multirun_cfg: the loaded ``multirun.yaml`` (an OmegaConf config or a plain dict).

    Returns:
        ``(jobs, note)``: ``jobs`` in job-number order (``None`` when they cannot be derived, e.g. another
        sweeper such as Optuna's), and a note saying why not.
    """
    cfg = OmegaConf.create(multirun_cfg) if not OmegaConf.is_config(multirun_cfg) else multirun_cfg
    hydra = OmegaConf.to_container(cfg.get("hydra", {}), resolve=False)
    sweeper = hydra.get("sweeper") or {}
    target = str(sweeper.get("_target_", ""))
    if target and not target.endswith("BasicSweeper"):
        return None, f"sweeper {target} decides its jobs at run time: expected jobs unknown"
    params = sweeper.get("params") or {}
    task = list((hydra.get("overrides") or {}).get("task") or [])
    args = [f"{k}={v}" for k, v in params.items()] + [str(t) for t in task]
    try:
        overrides = OverridesParser.create().parse_overrides(args)
        batches = BasicSweeper.split_arguments(overrides, None)
    except Exception as e:  # noqa: BLE001 - e.g. glob() sweeps need the config loader: report, do not crash
        return None, f"cannot expand the sweep {args}: {type(e).__name__}: {e}"
    return [list(job) for job in batches[0]], ""


def _load_yaml(path: Path, problems: list[str]) -> Any:
    try:
        return OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file is a reported problem, not a crash
        problems.append(f"{path}: unreadable ({type(e).__name__}: {e})")
        return None


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1][:500] if lines else ""


def _error_in(path: Path) -> str | None:
    """The last line of a log that shows an error (traceback, [ERROR] record, FooError:), else None."""
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return None
    if not _ERROR_LINE.search(text):
        return None
    return _last_line(text) or "error"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _submitit_error(sweep: Path | None, num: int | None) -> tuple[str, Path] | None:
    """An error in submitit's logs of array task ``num`` (``.submitit/<array>_<num>/*_log.err|out``)."""
    if sweep is None or num is None:
        return None
    for log_file in sorted((sweep / ".submitit").glob(f"*_{num}/*_log.*")):
        reason = _error_in(log_file)
        if reason:
            return reason, log_file
    return None


def read_run(path: str | Path, *, sweep: Path | None = None, metrics_files: Sequence[str] = METRICS_FILES,
             max_list: int = 16, problems: list[str] | None = None) -> Run:
    """Read one Hydra run dir (the folder holding ``.hydra/``) into a :class:`Run`."""
    path = Path(path)
    problems = [] if problems is None else problems
    hydra_dir = path / ".hydra"
    overrides = _load_yaml(hydra_dir / "overrides.yaml",
                           problems) if (hydra_dir / "overrides.yaml").is_file() else []
    overrides = [str(o) for o in overrides] if isinstance(overrides, list) else []
    hydra_cfg = _load_yaml(hydra_dir / "hydra.yaml",
                           problems) if (hydra_dir / "hydra.yaml").is_file() else None
    h = (hydra_cfg or {}).get("hydra", {}) if isinstance(hydra_cfg, dict) else {}
    job = h.get("job") or {}
    name = job.get("name")
    num = job.get("num")
    num = int(num) if isinstance(num, int) or (isinstance(num, str) and num.isdigit()) else None
    if sweep is None:
        num = None
    experiment = ((h.get("runtime") or {}).get("choices") or {}).get("experiment")
    if experiment in (None, "null"):
        experiment = dict(_split_override(o) for o in overrides).get("experiment")
    if name is None:
        logs = sorted(path.glob("*.log"))
        name = logs[0].stem if logs else None
    log_file = (path / f"{name}.log" if name and (path / f"{name}.log").is_file()
                else next(iter(sorted(path.glob("*.log"))), None))
    run = Run(status="running", dir=path, sweep=sweep, num=num, name=name, experiment=experiment,
              overrides=overrides, log=log_file)

    for pattern in metrics_files:
        if "{job}" in pattern and not name:
            continue
        fname = pattern.replace("{job}", str(name))
        mpath = path / fname
        if mpath.is_file():
            try:
                data = json.loads(mpath.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
                run.status, run.reason = "corrupt", f"{fname} unreadable: {type(e).__name__}: {e}"
                return run
            run.status, run.metrics = "ok", flatten_metrics(data, max_list=max_list)
            return run

    status = None
    if (path / STATUS_FILE).is_file():
        try:
            status = json.loads((path / STATUS_FILE).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
            problems.append(f"{path / STATUS_FILE}: unreadable ({type(e).__name__}: {e})")
    if isinstance(status, dict) and status.get("status") == "failed":
        run.status, run.reason = "failed", str(status.get("error") or "failed")
        return run
    if isinstance(status, dict) and status.get("status") == "completed":
        run.status, run.reason = "no_metrics", f"finished without writing {' / '.join(metrics_files)}"
        return run
    if log_file is not None and (reason := _error_in(log_file)):
        run.status, run.reason = "failed", reason
        return run
    if sub := _submitit_error(sweep, num):
        run.status, run.reason, run.log = "failed", sub[0], sub[1]
        return run
    if isinstance(status,
                  dict) and status.get("host") == socket.gethostname() and isinstance(status.get("pid"),
                                                                                      int) \
            and not _pid_alive(status["pid"]):
        run.status, run.reason = "failed", f"process {status['pid']} ended without finishing (killed?)"
        return run
    last = _last_line(log_file.read_text(errors="replace")) if log_file is not None else ""
    run.reason = f"no {metrics_files[0]} yet" + (f"; last log line: {last}" if last else "")
    if log_file is not None:
        idle_h = (time.time() - log_file.stat().st_mtime) / 3600
        if idle_h >= 1:  # likely killed: Hydra leaves no trace of that without JobStatusCallback
            run.reason += f" (log unchanged for {idle_h:.1f} h)"
    return run


# ------------------------------------------------------------------------------------------------ walking
def _walk(root: Path, exclude: set[Path]) -> tuple[list[Path], list[Path]]:
    """Run dirs (holding ``.hydra/``) and multirun roots (holding ``multirun.yaml``) under ``root``."""
    jobs, sweeps = [], []
    for dirpath, dirnames, filenames in os.walk(root):
        p = Path(dirpath)
        if p.resolve() in exclude:
            dirnames[:] = []
            continue
        if "multirun.yaml" in filenames:
            sweeps.append(p)
        if ".hydra" in dirnames:
            jobs.append(p)
            dirnames[:] = []  # a run dir holds no other runs
            continue
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d != "__pycache__")
    return jobs, sweeps


def collect_runs(root: str | Path | Sequence[str | Path], *, metrics_files: Sequence[str] = METRICS_FILES,
                 max_list: int = 16, job_name: str | None = None,
                 exclude: Sequence[str | Path] = ()) -> CollectedRuns:
    """Gather every run under one or several folders (multirun dirs, run dirs, a whole outputs tree).

    Args:
        root: a folder or a list of folders; each is walked recursively.
        metrics_files: metrics file names, the first present is read (``{job}``: the job name).
        max_list: lists up to this length are flattened per element (see :func:`flatten_metrics`).
        job_name: keep only runs of this Hydra job name (e.g. ``"train"``).
        exclude: folders to skip (e.g. the collector's own run dir).

    Returns:
        A :class:`CollectedRuns`; nothing found is not an error (an empty collection), a root that does
        not exist is.

    Raises:
        FileNotFoundError: a root does not exist.
    """
    roots = [Path(root)] if isinstance(root, (str, os.PathLike)) else [Path(r) for r in root]
    for r in roots:
        if not r.exists():
            raise FileNotFoundError(f"collect_runs: {r} does not exist (expected a multirun dir, a run dir "
                                    "or outputs/)")
    excluded = {Path(e).resolve() for e in exclude}
    problems: list[str] = []
    job_dirs: dict[Path, Path] = {}
    sweep_dirs: dict[Path, Path] = {}
    for r in roots:
        jobs, sweeps = _walk(r, excluded)
        job_dirs.update({j.resolve(): j for j in jobs})
        sweep_dirs.update({s.resolve(): s for s in sweeps})

    sweeps: dict[Path, Sweep] = {}
    for key, path in sorted(sweep_dirs.items()):
        cfg = _load_yaml(path / "multirun.yaml", problems)
        sweep = Sweep(root=path)
        if isinstance(cfg, dict):
            sweep.name = ((cfg.get("hydra") or {}).get("job") or {}).get("name")
            sweep.expected, sweep.note = expected_sweep_jobs(cfg)
        else:
            sweep.note = "multirun.yaml unreadable: expected jobs unknown"
        if sweep.expected:
            values: dict[str, list[str]] = {}
            for job in sweep.expected:
                for o in job:
                    k, v = _split_override(o)
                    if v not in values.setdefault(k, []):
                        values[k].append(v)
            sweep.swept = [k for k, v in values.items() if len(v) > 1]
            sweep.common = [o for o in sweep.expected[0] if _split_override(o)[0] not in sweep.swept]
        sweeps[key] = sweep

    runs: list[Run] = []
    for key, path in sorted(job_dirs.items()):
        owner = next((sweeps[a] for a in key.parents if a in sweeps), None)
        run = read_run(path, sweep=None if owner is None else owner.root, metrics_files=metrics_files,
                       max_list=max_list, problems=problems)
        runs.append(run)

    # jobs a sweep expected but nobody wrote: match found jobs by their overrides, then by job number
    for sweep in sweeps.values():
        if not sweep.expected:
            continue
        mine = [r for r in runs if r.sweep == sweep.root]
        by_overrides = {}
        for r in mine:
            by_overrides.setdefault(tuple(sorted(r.overrides)), []).append(r)
        for num, job in enumerate(sweep.expected):
            found = by_overrides.get(tuple(sorted(job)))
            if found:
                if found[0].num is None:
                    found[0].num = num
                continue
            if any(r.num == num for r in mine):
                continue
            missing = Run(status="missing", dir=None, sweep=sweep.root, num=num, name=sweep.name,
                          overrides=list(job),
                          experiment=dict(_split_override(o) for o in job).get("experiment"))
            sub = _submitit_error(sweep.root, num)
            if sub:
                missing.status, missing.reason, missing.log = "failed", sub[0], sub[1]
            else:
                missing.reason = "no job folder (not started, still queued, or lost)"
            runs.append(missing)

    if job_name is not None:
        runs = [r for r in runs if r.name == job_name]
        sweeps = {k: s for k, s in sweeps.items() if s.name in (None, job_name)}
    runs.sort(key=lambda r: ("" if r.sweep is None else str(r.sweep), r.num if r.num is not None
                             else math.inf, "" if r.dir is None else str(r.dir)))
    return CollectedRuns(runs=runs, sweeps=list(sweeps.values()), problems=problems)


# ------------------------------------------------------------------------------------------------ writing
def select_metrics(collected: CollectedRuns, patterns: Sequence[str] | str | None = None,
                   limit: int = 12) -> list[str]:
    """Metric columns: keys matching ``patterns`` (exact keys or globs, in pattern order); by default the
    numeric errors / RMS values / losses of the two shallowest nesting levels, at most ``limit`` (or
    else the first numeric keys)."""
    keys = collected.metric_keys
    numeric = [k for k in keys if any(_is_number(r.metrics.get(k)) for r in collected.runs)]
    if patterns:
        patterns = [patterns] if isinstance(patterns, str) else list(patterns)
        out: list[str] = []
        for p in patterns:
            out += [k for k in keys if (k == p or fnmatch.fnmatchcase(k, p)) and k not in out]
        return out
    picked = [k for k in numeric if any(fnmatch.fnmatchcase(k.lower(), p) for p in DEFAULT_METRIC_PATTERNS)]
    if picked:  # the headline numbers sit near the top: keep the two shallowest levels
        top = min(k.count(".") for k in picked)
        picked = [k for k in sorted(picked, key=lambda k: k.count(".")) if k.count(".") <= top + 1]
    return picked[:limit] or numeric[:limit]


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def _as_float(v: Any) -> float | None:
    if _is_number(v):
        return float(v)
    try:
        return float(str(v))
    except (TypeError, ValueError):
        return None


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "value"


def _markdown(collected: CollectedRuns, metrics: list[str]) -> str:
    params = collected.parameters
    lines = ["# Collected runs", "", collected.summary() + ".", ""]
    for s in collected.sweeps:
        lines.append(f"- sweep `{s.root}` ({s.name or '?'}): swept {', '.join(s.swept) or 'nothing'}"
                     + (f"; common overrides `{' '.join(s.common)}`" if s.common else "")
                     + (f"; {s.note}" if s.note else ""))
    if collected.sweeps:
        lines.append("")
    multi = len({r.sweep for r in collected.runs}) > 1
    head = ["status"] + (["sweep"] if multi else []) + ["job"] + params + metrics
    lines += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in collected.runs:
        p = r.params
        cells = [r.status] + ([r.sweep.name if r.sweep is not None else ""] if multi else []) + [r.label]
        cells += [_fmt(p.get(k)) for k in params] + [_fmt(r.metrics.get(k)) for k in metrics]
        lines.append("| " + " | ".join(cells) + " |")
    bad = collected.missing_report()
    lines += ["", "## Missing or failed runs", ""]
    lines += [f"- {b}" for b in bad] if bad else ["None: every run finished and wrote its metrics."]
    if collected.problems:
        lines += ["", "## Problems while reading", ""] + [f"- {p}" for p in collected.problems]
    return "\n".join(lines) + "\n"


def _plot(collected: CollectedRuns, x: str, y: str, path: Path) -> bool:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    params = collected.parameters
    others = [k for k in params if k != x]
    groups: dict[tuple, list[tuple[Any, float]]] = {}
    for r in collected.ok:
        xv = r.params.get(x, r.metrics.get(x))
        yv = r.metrics.get(y)
        if xv in (None, "") or not _is_number(yv) or not math.isfinite(float(yv)):
            continue
        key = tuple(f"{k}={r.params.get(k, '')}" for k in others)
        groups.setdefault(key, []).append((xv, float(yv)))
    if not groups:
        return False
    xs_all = [xv for pts in groups.values() for xv, _ in pts]
    numeric = all(_as_float(xv) is not None for xv in xs_all)
    cats = list(dict.fromkeys(str(xv) for xv in xs_all))
    fig = Figure(figsize=(6.4, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for key, pts in sorted(groups.items()):
        xy = sorted(((_as_float(a) if numeric else cats.index(str(a))), b) for a, b in pts)
        ax.plot([a for a, _ in xy], [b for _, b in xy], "o-", label=", ".join(key) or None)
    if numeric:
        vals = [_as_float(v) for v in xs_all]
        if min(vals) > 0 and max(vals) / min(vals) >= 8:  # doubling sweeps (rays, shapes) read best on log2
            ax.set_xscale("log", base=2)
    else:
        ax.set_xticks(range(len(cats)), cats, rotation=20, fontsize=8)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(f"{y} vs {x}", fontsize=10)
    ax.grid(True, alpha=0.3)
    if len(groups) > 1:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    return True


def write_collection(collected: CollectedRuns, output_dir: str | Path, x: str | None = None,
                     y: Sequence[str] | str | None = None) -> dict[str, Any]:
    """Write ``runs.csv`` (every run, every metric), ``runs.md`` (the chosen columns and a missing/failed
    section) and one ``<y>_vs_<x>.png`` per chosen numeric metric.

    Args:
        collected: from :func:`collect_runs`.
        output_dir: where the files go (created).
        x: the plots' x axis: a swept parameter or any metric key; ``None``: the first swept parameter with
            numeric values (else the first swept one, as categories); no swept parameter: no plots.
        y: metric columns of ``runs.md`` and the plots (keys or glob patterns, see :func:`select_metrics`).

    Returns:
        ``{"csv": path, "markdown": path, "plots": [paths], "x": x, "metrics": [columns]}``.
    """
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = select_metrics(collected, y)
    if y and not metrics:
        log.warning("no metric matches %s; metric keys are e.g. %s", y, collected.metric_keys[:10])

    rows = collected.rows()
    header = list(dict.fromkeys(k for row in rows for k in row)) or ["status"]
    with open(out / "runs.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=header, restval="")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if v is None else v for k, v in row.items()})
    (out / "runs.md").write_text(_markdown(collected, metrics))

    params = collected.parameters
    if x is None and params:  # swept parameters (over every run, ok or not): the first numeric one
        values = {k: {r.params.get(k) for r in collected.runs if r.params.get(k) not in (None, "")}
                  for k in params}
        x = next((k for k in params if values[k] and all(_as_float(v) is not None for v in values[k])),
                 params[0])
    plots = []
    if x is not None:
        for m in metrics:
            path = out / f"{_safe_name(m)}_vs_{_safe_name(x)}.png"
            if _plot(collected, x, m, path):
                plots.append(path)
    return {"csv": out / "runs.csv", "markdown": out / "runs.md", "plots": plots, "x": x, "metrics": metrics}


# ------------------------------------------------------------------------------------------------ callback
try:
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover - hydra is a dependency
    _HydraCallback = object


class JobStatusCallback(_HydraCallback):
    """Hydra callback: ``job_status.json`` in every job dir (``running`` at the start, then ``completed`` or
    ``failed`` with the error) and the traceback of a failed job in its ``<job>.log``.

    Hydra keeps a failed job's exception in memory only (the sweep's parent prints it), so without this
    a failed job that wrote no metrics looks the same as a running one. Enable it with

    .. code-block:: yaml

        hydra:
          callbacks:
            job_status:
              _target_: momoprt_torch.experiments.collect.JobStatusCallback
    """

    def _write(self, config: Any, data: dict) -> None:
        try:
            out = Path(str(config.hydra.runtime.output_dir))
            out.mkdir(parents=True, exist_ok=True)
            tmp = out / f".{STATUS_FILE}.tmp.{os.getpid()}"
            tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
            os.replace(tmp, out / STATUS_FILE)
        except Exception as e:  # noqa: BLE001 - a status file must never break the job
            log.warning("could not write %s: %s", STATUS_FILE, e)

    def on_job_start(self, config: Any, **kwargs: Any) -> None:
        self._start = time.time()
        self._write(config, {"status": "running", "pid": os.getpid(), "host": socket.gethostname(),
                             "started": time.strftime("%Y-%m-%dT%H:%M:%S")})

    def on_job_end(self, config: Any, job_return: Any = None, **kwargs: Any) -> None:
        data = {"pid": os.getpid(), "host": socket.gethostname(), "ended": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "seconds": time.time() - getattr(self, "_start", time.time())}
        if job_return is not None and job_return.status == JobStatus.FAILED:
            exc = job_return._return_value
            tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
            data.update(status="failed", error=f"{type(exc).__name__}: {exc}", traceback=tb)
            logging.getLogger(str(getattr(config.hydra.job, "name", "job"))).error("job failed:\n%s",
                                                                                   tb.rstrip())
        else:
            data["status"] = "completed"
        self._write(config, data)

