"""Speed against error across the whole pipeline: every knob timed and scored on the same axes.

One run, one model, one set of held-out shapes and ONE ground truth for every knob. The ground truth is a
full PRT image of each held-out shape: a ray-traced bake with many rays (4096 by default, an independent
seed), vector transfer with as many SH bands as the light (5 by default: a vector bake with the light's
bands reproduces the shadowed irradiance of that band-limited light without any truncation, only Monte
Carlo noise), float64, per-pixel shading, rendered at every tested resolution up to the largest, under a
side light (a directional lobe band-limited to 5 bands, so it has energy above band 3 and the band count
matters) and an ambient light (band 0 only).

Every setting varies ONE knob from a baseline (the library's defaults: MoMo-PRT with matrix transfer,
3 bands, the paper's 6 driving coefficients, per-pixel shading, 256 px, float32, trained on the default
training set) and is measured on the same axes:

* **time per frame**: median over round-robin repeats (:func:`momoprt_torch.timing.time_round_robin`) of
  coefficients -> vertices -> normals -> transfer -> shading -> image, all variants side by side;
  full PRT pays its bake of the new shape every frame (timed once per held-out shape, median);
* **time per fitting iteration**: the same frame with gradients (shape, expression, colour, light,
  pose) of an image loss, forward + backward; full PRT re-bakes every ``rebake_every`` iterations (the
  fitter's default), so a tenth of its bake is added;
* **offline cost** where a knob's cost is paid before any frame (training bakes and the ridge fit):
  seconds per training shape (a bake of the mean shape with the same settings), times the number of
  training shapes, plus the fit (the training-shape, bake-ray and ridge-weight knobs);
* **image error**: RMS over the baked region's pixels and RGB of the linear radiance difference to the
  ground truth, relative to white (the README's metric), mean over the held-out shapes. The ground-truth
  bakes are rendered at every tested resolution, so an image is compared with the ground truth at the
  same pixel centres: the error is the shading error alone. A second figure, ``error_filtered``,
  compares with the largest-resolution ground truth box-filtered to the image's resolution (the ideal
  anti-aliased image), over the pixels whose whole footprint lies in the baked region: it adds what a
  coarser pixel grid misses (aliasing at internal silhouettes, detail), which is the resolution knob's
  effect on accuracy.

Local shading (no shadows) and full PRT (per-shape bakes) are included as references on the same plot.
:func:`pareto_front` marks the settings no other setting beats in both frame time and error;
:func:`recommend` picks a setting per use case by a stated rule.
"""

from __future__ import annotations

import copy
import csv
import json
import logging
import math
import platform
import re
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from ..checks import ShapeError
from ..io import linear_to_srgb
from ..metrics import masked_rms
from ..morphable import MorphableModel
from ..prt import bake_training_set, bake_transfer, training_set_dir
from ..regression import fit_ridge, training_batches
from ..rendering import render
from ..rendering.camera import framing_camera
from ..sh import light_preset
from ..timing import time_once, time_round_robin
from ..transfer import parse_coefficients
from .approximation import cached_reference_transfers, evaluation_shapes

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULTS",
    "USE_CASES",
    "box_downsample",
    "pareto_front",
    "plot_pareto",
    "recommend",
    "recommend_per_knob",
    "run_pareto",
    "write_outputs",
]

MOMO, LOCAL, FULL = "MoMo-PRT", "local", "full PRT"
BASELINE = "baseline"
REFERENCE = "reference"

#: Every option of :func:`run_pareto`, by section (``configs/pareto.yaml`` mirrors it).
DEFAULTS: dict[str, dict[str, Any]] = {
    "baseline": {"kind": "matrix", "bands": 3, "coefficients": None, "per_pixel": True, "resolution": 256,
                 "dtype": "float32", "num_rays": 512, "n": 128},
    "training": {"k": 3, "seed": 0, "shard_size": 16, "random_shape": "all", "random_expression": "all",
                 "ridge_grid": [0.0, 1e-6, 1e-4, 1e-2, 1.0], "holdout_fraction": 0.2},
    "ground_truth": {"kind": "vector", "bands": 5, "num_rays": 4096, "seed": 7, "resolution": None},
    "evaluation": {"distances": [0.5, 1.0, 1.5], "per_distance": 2, "seed": 1000, "coefficients": "all",
                   "lights": ["side", "ambient"], "error": "mean"},
    "camera": {"distance": 600.0, "margin": 1.05},
    "knobs": {"full_prt_rays": [64, 256, 1024], "full_prt_bands": [2, 3, 4, 5],
              "full_prt_kinds": ["vector", "matrix"],
              "full_prt_knob_rays": 1024, "training_rays": [64, 256, 512], "bands": [2, 3, 4],
              "kinds": ["vector", "matrix"],
              "coefficients": [2, 6, 12, "all"],
              "training_sizes": [16, 32, 64, 128], "ridges": [0.0, 1e-2, 100.0], "per_pixel": [False, True],
              "resolutions": [128, 256, 512],
              "dtypes": ["float32", "float64"], "references": ["local", "full_prt_ground_truth_settings"]},
    "timing": {"repeats": 15, "warmup": 2, "min_time": 0.0, "clock": "cpu", "rebake_every": 10,
               "fit_iterations": True, "bake_repeats": 3},
    "recommend": {"frame_budget_ms": 33.0, "error_tolerance": 1.0, "ground_truth_budget_s": 60.0,
                  "error_tie": 0.02, "resolution": "baseline"},
}

#: Use cases of :func:`recommend`.
USE_CASES = ("interactive", "fitting", "ground_truth")

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


# ============================================================================================ pure functions
def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(float(x))


def pareto_front(times: Sequence[float], errors: Sequence[float]) -> list[bool]:
    """Which points no other point beats in both time and error (lower is better on both axes).

    A point is dominated when another is at least as fast and at least as accurate and strictly better in
    one of the two. Equal points do not dominate each other (both stay on the front). Points with a
    non-finite time or error are left off the front, with a warning.

    Args:
        times: ``(N,)`` seconds (any unit).
        errors: ``(N,)`` errors.

    Returns:
        ``N`` booleans.

    Example:
        >>> pareto_front([1.0, 2.0, 3.0], [3.0, 1.0, 2.0])
        [True, True, False]
    """
    if len(times) != len(errors):
        raise ShapeError(f"times and errors: expected the same length, got {len(times)} and {len(errors)}")
    if not len(times):
        return []
    t = torch.tensor([float(x) for x in times], dtype=torch.float64)
    e = torch.tensor([float(x) for x in errors], dtype=torch.float64)
    ok = torch.isfinite(t) & torch.isfinite(e)
    if not bool(ok.all()):
        warnings.warn(f"pareto_front: {int((~ok).sum())} of {len(times)} points have a non-finite "
                      "time or error "
                      "and are left off the front", stacklevel=2)
    # dominated[i]: some valid j with t_j <= t_i, e_j <= e_i and one of them strict
    le = (t[None, :] <= t[:, None]) & (e[None, :] <= e[:, None])
    lt = (t[None, :] < t[:, None]) | (e[None, :] < e[:, None])
    dominated = (le & lt & ok[None, :]).any(1)
    return (ok & ~dominated).tolist()


def box_downsample(image: torch.Tensor, size: int) -> torch.Tensor:
    """Average ``(H, W, ...)`` over ``(H / size) x (W / size)`` blocks (area filter) -> ``(size, size',
    ...)``.

    ``H`` and ``W`` must be multiples of ``size`` (square images: the same factor on both axes).

    Example:
        >>> box_downsample(torch.arange(16.0).view(4, 4), 2)
        tensor([[ 2.5000,  4.5000],
                [10.5000, 12.5000]])
    """
    if image.dim() < 2:
        raise ShapeError(f"image: expected shape (H, W, ...), got {tuple(image.shape)}")
    h, w = image.shape[:2]
    if size < 1 or h % size or w % size or h // size != w // size:
        raise ValueError(f"box_downsample: expected an image whose sides are the same multiple of {size}, "
                         f"got {h} x {w}")
    f = h // size
    if f == 1:
        return image
    rest = image.shape[2:]
    return image.reshape(size, f, w // f, f, *rest).mean(dim=(1, 3))


def _name(row: Mapping) -> str:
    return f"{row['knob']}: {row['setting']}" if row["knob"] != BASELINE else f"baseline ({row['setting']})"


def _fit_time(row: Mapping) -> float:
    v = row.get("fit_ms")
    return float(v) if _finite(v) else float(row.get("frame_ms", float("nan")))


def _rules(frame_budget_ms: float, error_tolerance: float, ground_truth_budget_s: float,
           error_tie: float = 0.02) -> dict[str, str]:
    tie = (f" (errors within {100 * error_tie:g} % of the lowest count as equal: the faster wins)"
           if error_tie else "")
    return {
        "interactive": f"lowest error among settings with a frame time <= {frame_budget_ms:g} ms{tie}",
        "fitting": ("lowest time per fitting iteration (forward + backward; the frame time where not "
                    "measured) "
                    f"among settings with an error <= {error_tolerance:g} % of white"),
        "ground_truth": f"lowest error among settings with a frame time <= {ground_truth_budget_s:g} s{tie}",
    }


def _most_accurate(rows: list[Mapping], error_key: str, error_tie: float) -> Mapping | None:
    if not rows:
        return None
    best = min(r[error_key] for r in rows)
    near = [r for r in rows if r[error_key] <= best * (1.0 + error_tie)]
    return min(near, key=lambda r: (r["frame_ms"], _offline_cost(r), r[error_key]))


def _offline_cost(row: Mapping) -> float:
    v = row.get("offline_s")
    return float(v) if _finite(v) else 0.0


def _pick(rows: Sequence[Mapping], use: str, frame_budget_ms: float, error_tolerance: float,
          ground_truth_budget_s: float, error_key: str, error_tie: float = 0.02) -> Mapping | None:
    valid = [r for r in rows if _finite(r.get(error_key)) and _finite(r.get("frame_ms"))]
    if use == "interactive":
        return _most_accurate([r for r in valid if r["frame_ms"] <= frame_budget_ms], error_key, error_tie)
    if use == "fitting":
        ok = [r for r in valid if r[error_key] <= error_tolerance]
        return min(ok, key=lambda r: (_fit_time(r), _offline_cost(r), r[error_key]), default=None)
    if use == "ground_truth":
        return _most_accurate([r for r in valid if r["frame_ms"] <= 1e3 * ground_truth_budget_s], error_key,
                              error_tie)
    raise ValueError(f"use case: expected one of {USE_CASES}, got {use!r}")


def recommend(
    rows: Sequence[Mapping],
    *,
    frame_budget_ms: float = 33.0,
    error_tolerance: float = 1.0,
    ground_truth_budget_s: float = 60.0,
    error_tie: float = 0.02,
    resolution: int | None = None,
    error_key: str = "error",
) -> dict[str, dict[str, Any]]:
    """Pick a setting per use case from measured rows, by rule (no setting is named in advance).

    * ``interactive``: the lowest error among rows with ``frame_ms <= frame_budget_ms``;
    * ``fitting``: the lowest ``fit_ms`` (forward + backward of a fitting iteration; ``frame_ms`` where it
      is missing) among rows with ``error <= error_tolerance`` (% of white);
    * ``ground_truth``: the lowest error among rows with ``frame_ms <= 1000 * ground_truth_budget_s``.

    For the two "lowest error" rules, errors within ``error_tie`` (relative) of the lowest count as equal and
    the faster row wins (a 1e-6 % difference is no reason to pay float64), then the one with the lower
    offline cost; fitting ties go to the lower offline cost, then the more accurate row. Rows with a
    non-finite error or frame time never qualify. ``resolution`` restricts the picks to rows rendered at
    that output size (the image size an application needs is a requirement, not a quality knob).

    Args:
        rows: dicts with ``knob``, ``setting``, ``frame_ms``, optionally ``fit_ms``, and ``error_key``.
        frame_budget_ms, error_tolerance, ground_truth_budget_s: the rules' thresholds.
        error_tie: relative error difference below which two rows count as equally accurate.
        resolution: only rows with this ``resolution`` qualify (``None``: any).
        error_key: which error column the rules read.

    Returns:
        ``{use case: {"rule": str, "pick": row or None, "name": str or None, "message": str}}``; when no row
        qualifies the message says so and names the closest row instead.

    Example:
        >>> rows = [{"knob": "a", "setting": "1", "frame_ms": 10.0, "error": 2.0},
        ...         {"knob": "a", "setting": "2", "frame_ms": 50.0, "error": 0.5}]
        >>> recommend(rows)["interactive"]["name"], recommend(rows)["fitting"]["name"]
        ('a: 1', 'a: 2')
    """
    rules = _rules(frame_budget_ms, error_tolerance, ground_truth_budget_s, error_tie)
    if resolution is not None:
        rows = [r for r in rows if r.get("resolution") == resolution]
        rules = {k: f"{v}, at {resolution} px" for k, v in rules.items()}
    valid = [r for r in rows if _finite(r.get(error_key)) and _finite(r.get("frame_ms"))]
    out = {}
    for use in USE_CASES:
        pick = _pick(rows, use, frame_budget_ms, error_tolerance, ground_truth_budget_s, error_key, error_tie)
        if pick is not None:
            msg = (f"{_name(pick)}: {pick[error_key]:.3g} % error, {pick['frame_ms']:.3g} ms per frame"
                   + (f", {_fit_time(pick):.3g} ms per fitting iteration" if use == "fitting" else ""))
        elif not valid:
            msg = "no setting was measured (no row with a finite error and time)"
        elif use == "fitting":
            best = min(valid, key=lambda r: r[error_key])
            msg = (f"no setting meets the {error_tolerance:g} % error tolerance; the most accurate is "
                   f"{_name(best)} ({best[error_key]:.3g} %)")
        else:
            budget = f"{frame_budget_ms:g} ms" if use == "interactive" else f"{ground_truth_budget_s:g} s"
            fast = min(valid, key=lambda r: r["frame_ms"])
            msg = (f"no setting meets the {budget} frame budget; the fastest is {_name(fast)} "
                   f"({fast['frame_ms']:.3g} ms, {fast[error_key]:.3g} % error)")
        out[use] = {"rule": rules[use], "pick": pick, "name": None if pick is None else _name(pick),
                    "message": msg}
    return out


def recommend_per_knob(
    rows: Sequence[Mapping],
    *,
    frame_budget_ms: float = 33.0,
    error_tolerance: float = 1.0,
    ground_truth_budget_s: float = 60.0,
    error_tie: float = 0.02,
    error_key: str = "error",
    **_: Any,
) -> dict[str, dict[str, str]]:
    """The rules of :func:`recommend` applied to each knob's own rows plus the row that holds the knob's
    baseline value: ``{knob: {use case: setting}}``.

    The baseline-value row of a knob is any row listing the knob in its ``baseline_of``; rows without that
    field fall back to: the ``baseline`` row stands for every MoMo-PRT knob. The answer is the picked
    setting, ``"baseline"`` when the baseline value wins, or ``"none (...)"`` naming the closest value when
    no row meets the rule. Every row varies one knob, so the picks of different knobs were not measured
    together: read them as "this knob's value, the others at the baseline".
    """
    explicit = any("baseline_of" in r for r in rows)
    knobs = list(dict.fromkeys(r["knob"] for r in rows if r["knob"] not in (BASELINE, REFERENCE)))
    out: dict[str, dict[str, str]] = {}
    for knob in knobs:
        own = [r for r in rows if r["knob"] == knob]
        if explicit:
            base = [r for r in rows if knob in (r.get("baseline_of") or ())]
        else:
            base = [r for r in rows if r["knob"] == BASELINE and own[0].get("pipeline") == MOMO]
        group = own + [r for r in base if r not in own]
        def label(r, own=own):
            return BASELINE if r not in own else str(r["setting"])

        valid = [r for r in group if _finite(r.get(error_key)) and _finite(r.get("frame_ms"))]
        picks = {}
        for use in USE_CASES:
            p = _pick(group, use, frame_budget_ms, error_tolerance, ground_truth_budget_s, error_key,
                      error_tie)
            if p is not None:
                picks[use] = label(p)
            elif not valid:
                picks[use] = "none (nothing measured)"
            elif use == "fitting":
                best = min(valid, key=lambda r: r[error_key])
                picks[use] = f"none (most accurate: {label(best)}, {best[error_key]:.3g} %)"
            else:
                fast = min(valid, key=lambda r: r["frame_ms"])
                picks[use] = f"none (fastest: {label(fast)}, {fast['frame_ms']:.3g} ms)"
        out[knob] = picks
    return out


# ============================================================================================ the experiment
@dataclass
class _Variant:
    """One measured setting."""

    knob: str
    setting: str
    pipeline: str
    kind: str
    bands: int
    per_pixel: bool
    resolution: int
    dtype: torch.dtype
    module: Any = None                       # TransferRegression (MoMo-PRT)
    bake: dict | None = None                 # full PRT: kind, bands, num_rays, seed
    offline: dict = field(default_factory=dict)
    timed_as: str | None = None              # the per-frame work equals that variant's (offline-only knobs)
    transfers: list = field(default_factory=list)   # full PRT: the bake of each held-out shape
    bake_seconds: list = field(default_factory=list)
    baseline_of: list = field(default_factory=list)   # knobs whose baseline value this row holds

    @property
    def name(self) -> str:
        return f"{self.knob}: {self.setting}"


def _section(name: str, given: Mapping | None) -> dict:
    out = copy.deepcopy(DEFAULTS[name])
    unknown = set(given or {}) - set(out)
    if unknown and name not in ("training",):
        raise ValueError(f"{name}: unknown options {sorted(unknown)}; expected some of {sorted(out)}")
    out.update(dict(given or {}))
    return out


def _dtype(name: str) -> torch.dtype:
    if name not in _DTYPES:
        raise ValueError(f"dtype: expected one of {sorted(_DTYPES)}, got {name!r}")
    return _DTYPES[name]


def _coefficients(spec, model: MorphableModel):
    """Driving coefficients from a count ``P`` (the first ``ceil(P/2)`` shape and ``P//2`` expression
    components, as the paper's 3 + 3), ``"all"``, or any :func:`~momoprt_torch.transfer.parse_coefficients`
    spec."""
    if spec == "all":
        spec = {"shape": "all", "expression": "all"}
    elif isinstance(spec, int) and not isinstance(spec, bool):
        if spec < 1:
            raise ValueError(f"driving coefficients: expected a positive count, got {spec}")
        ns = min(model.num_shape, (spec + 1) // 2)
        spec = {"shape": ns, "expression": min(model.num_expression, spec - ns)}
    return parse_coefficients(spec, model.num_shape, model.num_expression)


def _coefficient_label(coefficients) -> str:
    ns = sum(p == "shape" for p, _ in coefficients)
    return f"{len(coefficients)} ({ns}+{len(coefficients) - ns})"


def _truncated(batches, num_vertices: int, kind: str, from_bands: int, to_bands: int):
    """Training targets of a ``from_bands`` bake cut to ``to_bands`` (the lower bands of a bake are exactly a
    bake with fewer bands: same rays, and SH rotations are block diagonal by band)."""
    k0, k = from_bands ** 2, to_bands ** 2
    for theta, y in batches:
        if to_bands == from_bands:
            yield theta, y
            continue
        n = y.shape[0]
        if kind == "vector":
            yield theta, y.view(n, num_vertices, k0)[..., :k].reshape(n, -1)
        else:
            yield theta, y.view(n, num_vertices, k0, k0)[..., :k, :k].reshape(n, -1)


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", str(text).lower()).strip("_")


def run_pareto(
    model: MorphableModel,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    regions: Sequence[str] | None = ("face",),
    baseline: Mapping | None = None,
    training: Mapping | None = None,
    ground_truth: Mapping | None = None,
    evaluation: Mapping | None = None,
    camera: Mapping | None = None,
    knobs: Mapping | None = None,
    timing: Mapping | None = None,
    recommend_options: Mapping | None = None,
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """Time and score every knob of the pipeline against one ground truth; write table, plot, picks.

    Args:
        model: the morphable model.
        output_dir: ``pareto.csv``, ``pareto.md``, ``pareto.png``, ``recommendations.md`` and
            ``metrics.json`` go here.
        cache_dir: training sets (keyed by model hash and every bake setting, shared with
            ``scripts/train.py``) and ground-truth bakes are cached here.
        regions: baked and regressed vertices (all geometry occludes); errors count their pixels only.
        baseline: the setting every knob varies from: ``kind``, ``bands``, ``coefficients`` (driving
            coefficients, ``None`` = the paper's 3 + 3), ``per_pixel``, ``resolution``, ``dtype``,
            ``num_rays`` and ``n`` of the training bakes.
        training: further training-set options (``k``, ``seed``, ``shard_size``, ``random_shape`` and
            ``random_expression``: components the random samples vary, ``"all"`` for every one, ...) and
            ``ridge_grid`` / ``holdout_fraction`` of the ridge fit.
        ground_truth: ``kind``, ``bands`` (the lights' bands too; at least the largest tested), ``num_rays``,
            ``seed`` (not the training or full-PRT seed) and ``resolution`` of the anti-aliased reference of
            ``error_filtered`` (default the largest tested; every tested resolution must divide it). The bakes
            are also rendered at every tested resolution for the main error.
        evaluation: held-out shapes (``distances``, ``per_distance``, ``seed``, ``coefficients`` they vary,
            ``"all"`` by default), ``lights`` (presets) and ``error`` (``"mean"`` or ``"max"`` over the
            lights, or a light name: the error the front and the rules use).
        camera: ``distance`` (mm) and ``margin`` (field of view / the region's extent) of the frontal camera.
        knobs: the values tried per knob (see :data:`DEFAULTS`; an empty list skips a knob):
            ``full_prt_rays``, ``full_prt_bands`` and ``full_prt_kinds`` (full PRT bakes with
            ``full_prt_knob_rays`` rays), ``training_rays``, ``bands``, ``kinds``, ``coefficients`` (counts
            ``P``: the first ``ceil(P/2)`` shape and ``P//2`` expression components; ``"all"``; or explicit
            specs), ``training_sizes``, ``ridges`` (fixed ridge weights instead of the held-out choice from
            ``training.ridge_grid``), ``per_pixel``, ``resolutions``, ``dtypes``, ``references`` (``local``,
            ``full_prt_ground_truth_settings``).
        timing: ``repeats``, ``warmup``, ``min_time``, ``clock`` (``cpu``: process CPU time, robust on a
            shared machine; ``wall``), ``rebake_every`` (full PRT fitting), ``fit_iterations`` (time them),
            ``bake_repeats`` (median of this many bakes of the mean shape per training setting, after a
            warm-up).
        recommend_options: ``frame_budget_ms``, ``error_tolerance`` (%), ``ground_truth_budget_s``,
            ``error_tie`` and ``resolution`` (the output size the overall picks must have: ``"baseline"``, a
            number, or ``None`` for any; see :func:`recommend`).
        workers: ray-casting processes for the training sets and ground truth (timed bakes use one).
        progress: progress bars.

    Returns:
        The flat metrics dict written to ``metrics.json`` (headline keys; every row's numbers are in
        ``pareto.csv``), plus ``"rows"`` (the table as dicts), ``"recommendations"`` (:func:`recommend`) and
        ``"per_knob"`` (:func:`recommend_per_knob`). Also writes ``examples.png`` (the first held-out shape:
        ground truth, baseline, local, full PRT and their difference maps).
    """
    t_start = time.perf_counter()
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    base = _section("baseline", baseline)
    train_cfg = _section("training", training)
    gt = _section("ground_truth", ground_truth)
    ev = _section("evaluation", evaluation)
    cam_cfg = _section("camera", camera)
    kn = _section("knobs", knobs)
    tm = _section("timing", timing)
    rec = _section("recommend", recommend_options)
    clock = str(tm["clock"])

    base_dtype = _dtype(base["dtype"])
    base_kind, base_bands, base_res = str(base["kind"]), int(base["bands"]), int(base["resolution"])
    base_rays, base_n = int(base["num_rays"]), int(base["n"])
    gt_bands = int(gt["bands"])
    resolutions = sorted({base_res, *[int(r) for r in kn["resolutions"]]})
    gt_res = int(gt["resolution"] or max(resolutions))
    for r in resolutions:
        if gt_res % r:
            raise ValueError(f"ground_truth.resolution: {gt_res} px must be a multiple of every tested "
                             "resolution "
                             f"({resolutions}) so the ground truth can be box-filtered to it")
    all_bands = [base_bands, *[int(b) for b in kn["bands"]], *[int(b) for b in kn["full_prt_bands"]]]
    if max(all_bands) > gt_bands:
        raise ValueError(f"ground_truth.bands: {gt_bands} must be at least the largest tested band count "
                         f"({max(all_bands)}): the light is defined in the ground truth's bands")
    if ev["error"] not in ("mean", "max", *ev["lights"]):
        raise ValueError(f"evaluation.error: expected 'mean', 'max' or one of {list(ev['lights'])}, got "
                         f"{ev['error']!r}")

    vertex_index = model.region_indices(regions).cpu()
    mask = torch.zeros(model.num_vertices, dtype=torch.bool)
    mask[vertex_index] = True
    faces = model.faces.cpu()
    face_in_region = mask[faces].all(1)
    base_coeffs = _coefficients(base["coefficients"], model)
    eval_coeffs = _coefficients(ev["coefficients"], model)
    shapes = evaluation_shapes(model, eval_coeffs, distances=[float(d) for d in ev["distances"]],
                               per_distance=int(ev["per_distance"]), seed=int(ev["seed"]))
    num_shapes = int(shapes.distance.numel())
    lights64 = {name: light_preset(name, bands=gt_bands, dtype=torch.float64) for name in ev["lights"]}
    log.info("pareto: model %s, %d baked vertices, %d held-out shapes, ground truth %s %d bands %d "
             "rays at %d px",
             model.name, vertex_index.numel(), num_shapes, gt["kind"], gt_bands, gt["num_rays"], gt_res)

    # models, cameras and lights per dtype (the float64 variant runs everything in float64)
    models = {torch.float32: model if model.dtype == torch.float32
              else copy.deepcopy(model).to(torch.float32)}
    dtypes_used = {base_dtype, torch.float64, *[_dtype(d) for d in kn["dtypes"]]}
    for dt in dtypes_used:
        if dt not in models:
            models[dt] = copy.deepcopy(models[torch.float32]).to(dt)
    with torch.no_grad():
        region_mean = models[torch.float64].mean[vertex_index]
    extent = float((region_mean.amax(0) - region_mean.amin(0))[:2].max())
    cameras: dict = {}

    def cam(res: int, dt: torch.dtype):
        if (res, dt) not in cameras:
            cameras[(res, dt)] = framing_camera(region_mean.to(dt), res, distance=float(cam_cfg["distance"]),
                                              field_of_view_mm=float(cam_cfg["margin"]) * extent)
        return cameras[(res, dt)]

    def light(name: str, bands: int, dt: torch.dtype) -> torch.Tensor:
        return lights64[name][: bands * bands].to(dt)  # truncation = the same preset in fewer bands

    def coeffs_of(i: int, dt: torch.dtype):
        return shapes.shape[i : i + 1].to(dt), shapes.expression[i : i + 1].to(dt)

    steps = tqdm(total=6, desc="pareto", disable=not progress)

    # ---------------------------------------------------------------- 1. ground truth (cached bakes)
    gt_bake = {"num_rays": int(gt["num_rays"]), "seed": int(gt["seed"]), "workers": workers}
    gt_transfers, gt_bake_s = cached_reference_transfers(model, shapes, gt_bands, str(gt["kind"]),
                                                         vertex_index, gt_bake, cache_dir, progress)
    m64 = models[torch.float64]
    gt_renders: dict[int, tuple[list, list]] = {}

    def render_ground_truth(res: int):
        """Ground-truth images ``[{light: (res, res, 3)}]`` and baked-region pixel masks, one per shape."""
        if res not in gt_renders:
            images, regions = [], []
            for i in range(num_shapes):
                s, e = coeffs_of(i, torch.float64)
                with torch.no_grad():
                    verts = m64(s, e)
                    imgs = {}
                    for lname in ev["lights"]:
                        out = render(verts, m64.faces, m64.albedo_mean, lights64[lname],
                                     cam(res, torch.float64),
                                     shading="full_prt", transfer=gt_transfers[i][None],
                                     transfer_vertices=vertex_index, per_pixel=True)
                        imgs[lname] = out.image[0]
                tri = out.fragments.triangle_id[0]
                regions.append((tri >= 0) & face_in_region[tri.clamp(min=0)])
                images.append(imgs)
            gt_renders[res] = (images, regions)
        return gt_renders[res]

    filtered_cache: dict[int, tuple[list, list]] = {}

    def reference(res: int):
        """The ground truth rendered at ``res`` (the same pixel centres as the image it is compared with)."""
        return render_ground_truth(res)

    def reference_filtered(res: int):
        """The ground truth at ``gt_res`` box-filtered to ``res`` (the ideal anti-aliased image) and the
        pixels
        whose whole footprint lies in the baked region."""
        if res not in filtered_cache:
            images, regions = render_ground_truth(gt_res)
            imgs = [{k: box_downsample(v, res) for k, v in d.items()} for d in images]
            masks = [box_downsample(r.double(), res) >= 1.0 - 1e-12 for r in regions]
            filtered_cache[res] = (imgs, masks)
        return filtered_cache[res]

    render_ground_truth(gt_res)
    steps.update()

    # ---------------------------------------------------------------- 2. training sets and fits
    sample_opts = {k: v for k, v in train_cfg.items() if k not in ("ridge_grid", "holdout_fraction")}
    for key, size in (("random_shape", model.num_shape), ("random_expression", model.num_expression)):
        if sample_opts.get(key) == "all":
            sample_opts[key] = size
    ridge_grid = [float(r) for r in train_cfg["ridge_grid"]]
    sets: dict[tuple, Any] = {}

    def training_set(kind: str, bands: int, rays: int):
        key = (kind, bands, rays)
        if key not in sets:
            opts = dict(bands=bands, kind=kind, num_rays=rays, n=base_n, **sample_opts, vertex_mask=mask)
            sets[key] = bake_training_set(model, training_set_dir(cache_dir, model, opts), workers=workers,
                                          progress=progress, **opts)
        return sets[key]

    per_shape_bake: dict[tuple, float] = {}

    def bake_seconds_per_shape(kind: str, bands: int, rays: int) -> float:
        key = (kind, bands, rays)
        if key not in per_shape_bake:
            with torch.no_grad():
                mean_verts = model.mean.detach().cpu()
            stats = time_round_robin({"bake": lambda: bake_transfer(
                mean_verts, faces, bands=bands, kind=kind, num_rays=rays, vertex_mask=mask, workers=1,
                progress=False)}, repeats=int(tm["bake_repeats"]), warmup=1, clock=clock)
            per_shape_bake[key] = stats["bake"].median
        return per_shape_bake[key]

    def fit(kind: str, bands: int, rays: int, coefficients, n: int, source_bands: int | None = None,
            ridge: float | None = None):
        source_bands = source_bands or bands
        ts = training_set(kind, source_bands, rays)
        nv = int(ts.num_vertices)
        grid = ridge_grid if ridge is None else [float(ridge)]  # a fixed ridge: no held-out selection
        n_val = max(1, int(round(float(train_cfg["holdout_fraction"]) * n))) if len(grid) > 1 else 0

        def batches(rng):
            return _truncated(training_batches(ts, coefficients, rng), nv, kind, source_bands, bands)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # rank messages of tiny prefixes are expected and logged below
            secs, result = time_once(lambda: fit_ridge(
                batches(range(n - n_val)), ridge=grid if n_val else grid[:1],
                validation=batches(range(n - n_val, n)) if n_val else None), clock)
        for msg in result.report.get("warnings", []):
            log.info("fit %s %d bands n=%d P=%d: %s", kind, bands, n, len(coefficients), msg)
        module = result.to_module(bands, kind, coefficients, vertex_index=ts.vertex_index,
                                  model_hash=model.model_hash())
        offline = {"training_shapes": n, "bake_s_per_shape": bake_seconds_per_shape(kind, bands, rays),
                   "fit_s": secs, "ridge": result.ridge}
        offline["offline_s"] = n * offline["bake_s_per_shape"] + secs
        return module, offline

    def momo(knob, setting, *, kind=base_kind, bands=base_bands, rays=base_rays, coefficients=base_coeffs,
             n=base_n, per_pixel=bool(base["per_pixel"]), resolution=base_res, dtype=base_dtype,
             module=None, offline=None, timed_as=None, ridge=None) -> _Variant:
        if module is None:
            source = base_bands if (kind == base_kind and rays == base_rays and bands < base_bands) else None
            module, offline = fit(kind, bands, rays, coefficients, n, source, ridge)
        if dtype != module.dtype:
            module = copy.deepcopy(module).to(dtype)
        return _Variant(knob, setting, MOMO, kind, bands, per_pixel, resolution, dtype, module=module,
                        offline=dict(offline or {}), timed_as=timed_as)

    variants: list[_Variant] = []
    pp_name = {True: "per-pixel", False: "per-vertex"}
    base_v = momo(BASELINE,
                  f"{MOMO}: {base_kind}, {base_bands} bands, {_coefficient_label(base_coeffs)} driving "
                  "coefficients, "
                  f"{pp_name[bool(base['per_pixel'])]}, {base_res} px, {base['dtype']}, "
                  f"{base_n} shapes x {base_rays} rays")
    variants.append(base_v)
    base_name = base_v.name
    fit_bar = tqdm(desc="fits", disable=not progress, leave=False)
    for n in kn["training_sizes"]:
        n = int(n)
        if n == base_n:
            continue
        if n > base_n:
            warnings.warn(f"knobs.training_sizes: {n} exceeds the baseline training set ({base_n} "
                          "shapes); skipped", stacklevel=2)
            continue
        variants.append(momo("training shapes", str(n), n=n, timed_as=base_name))
        fit_bar.update()
    for r in kn.get("ridges") or []:
        variants.append(momo("ridge weight", f"{float(r):g}", ridge=float(r), timed_as=base_name))
        fit_bar.update()
    for rays in kn["training_rays"]:
        if int(rays) != base_rays:
            variants.append(momo("bake rays (training)", str(int(rays)), rays=int(rays), timed_as=base_name))
            fit_bar.update()
    for spec in kn["coefficients"] or []:
        c = _coefficients(spec, model)
        if c != base_coeffs:
            label = _coefficient_label(c) if spec != "all" else f"all: {_coefficient_label(c)}"
            variants.append(momo("driving coefficients", label, coefficients=c))
            fit_bar.update()
    for kind in kn["kinds"]:
        if kind != base_kind:
            variants.append(momo("transfer kind", str(kind), kind=str(kind)))
            fit_bar.update()
    for b in sorted({int(b) for b in kn["bands"]} - {base_bands}):
        variants.append(momo("SH bands", str(b), bands=b))
        fit_bar.update()
    fit_bar.close()
    for pp in kn["per_pixel"]:
        if bool(pp) != bool(base["per_pixel"]):
            variants.append(momo("shading", pp_name[bool(pp)], per_pixel=bool(pp), module=base_v.module,
                                 offline=base_v.offline))
    for r in kn["resolutions"]:
        if int(r) != base_res:
            variants.append(momo("resolution", f"{int(r)} px", resolution=int(r), module=base_v.module,
                                 offline=base_v.offline))
    for d in kn["dtypes"]:
        if _dtype(d) != base_dtype:
            variants.append(momo("precision", str(d), dtype=_dtype(d), module=base_v.module,
                                 offline=base_v.offline))
    refs = list(kn["references"] or [])
    if "local" in refs:
        variants.append(_Variant(REFERENCE, "local (no shadows)", LOCAL, "none", base_bands,
                                 bool(base["per_pixel"]), base_res, base_dtype))
    def full_spec(kind=base_kind, bands=base_bands, rays=int(kn["full_prt_knob_rays"])):
        return {"kind": str(kind), "bands": int(bands), "num_rays": int(rays), "seed": 0}

    knob_rays = int(kn["full_prt_knob_rays"])
    full_specs = [("bake rays (full PRT)", f"{int(r)}", full_spec(rays=int(r))) for r in kn["full_prt_rays"]]
    full_knobs = []
    for b in sorted({int(b) for b in kn["full_prt_bands"]} - {base_bands}):
        full_knobs.append(("SH bands (full PRT)", str(b), full_spec(bands=b)))
    for kind in kn["full_prt_kinds"]:
        if kind != base_kind:
            full_knobs.append(("transfer kind (full PRT)", str(kind), full_spec(kind=kind)))
    if full_knobs and knob_rays not in [int(r) for r in kn["full_prt_rays"]]:
        full_specs.append(("bake rays (full PRT)", str(knob_rays), full_spec()))
    full_specs += full_knobs
    if "full_prt_ground_truth_settings" in refs:
        full_specs.append((REFERENCE,
                           (f"full PRT with the ground truth's settings ({gt['kind']}, {gt_bands} bands, "
                                      f"{int(gt['num_rays'])} rays, another seed)"),
                           {"kind": str(gt["kind"]), "bands": gt_bands, "num_rays": int(gt["num_rays"]),
                            "seed": 0}))
    unknown = set(refs) - {"local", "full_prt_ground_truth_settings"}
    if unknown:
        raise ValueError(f"knobs.references: unknown {sorted(unknown)}; expected 'local', "
                         "'full_prt_ground_truth_settings'")
    for knob, setting, spec in full_specs:
        variants.append(_Variant(knob, setting, FULL, spec["kind"], spec["bands"], bool(base["per_pixel"]),
                                 base_res, base_dtype, bake=spec))
    momo_knobs = list(dict.fromkeys(v.knob for v in variants if v.pipeline == MOMO and v.knob != BASELINE))
    base_v.baseline_of = momo_knobs
    for v in variants:
        if v.knob == "bake rays (full PRT)" and v.setting == str(knob_rays):
            v.baseline_of = list(dict.fromkeys(k for k, _, _ in full_knobs))
    steps.update()

    # --------------------------------------------------------------- 3. full PRT bakes of the held-out shapes
    full = [v for v in variants if v.pipeline == FULL]
    bar = tqdm(total=len(full) * num_shapes, desc="full PRT bakes", disable=not progress, leave=False)
    for v in full:
        for i in range(num_shapes):
            with torch.no_grad():
                s, e = coeffs_of(i, torch.float32)
                verts = models[torch.float32](s, e)[0].cpu()
                normals = models[torch.float32].vertex_normals(verts)
            secs, res = time_once(lambda verts=verts, normals=normals, b=v.bake: bake_transfer(
                verts, faces, normals=normals, bands=b["bands"], kind=b["kind"], num_rays=b["num_rays"],
                seed=b["seed"], vertex_mask=mask, workers=1, progress=False), clock)
            v.transfers.append(res.transfer)
            v.bake_seconds.append(secs)
            bar.update()
    bar.close()
    steps.update()

    # ---------------------------------------------------------------- 4. errors against the ground truth
    def shade(v: _Variant, i: int, light_t: torch.Tensor, shape, expr, camera, albedo=None):
        mdl = models[v.dtype]
        verts = mdl(shape, expr)
        normals = mdl.vertex_normals(verts)
        kw: dict[str, Any] = {"per_pixel": v.per_pixel, "normals": normals}
        if v.pipeline == MOMO:
            kw.update(shading="momo_prt", transfer=v.module,
                      theta=v.module.theta_from_coefficients(shape, expr))
        elif v.pipeline == FULL:
            kw.update(shading="full_prt", transfer=v.transfers[i][None].to(v.dtype),
                      transfer_vertices=vertex_index)
        return render(verts, mdl.faces, mdl.albedo_mean if albedo is None else albedo, light_t, camera,
                      **kw).image[0]

    errors: dict[str, dict[str, float]] = {}
    first_light = next(iter(ev["lights"]))
    example_names = [base_v.name] + [v.name for v in variants if v.pipeline == LOCAL] + \
        [v.name for v in variants if v.pipeline == FULL and v.knob == "bake rays (full PRT)"][-1:]
    examples: dict[str, torch.Tensor] = {}
    bar = tqdm(total=len(variants), desc="errors", disable=not progress, leave=False)
    filtered_errors: dict[str, dict[str, float]] = {}
    for v in variants:
        refs_r, masks_r = reference(v.resolution)
        refs_f, masks_f = reference_filtered(v.resolution)
        per_light: dict[str, list[float]] = {name: [] for name in ev["lights"]}
        per_light_f: dict[str, list[float]] = {name: [] for name in ev["lights"]}
        for i in range(num_shapes):
            s, e = coeffs_of(i, v.dtype)
            for lname in ev["lights"]:
                with torch.no_grad():
                    img = shade(v, i, light(lname, v.bands, v.dtype), s, e, cam(v.resolution, v.dtype))
                per_light[lname].append(masked_rms(img, refs_r[i][lname], masks_r[i]))
                per_light_f[lname].append(masked_rms(img, refs_f[i][lname], masks_f[i]))
                if i == 0 and lname == first_light and v.name in example_names:
                    label = ("MoMo-PRT (baseline)" if v.knob == BASELINE else "local" if v.pipeline == LOCAL
                             else f"full PRT, {v.setting} rays")
                    examples[label] = img.double()
        errors[v.name] = {lname: 100.0 * _nanmean(vals) for lname, vals in per_light.items()}
        filtered_errors[v.name] = {lname: 100.0 * _nanmean(vals) for lname, vals in per_light_f.items()}
        bar.update()
    bar.close()
    steps.update()

    # ---------------------------------------------------------------- 5. timing, round robin
    timed = [v for v in variants if v.timed_as is None]

    def frame_fn(v: _Variant) -> Callable[[], object]:
        s, e = coeffs_of(0, v.dtype)
        lt, camera = light(first_light, v.bands, v.dtype), cam(v.resolution, v.dtype)

        def frame():
            with torch.no_grad():
                return shade(v, 0, lt, s, e, camera)
        return frame

    def fit_fn(v: _Variant) -> Callable[[], object]:
        mdl = models[v.dtype]
        s0, e0 = coeffs_of(0, v.dtype)
        shape = s0.clone().requires_grad_(True)
        expr = e0.clone().requires_grad_(True)
        color = torch.zeros(1, mdl.num_color, dtype=v.dtype, requires_grad=mdl.num_color > 0)
        lt = light(first_light, v.bands, v.dtype).clone().requires_grad_(True)
        aa = torch.zeros(1, 3, dtype=v.dtype, requires_grad=True)
        tr = torch.zeros(1, 3, dtype=v.dtype, requires_grad=True)
        target = reference(v.resolution)[0][0][first_light].to(v.dtype)
        camera = cam(v.resolution, v.dtype)
        leaves = [p for p in (shape, expr, color, lt, aa, tr) if p.requires_grad]

        def step():
            albedo = mdl.albedo(color)[0] if mdl.num_color else None
            img = shade(v, 0, lt, shape, expr, camera.with_pose(aa, tr), albedo)
            loss = (img - target).square().mean()
            loss.backward()
            for p in leaves:
                p.grad = None
            return loss
        return step

    reps = {"repeats": int(tm["repeats"]), "warmup": int(tm["warmup"]), "min_time": float(tm["min_time"]),
            "clock": clock}
    frame_stats = time_round_robin({v.name: frame_fn(v) for v in timed}, **reps)
    fit_stats = time_round_robin({v.name: fit_fn(v) for v in timed}, **reps) if tm["fit_iterations"] else {}
    steps.update()

    # ---------------------------------------------------------------- 6. rows, front, picks, outputs
    agg = str(ev["error"])
    rows: list[dict] = []
    for v in variants:
        src = v.timed_as or v.name
        frame_ms = 1e3 * frame_stats[src].median
        fit_ms = 1e3 * fit_stats[src].median if src in fit_stats else float("nan")
        bake_ms = 1e3 * _median(v.bake_seconds) if v.bake_seconds else 0.0
        err = errors[v.name]
        vals = list(err.values())
        vals_f = list(filtered_errors[v.name].values())
        row = {
            "knob": v.knob, "setting": v.setting, "pipeline": v.pipeline, "kind": v.kind, "bands": v.bands,
            "per_pixel": v.per_pixel, "resolution": v.resolution, "dtype": str(v.dtype).replace("torch.", ""),
            "driving_coefficients": v.module.num_params if v.module is not None else "",
            "frame_ms": frame_ms + bake_ms, "render_ms": frame_ms, "bake_ms": bake_ms,
            "fit_ms": fit_ms + bake_ms / max(int(tm["rebake_every"]), 1),
            "frame_q1_ms": 1e3 * frame_stats[src].q1 + bake_ms,
            "frame_q3_ms": 1e3 * frame_stats[src].q3 + bake_ms,
            "time_note": ("same per-frame work as the baseline (the knob changes the offline cost only)"
                          if v.timed_as else "bake of the shape + render" if v.pipeline == FULL
                          else "measured"),
            "training_shapes": v.offline.get("training_shapes", ""),
            "offline_bake_s_per_shape": v.offline.get("bake_s_per_shape", float("nan")),
            "offline_fit_s": v.offline.get("fit_s", float("nan")),
            "offline_s": v.offline.get("offline_s", float("nan")),
            "ridge": v.offline.get("ridge", ""),
            "baseline_of": list(v.baseline_of),
            **{f"error_{k}": val for k, val in err.items()},
            "error": (sum(vals) / len(vals)) if agg == "mean" else max(vals) if agg == "max" else err[agg],
            **{f"filtered_{k}": val for k, val in filtered_errors[v.name].items()},
            "error_filtered": ((sum(vals_f) / len(vals_f)) if agg == "mean" else max(vals_f) if agg == "max"
                               else filtered_errors[v.name][agg]),
        }
        rows.append(row)
    front = pareto_front([r["frame_ms"] for r in rows], [r["error"] for r in rows])
    fit_front = pareto_front([r["fit_ms"] for r in rows],
                             [r["error"] for r in rows]) if tm["fit_iterations"] \
        else [False] * len(rows)
    for r, f, ff in zip(rows, front, fit_front):
        r["pareto"] = bool(f)
        r["pareto_fit"] = bool(ff)
    rules = {k: float(rec[k])
             for k in ("frame_budget_ms", "error_tolerance", "ground_truth_budget_s", "error_tie")}
    pick_res = base_res if rec["resolution"] == "baseline" else None if rec["resolution"] is None \
        else int(rec["resolution"])
    picks = recommend(rows, **rules, resolution=pick_res)
    per_knob = recommend_per_knob(rows, **rules)
    setup = {
        "model": model.name, "model_hash": model.model_hash(), "baked_vertices": int(vertex_index.numel()),
        "held_out_shapes": num_shapes, "distances": list(ev["distances"]), "lights": list(ev["lights"]),
        "error": agg, "gt": {**{k: gt[k] for k in ("kind", "num_rays", "seed")}, "bands": gt_bands,
                             "resolution": gt_res, "bake_s_per_shape": gt_bake_s},
        "clock": clock, "repeats": int(tm["repeats"]), "threads": torch.get_num_threads(), "workers": workers,
        "rebake_every": int(tm["rebake_every"]), "rules": _rules(**rules), **rules,
        "pick_resolution": pick_res, "full_prt_knob_rays": knob_rays,
    }
    write_outputs(rows, picks, per_knob, setup, output_dir)
    _plot_examples(examples, *[x[0] for x in reference(base_res)], first_light, output_dir / "examples.png")
    metrics = _flat_metrics(rows, picks, setup, time.perf_counter() - t_start)
    (output_dir / "metrics.json").write_text(json.dumps(metrics, indent=1, default=str))
    steps.update()
    steps.close()
    log.info("wrote %s (%d settings, %.0f s)", output_dir, len(rows), metrics["runtime_s"])
    return {**metrics, "rows": rows, "recommendations": picks, "per_knob": per_knob}


def _median(xs: Sequence[float]) -> float:
    s = sorted(xs)
    n = len(s)
    return float("nan") if not n else s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def _nanmean(xs: Sequence[float]) -> float:
    ok = [x for x in xs if math.isfinite(x)]
    return sum(ok) / len(ok) if ok else float("nan")


def _flat_metrics(rows: list[dict], picks: dict, setup: dict, runtime: float) -> dict:
    """Headline numbers under flat keys (for a collector that gathers metrics.json from every run)."""
    import numpy as np

    m: dict[str, Any] = {
        "experiment": "pareto", "model": setup["model"], "model_hash": setup["model_hash"],
        "baked_vertices": setup["baked_vertices"], "held_out_shapes": setup["held_out_shapes"],
        "settings_measured": len(rows), "pareto_front_size": sum(r["pareto"] for r in rows),
        "pareto_front": "; ".join(_name(r) for r in rows if r["pareto"]),
        "gt_kind": setup["gt"]["kind"], "gt_bands": setup["gt"]["bands"], "gt_rays": setup["gt"]["num_rays"],
        "gt_resolution": setup["gt"]["resolution"], "gt_bake_s_per_shape": setup["gt"]["bake_s_per_shape"],
        "error_metric": setup["error"], "clock": setup["clock"], "threads": setup["threads"],
        "frame_budget_ms": setup["frame_budget_ms"], "error_tolerance_percent": setup["error_tolerance"],
        "ground_truth_budget_s": setup["ground_truth_budget_s"], "torch": torch.__version__,
        "numpy": np.__version__, "python": platform.python_version(), "runtime_s": runtime,
    }
    for r in rows:
        key = "baseline" if r["knob"] == BASELINE else f"{_slug(r['knob'])}/{_slug(r['setting'])}"
        for col in ("frame_ms", "fit_ms", "error", *[c for c in r if c.startswith("error_")], "offline_s"):
            if _finite(r.get(col)):
                m[f"{key}/{col}"] = float(r[col])
    for use, p in picks.items():
        m[f"pick_{use}"] = p["name"] if p["name"] is not None else "none"
        m[f"pick_{use}_message"] = p["message"]
        if p["pick"] is not None:
            m[f"pick_{use}_error"] = float(p["pick"]["error"])
            m[f"pick_{use}_frame_ms"] = float(p["pick"]["frame_ms"])
    return m


# ============================================================================================ outputs
def _fmt(x: Any, digits: int = 3) -> str:
    if not _finite(x):
        return "-"
    x = float(x)
    return f"{x:.{digits}g}" if abs(x) < 10 ** digits else f"{x:.0f}"


def _offline(r: Mapping) -> str:
    if not _finite(r.get("offline_s")):
        return "-"
    return (f"{r['training_shapes']} x {_fmt(r['offline_bake_s_per_shape'])} s bake + "
            f"{_fmt(r['offline_fit_s'])} s fit"
            f" = {_fmt(r['offline_s'])} s")


def write_outputs(rows: list[dict], picks: dict, per_knob: dict, setup: dict, output_dir: str | Path) -> None:
    """``pareto.csv``, ``pareto.md``, ``pareto.png`` and ``recommendations.md``."""
    output_dir = Path(output_dir)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(output_dir / "pareto.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows([{k: "; ".join(v) if isinstance(v, list) else v for k, v in r.items()} for r in rows])
    lights = [c[len("error_"):] for c in keys if c.startswith("error_") and c != "error_filtered"]
    gt = setup["gt"]
    intro = [
        f"# Speed against error: {setup['model']} ({setup['baked_vertices']} baked vertices)", "",
        (f"Ground truth: full PRT, {gt['kind']} transfer, {gt['bands']} bands (the lights' bands), "
         f"{gt['num_rays']} rays "
        f"(seed {gt['seed']}), float64, per-pixel, rendered at every tested resolution. Error: RMS over "
        "the baked "
        "region's pixels and RGB of the linear radiance difference, % of white, mean over "
        f"{setup['held_out_shapes']} "
        f"held-out shapes (distances {setup['distances']}), against the ground truth rendered at the "
        "image's own "
        f"resolution (same pixel centres: shading error only); 'error' = {setup['error']} over the "
        "lights. 'vs "
        f"anti-aliased': against the {gt['resolution']}-px ground truth box-filtered to the image's "
        "resolution, over "
        "pixels whose whole footprint is in the region (adds what a coarser pixel grid misses). "
        "Times: median "
        f"{setup['clock']} time over {setup['repeats']} round-robin repeats, {setup['threads']} torch "
        "thread(s); full PRT "
        f"adds its bake of the shape (one process) to every frame and a 1/{setup['rebake_every']} of "
        "it to every "
        f"fitting iteration. 'Pareto' = not beaten in both frame time and error by any other row."), "",
    ]
    head = ("| knob | setting | pipeline | frame [ms] | fit iteration [ms] | offline cost | "
            + " | ".join(f"error {lt} [%]" for lt in lights) + " | error [%] | vs anti-aliased [%] | "
                                                               "Pareto front |")
    lines = intro + [head, "|" + " --- |" * (9 + len(lights))]
    for r in rows:
        lines.append(f"| {r['knob']} | {r['setting']} | {r['pipeline']} | {_fmt(r['frame_ms'])} | "
                     f"{_fmt(r['fit_ms'])} | "
                     f"{_offline(r)} | " + " | ".join(_fmt(r[f'error_{lt}']) for lt in lights)
                     + f" | {_fmt(r['error'])} | {_fmt(r.get('error_filtered'))} | "
                       f"{'yes' if r['pareto'] else 'no'} |")
    (output_dir / "pareto.md").write_text("\n".join(lines) + "\n")
    (output_dir / "recommendations.md").write_text(_recommendations_md(rows, picks, per_knob, setup))
    plot_pareto(rows, output_dir / "pareto.png", frame_budget_ms=setup["frame_budget_ms"],
                error_tolerance=setup["error_tolerance"], title=f"{setup['model']}: speed against error")


def _recommendations_md(rows, picks, per_knob, setup) -> str:
    names = {"interactive": "interactive rendering", "fitting": "fitting (analysis by synthesis)",
             "ground_truth": "ground truth"}
    lines = ["# Which settings to pick", "",
             ("Derived from the measured table (pareto.md) by these rules; error = "
             f"{setup['error']} over the lights, % of white, against the ground truth."), "",
             "| use case | rule | pick | frame [ms] | fit iteration [ms] | error [%] | offline cost |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for use, p in picks.items():
        r = p["pick"]
        if r is None:
            lines.append(f"| {names[use]} | {p['rule']} | none: {p['message']} | - | - | - | - |")
        else:
            lines.append(f"| {names[use]} | {p['rule']} | {p['name']} | {_fmt(r['frame_ms'])} | "
                         f"{_fmt(r['fit_ms'])} | "
                         f"{_fmt(r['error'])} | {_offline(r)} |")
    lines += ["", "## Per knob (the others at the baseline)", "",
              ("The same rules (without the resolution restriction) applied to each knob's rows and the "
               "row holding "
              "the knob's baseline value (the MoMo-PRT baseline; for the full-PRT knobs the full "
              "PRT row with "
              f"{setup.get('full_prt_knob_rays', '')} rays); the picks of different knobs were not "
              "measured together."), "",
              "| knob | " + " | ".join(names[u] for u in USE_CASES) + " |",
              "| --- |" + " --- |" * len(USE_CASES)]
    base = next((r for r in rows if r["knob"] == BASELINE), None)
    for knob, p in per_knob.items():
        cells = []
        for u in USE_CASES:
            val = p[u]
            if val == BASELINE:
                cells.append("baseline value")
            else:
                cells.append(str(val))
        lines.append(f"| {knob} | " + " | ".join(cells) + " |")
    if base is not None:
        lines += ["", f"Baseline: {base['setting']}."]
    return "\n".join(lines) + "\n"


def _plot_examples(images: dict[str, torch.Tensor], reference: dict[str, torch.Tensor], mask: torch.Tensor,
                   light_name: str, path: Path) -> Path:
    """The first held-out shape under the first light: ground truth and a few settings (sRGB), and each
    one's RGB difference norm to the ground truth over the compared pixels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = reference[light_name]
    shown = {"ground truth": ref, **{k: v for k, v in images.items() if v.shape == ref.shape}}
    fig, axes = plt.subplots(2, len(shown), figsize=(3.0 * len(shown), 6.2), squeeze=False)
    for j, (name, img) in enumerate(shown.items()):
        axes[0][j].imshow(linear_to_srgb(img.clamp(0, 1)).numpy())
        axes[0][j].set_title(name if len(name) < 40 else name[:38] + "...", fontsize=7)
        diff = ((img - ref).norm(dim=-1) * mask).numpy()
        im = axes[1][j].imshow(diff, cmap="inferno", vmin=0, vmax=0.05)
        axes[1][j].set_title(f"|difference| (RMS {100 * masked_rms(img, ref, mask):.2f} %)", fontsize=7)
        for ax in (axes[0][j], axes[1][j]):
            ax.axis("off")
    fig.colorbar(im, ax=axes[1].tolist(), fraction=0.02, label="RGB difference norm (linear)")
    fig.suptitle(f"held-out shape 0, {light_name} light", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_pareto(rows: list[dict], path: str | Path, *, frame_budget_ms: float | None = None,
                error_tolerance: float | None = None, title: str = "") -> Path:
    """Error against time per frame and per fitting iteration (log axes), one marker and colour per knob, the
    Pareto front as a step line, the frame budget and the error tolerance as dotted lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    knobs = list(dict.fromkeys(r["knob"] for r in rows))
    markers = "o^sDv<>pP*XhH8d"
    colours = ["#000000", "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
               "#7f7f7f",
               "#bcbd22", "#17becf", "#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e"]
    panels = [("frame_ms", "pareto", "time per frame [ms]")]
    if any(_finite(r.get("fit_ms")) for r in rows):
        panels.append(("fit_ms", "pareto_fit", "time per fitting iteration (fwd + bwd) [ms]"))
    fig, axes = plt.subplots(1, len(panels), figsize=(7.2 * len(panels), 5.6), squeeze=False)
    for ax, (tkey, fkey, label) in zip(axes[0], panels):
        for j, knob in enumerate(knobs):
            sel = [r for r in rows if r["knob"] == knob and _finite(r.get(tkey)) and _finite(r.get("error"))]
            if not sel:
                continue
            ax.scatter([r[tkey] for r in sel], [max(r["error"], 1e-6) for r in sel],
                       marker=markers[j % len(markers)],
                       color=colours[j % len(colours)], s=70 if knob == BASELINE else 36, label=knob,
                       zorder=3)
            for r in sel:
                text = ("baseline" if knob == BASELINE else
                        "local" if r.get("pipeline") == LOCAL else "full PRT, GT settings"
                        if knob == REFERENCE
                        else str(r["setting"]).split(" (")[0][:28])
                ax.annotate(text, (r[tkey], max(r["error"], 1e-6)), fontsize=6.5, xytext=(3, 3),
                            textcoords="offset points")
        pts = sorted((r[tkey], r["error"]) for r in rows if r.get(fkey) and _finite(r.get(tkey)))
        if pts:
            xs, ys = zip(*pts)
            ax.step(xs, [max(y, 1e-6) for y in ys], where="post", color="k", ls="--", lw=1,
                    label="Pareto front", zorder=2)
        if frame_budget_ms and tkey == "frame_ms":
            ax.axvline(frame_budget_ms, color="grey", ls=":", lw=1)
            ax.text(frame_budget_ms, ax.get_ylim()[1], f" {frame_budget_ms:g} ms", fontsize=7, color="grey",
                    va="top")
        if error_tolerance:
            ax.axhline(error_tolerance, color="grey", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("image error vs ground truth [% of white]")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
