"""The main job: build the model, bake (or reuse) the training set, fit MoMo-PRT, evaluate, report.

``scripts/train.py`` is a thin Hydra wrapper over :func:`run_training`, which takes plain arguments so it is
usable from notebooks and sweeps alike and returns its metrics.

The evaluation runs once per held-out setting (``evaluation.settings``, see
:mod:`momoprt_torch.experiments.approximation`): ``"faces"``, faces as they occur (every component varies;
the main table, ``metrics["error_within_2sigma"]``), and ``"paper"``, the paper's Fig. 3 (the driving
coefficients only); each has its own full-PRT reference bakes.
"""

from __future__ import annotations

import json
import logging
import resource
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import torch

from ..checks import check_keys, check_number, coerce_settings
from ..morphable import MorphableModel
from ..prt import cached_training_set
from ..regression import fit_from_training_set
from ..sh import light_preset
from ..timing import machine_info
from ..transfer import TransferRegression
from .approximation import (
    EVALUATION_SETTINGS,
    check_distances,
    evaluate_approximation,
    evaluation_shapes,
    mean_within,
    plot_error_vs_distance,
    reference_transfers,
    summarise_by_distance,
)

log = logging.getLogger(__name__)

__all__ = ["EVALUATION_KEYS", "SETTING_TITLES", "TransferSource", "TransferTraining", "check_evaluation",
           "ensure_transfer", "evaluate_setting", "run_training"]

#: The options of ``run_training(evaluation=...)``, and the default held-out distances.
EVALUATION_KEYS = ("settings", "distances", "per_distance", "within", "seed", "num_rays", "lights",
                   "other_sigma", "faces", "image_size")
DEFAULT_DISTANCES = (0.5, 1.0, 1.5, 2.0, 3.0)

#: Headings of the held-out settings in reports.
SETTING_TITLES = {
    "faces": "faces as they occur (every component varies; distance = the faces' sigma)",
    "paper": "the paper's setting (driving coefficients only, the others at the mean; distance = their RMS)",
}
_XLABELS = {"faces": "distance from the mean (sigma of every component)",
            "paper": "distance from the mean (per-coefficient RMS of the driving coefficients, sigma)"}


def check_evaluation(evaluation: dict, bands: int) -> dict:
    """The evaluation options validated before any bake (they were used only after training), with
    ``settings`` resolved to a list of :data:`EVALUATION_SETTINGS`."""
    check_keys(evaluation, EVALUATION_KEYS, "evaluation")
    ev = dict(evaluation)
    settings = list(ev.get("settings", EVALUATION_SETTINGS))
    bad = [s for s in settings if s not in EVALUATION_SETTINGS]
    if bad or not settings or isinstance(ev.get("settings"), str):
        raise ValueError(f"evaluation.settings: expected a non-empty list of {list(EVALUATION_SETTINGS)}, "
                         f"got {ev.get('settings')!r}")
    ev["settings"] = settings
    check_distances(ev.get("distances", DEFAULT_DISTANCES), ev.get("per_distance", 3))
    for key, kw in (("seed", {"minimum": 0, "integer": True}), ("num_rays", {"minimum": 1, "integer": True}),
                    ("other_sigma", {"minimum": 0}), ("image_size", {"minimum": 0, "integer": True}),
                    ("within", {"minimum": 0})):
        if ev.get(key) is not None:
            check_number(ev[key], f"evaluation.{key}", **kw)
    names = ev.get("lights", ["ambient", "side"])
    if isinstance(names, str) or not list(names):
        raise ValueError(f"evaluation.lights: expected a non-empty list of light presets, got {names!r}")
    for name in names:
        light_preset(name, bands=bands)  # an unknown preset fails here, not after training
    return ev


def _cpu_seconds() -> dict[str, float]:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"self": own.ru_utime + own.ru_stime, "children": kids.ru_utime + kids.ru_stime}


def evaluate_setting(
    model: MorphableModel,
    reg,
    setting: str,
    evaluation: dict,
    bake: dict,
    *,
    workers: int = 1,
    progress: bool = True,
    others: dict | None = None,
) -> dict:
    """Held-out shapes of one setting, their full-PRT reference bakes, and the errors of ``reg``, the local
    model and the regressions in ``others`` (``{name: regression}``, e.g. an Adam fit) against them.

    Returns:
        ``{"result": ApproximationResult, "summary": by distance, "within": mean over d <= within,
        "seconds": {"reference_bakes": ..., "errors": ...}, "reference_bake": settings}``.
    """
    bands, kind = reg.bands, reg.kind
    lights = {name: light_preset(name, bands=bands, dtype=torch.float64)
              for name in evaluation.get("lights", ["ambient", "side"])}
    shapes = evaluation_shapes(
        model, reg.coefficients, distances=evaluation.get("distances", DEFAULT_DISTANCES),
        per_distance=int(evaluation.get("per_distance", 3)), seed=int(evaluation.get("seed", 1000)),
        other_sigma=float(evaluation.get("other_sigma", 0.0)), setting=setting,
        faces=evaluation.get("faces"))
    ref_bake = {k: v for k, v in bake.items() if k not in ("bands", "kind")}
    ref_bake.update(num_rays=int(evaluation.get("num_rays", 4 * int(bake.get("num_rays", 1024)))),
                    workers=workers)
    t0 = time.perf_counter()
    refs, bake_seconds = reference_transfers(model, shapes, bands, kind, reg.vertex_index, ref_bake, progress)
    t1 = time.perf_counter()
    result = evaluate_approximation(model, reg, shapes, lights, refs,
                                    image_size=int(evaluation.get("image_size", 0)))
    result.seconds["full_prt_bake"] = bake_seconds
    for name, other in (others or {}).items():
        extra = evaluate_approximation(model, other, shapes, lights, refs)
        result.errors.update({(name,
                               light): err for (m, light), err in extra.errors.items() if m == "momo_prt"})
    summary = summarise_by_distance(result)
    return {"result": result, "summary": summary,
            "within": mean_within(summary, float(evaluation.get("within", 2.0))),
            "seconds": {"reference_bakes": t1 - t0, "errors": time.perf_counter() - t1},
            "reference_bake": ref_bake}


def run_training(
    model: MorphableModel,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    fit: Callable[..., tuple[Any, dict]] | None = None,
    bake: dict | None = None,
    dataset: dict | None = None,
    regions: Sequence[str] | None = ("face",),
    evaluation: dict | None = None,
    compare_adam: bool = False,
    adam: dict | None = None,
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """Bake, fit and evaluate MoMo-PRT for one model; write checkpoint, metrics, report and plots.

    Args:
        model: the morphable model.
        output_dir: where artefacts go (Hydra's run dir).
        cache_dir: where baked training sets are cached across runs (keyed by model hash and settings).
        fit: ``fit(training_set, model=..., **overrides) -> (TransferRegression, report)``, by default
            :func:`momoprt_torch.regression.fit_from_training_set` (closed-form ridge, ridge weight chosen
            on held-out shards); ``configs/regression`` builds it with ``_partial_``.
        bake: ray-tracing settings of :func:`momoprt_torch.prt.bake_transfer` (``bands``, ``kind``,
            ``num_rays``, ...), shared by the training set and the reference bakes of the evaluation.
        dataset: training shapes of :func:`momoprt_torch.prt.bake_training_set` (``n``, ``k``, ``seed``,
            ``shard_size``, ``faces_fraction``, ...).
        regions: model regions whose vertices are baked and regressed (``None``: all vertices); all
            geometry still casts shadows.
        evaluation: ``settings`` (held-out settings, the first is the main table: ``["faces", "paper"]``),
            ``distances``, ``per_distance``, ``seed``, ``num_rays`` (reference bakes), ``lights``,
            ``within`` (the distance of "within 2 sigma"), ``other_sigma`` (paper setting), ``faces``
            (options of the faces sampler), ``image_size`` (frontal renders for image-space errors, 0 = off;
            see :mod:`momoprt_torch.experiments.approximation`).
        compare_adam: also train the same module with Adam and report both.
        adam: options of the Adam run (``epochs``, ``lr``, ...).
        workers: processes for ray casting.
        progress: show progress bars.

    Returns:
        The metrics dict (also written to ``metrics.json``): ``error_within_2sigma`` and
        ``error_by_distance`` of the main setting, ``evaluations[setting]`` for each, timings, sizes.

    Raises:
        ValueError: unknown evaluation settings (before anything is baked).
    """
    t_start, cpu_start = time.perf_counter(), _cpu_seconds()
    fit = fit or fit_from_training_set
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    bake = dict(bake or {})
    dataset = dict(dataset or {})
    bands, kind = int(bake.get("bands", 3)), str(bake.get("kind", "matrix"))
    evaluation = check_evaluation(dict(evaluation or {}), bands)
    settings = evaluation["settings"]
    timings: dict[str, float] = {}
    num_baked = model.region_indices(regions).numel()
    log.info("model %s: %d vertices, baking %d of them (regions %s)", model.name, model.num_vertices,
             num_baked, list(regions) if regions else "all")
    t0 = time.perf_counter()
    ts = cached_training_set(model, cache_dir, regions=regions, workers=workers, progress=progress, **bake,
                             **dataset)
    timings["bake_training_set_s"] = time.perf_counter() - t0
    log.info("training set: %d samples in %s (%.1f s)", ts.num_samples, ts.path,
             timings["bake_training_set_s"])

    t0 = time.perf_counter()
    reg, fit_report = fit(ts, model=model)
    timings["fit_ridge_s"] = time.perf_counter() - t0
    reports = {"ridge": fit_report}
    others = {}
    if compare_adam:
        t0 = time.perf_counter()
        others["momo_prt_adam"], reports["adam"] = fit(ts, model=model, method="adam", adam=dict(adam or {}))
        timings["fit_adam_s"] = time.perf_counter() - t0
    ckpt = reg.save(output_dir / "momoprt.safetensors", metadata={"report": fit_report})

    evaluations, plots = {}, {}
    for setting in settings:
        t0 = time.perf_counter()
        ev = evaluate_setting(model, reg, setting, evaluation, bake, workers=workers, progress=progress,
                              others=others)
        timings[f"evaluate_{setting}_s"] = time.perf_counter() - t0
        name = "error_vs_distance.png" if setting == settings[0] else f"error_vs_distance_{setting}.png"
        plots[setting] = str(plot_error_vs_distance(
            ev["result"], output_dir / name, xlabel=_XLABELS[setting],
            title=f"MoMo-PRT vs full PRT ({model.name}, {kind}, {bands} bands): {setting}"))
        evaluations[setting] = ev
    timings["total_s"] = time.perf_counter() - t_start
    cpu_end = _cpu_seconds()
    timings.update({f"cpu_{k}_s": cpu_end[k] - cpu_start[k] for k in cpu_end})

    main = evaluations[settings[0]]
    metrics = {
        "model": model.summary(),
        "baked_vertices": int(num_baked),
        "bands": bands,
        "kind": kind,
        "coefficients": [f"{p}:{i}" for p, i in reg.coefficients],
        "num_params": reg.num_params,
        "basis_bytes": int(reg.basis.numel() * reg.basis.element_size()),
        "checkpoint_bytes": int(Path(ckpt).stat().st_size),
        "training_set": {"dir": str(ts.path), "samples": ts.num_samples, "bake": bake, "dataset": dataset},
        "reference_bake": main["reference_bake"],
        "fit": reports,
        "main_setting": settings[0],
        "error_within_2sigma": main["within"],
        "error_by_distance": main["summary"],
        "evaluations": {s: {"error_within_2sigma": ev["within"], "error_by_distance": ev["summary"],
                            "shapes": int(ev["result"].shapes.distance.numel()), "seconds": ev["seconds"]}
                        for s, ev in evaluations.items()},
        "evaluation": evaluation,
        "seconds_per_shape": main["result"].seconds,
        "timings": timings,
        "machine": machine_info(),
        "checkpoint": str(ckpt),
        "plot": plots[settings[0]],
        "plots": plots,
    }
    (output_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str))
    rows = [dict(row, setting=s) for s, ev in evaluations.items() for row in ev["result"].rows()]
    (output_dir / "per_shape_errors.json").write_text(json.dumps(rows, indent=1))
    (output_dir / "report.md").write_text(training_report(metrics))
    log.info("wrote %s", output_dir)
    return metrics


def _error_table(evaluation: dict) -> list[str]:
    dists = next(iter(evaluation["error_by_distance"].values()))["distance"]
    lines = ["| model / light | mean within 2 sigma | " + " | ".join(f"d={d:g}" for d in dists) + " |",
             "| --- | --- | " + " | ".join("---" for _ in dists) + " |"]
    for key, s in sorted(evaluation["error_by_distance"].items()):
        lines.append(f"| {key} | {100 * evaluation['error_within_2sigma'][key]:.3f} | "
                     + " | ".join(f"{100 * v:.3f}" for v in s["mean"]) + " |")
    return lines


def training_report(m: dict) -> str:
    """The run's ``report.md`` from its metrics: one error table per held-out setting, fits, timings."""
    t = m["timings"]
    lines = [
        f"# MoMo-PRT training report: {m['model']['name']}",
        "",
        (f"Model `{m['model']['hash']}`: {m['model']['vertices']} vertices, {m['baked_vertices']} baked; "
         f"{m['kind']} transfer, {m['bands']} bands; {m['num_params']} driving coefficients "
         f"({', '.join(m['coefficients'])}); basis {m['basis_bytes'] / 2**20:.1f} MiB, checkpoint "
         f"{m['checkpoint_bytes'] / 2**20:.1f} MiB."),
        (f"Training set: {m['training_set']['samples']} baked shapes. Run: {t['total_s']:.0f} s wall, "
         f"{t['cpu_self_s'] + t['cpu_children_s']:.0f} s CPU (load average "
         f"{m['machine']['loadavg_1m']:.1f} at "
         "the end)."),
    ]
    for setting, ev in m["evaluations"].items():
        main = " (main table)" if setting == m["main_setting"] else ""
        lines += ["", f"## Error against full PRT, {SETTING_TITLES.get(setting, setting)}{main}", "",
                  (f"RMS outgoing radiance, % of white; {ev['shapes']} held-out shapes; `*_image` = frontal "
                   "renders of the baked region."), ""]
        lines += _error_table(ev)
    lines += ["", "![error vs distance](error_vs_distance.png)", "", "## Fits", ""]
    for method, rep in m["fit"].items():
        flat = {k: v for k, v in rep.items() if isinstance(v, (int, float, str))}
        for part in ("train", "validation"):
            if isinstance(rep.get(part), dict):
                flat.update({f"{part}.{k}": v for k, v in rep[part].items() if isinstance(v, (int, float))})
        lines.append(f"- **{method}**: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v,
                                                                                    float) else f"{k} = {v}"
                                                     for k, v in flat.items()))
    lines += ["", "## Time per shape (s)", ""]
    lines += [f"- {k}: {v:.4g}" for k, v in m["seconds_per_shape"].items()]
    lines += ["", "## Timings (s)", ""] + [f"- {k}: {v:.1f}" for k, v in m["timings"].items()]
    return "\n".join(lines) + "\n"


@dataclass
class TransferTraining:
    """How :func:`ensure_transfer` trains a MoMo-PRT regression in-process when no checkpoint is given: 256
    training shapes in which every component varies, 512-ray matrix bakes of the face (the ``bake/quick``
    config), every shape and expression component driving the regression. The training set is cached by
    its settings, so equal settings bake once across scripts."""

    params: Any = "all"           # "all" (every shape and expression component) | ["shape:0", ...] | None
    regions: list[str] = field(default_factory=lambda: ["face"])
    workers: int = 1              # ray-casting processes
    # prt.bake_transfer options (configs compose the bake/ group here)
    bake: dict[str, Any] = field(default_factory=lambda: {"bands": 3, "kind": "matrix", "num_rays": 512})
    # prt.bake_training_set options
    dataset: dict[str, Any] = field(default_factory=lambda: {
        "n": 256, "k": 3, "seed": 0, "shard_size": 16, "random_shape": 100, "random_expression": 100})
    # run_training(evaluation=...) options
    evaluation: dict[str, Any] = field(default_factory=lambda: {
        "distances": [1.0, 2.0], "per_distance": 2, "num_rays": 1024, "lights": ["side"], "other_sigma": 1.0})

    def __post_init__(self):
        check_number(self.workers, "momo_prt.train.workers", minimum=1, integer=True)
        if isinstance(self.params, str) and self.params != "all":
            raise ValueError("momo_prt.train.params: expected 'all', null or a list like ['shape:0', ...], "
                             f"got {self.params!r}")
        check_keys(self.evaluation, EVALUATION_KEYS, "momo_prt.train.evaluation")


@dataclass
class TransferSource:
    """Where a script's MoMo-PRT regression comes from: a checkpoint, or trained in-process
    (:func:`ensure_transfer`)."""

    checkpoint: Any = None        # TransferRegression .safetensors; null = train one in-process (cached)
    train: TransferTraining = field(default_factory=TransferTraining)

    def __post_init__(self):
        self.train = coerce_settings(TransferTraining, self.train, "momo_prt.train")


def ensure_transfer(
    model,
    checkpoint: str | Path | None,
    output_dir: str | Path,
    cache_dir: str | Path,
    train: TransferTraining | Mapping[str, Any] | None = None,
    progress: bool = True,
):
    """A :class:`~momoprt_torch.TransferRegression` for ``model``: loaded from ``checkpoint``, or trained
    in-process (cached training set) into ``output_dir / "momo_prt_training"``.

    Args:
        train: :class:`TransferTraining` (or a mapping of its options; ``None``: its defaults).

    Returns:
        ``(regression, info)`` with ``info`` the checkpoint path and, when trained, its report.
    """
    if checkpoint:
        path = Path(str(checkpoint))
        if not path.exists():
            raise FileNotFoundError(f"momo_prt checkpoint {path} does not exist (train one with python "
                                    "scripts/train.py)")
        return TransferRegression.load(path, model=model), {"checkpoint": str(path), "trained": False}
    train = coerce_settings(TransferTraining, train, "momo_prt.train")
    params = train.params
    if params == "all":
        params = {"shape": "all", "expression": "all"}
    out = Path(output_dir) / "momo_prt_training"
    log.info("no MoMo-PRT checkpoint given: training one in-process into %s (training set cached in %s)", out,
             cache_dir)
    t0 = time.perf_counter()
    metrics = run_training(
        model, out, cache_dir,
        fit=partial(fit_from_training_set, params=params, progress=progress),
        bake=dict(train.bake), dataset=dict(train.dataset), regions=list(train.regions or ["face"]),
        evaluation=dict(train.evaluation), compare_adam=False, workers=train.workers, progress=progress,
    )
    reg = TransferRegression.load(metrics["checkpoint"], model=model)
    return reg, {"checkpoint": metrics["checkpoint"], "trained": True, "seconds": time.perf_counter() - t0,
                 "error_within_2sigma": metrics.get("error_within_2sigma")}
