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
import functools
import json
import logging
import math
import platform
import re
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Optional

import torch
from tqdm.auto import tqdm

from ..checks import ShapeError, coerce_settings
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
    "SECTIONS",
    "USE_CASES",
    "BaselineSettings",
    "CameraSettings",
    "EvaluationSettings",
    "GroundTruthSettings",
    "KnobSettings",
    "ParetoSettings",
    "RecommendSettings",
    "TimingSettings",
    "TrainingSettings",
    "bake_full_prt",
    "box_downsample",
    "measure_errors",
    "momo_prt_variants",
    "pareto_front",
    "plot_pareto",
    "recommend",
    "recommend_per_knob",
    "reference_variants",
    "run_pareto",
    "time_variants",
    "write_outputs",
]

MOMO, LOCAL, FULL = "MoMo-PRT", "local", "full PRT"
BASELINE = "baseline"
REFERENCE = "reference"



#: Use cases of :func:`recommend`.
USE_CASES = ("interactive", "fitting", "ground_truth")

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


# ============================================================================================ settings
# typing.Optional, not "X | None": OmegaConf's structured configs read these annotations at runtime.
@dataclass
class BaselineSettings:
    """The setting every knob varies from (the library's defaults)."""

    kind: str = "matrix"
    bands: int = 3
    coefficients: Any = None      # driving coefficients; None = the paper's first 3 shape + 3 expression
    per_pixel: bool = True
    resolution: int = 256
    dtype: str = "float32"
    num_rays: int = 512           # rays per vertex of the training bakes (scripts/train.py's default)
    n: int = 128                  # training shapes (scripts/train.py's default)


@dataclass
class TrainingSettings:
    """Training-set options (:func:`~momoprt_torch.prt.bake_training_set`) and the ridge fit."""

    k: int = 3
    seed: int = 0
    shard_size: int = 16
    random_shape: Any = "all"          # components the random samples vary ("all": every one, so that
    random_expression: Any = "all"     # every driving-coefficient set can learn from them)
    ridge_grid: list[float] = field(default_factory=lambda: [0.0, 1e-6, 1e-4, 1e-2, 1.0])
    holdout_fraction: float = 0.2
    options: dict[str, Any] = field(default_factory=dict)  # further bake_training_set options


@dataclass
class GroundTruthSettings:
    """ONE ground truth: vector transfer with the lights' bands is exact for those band-limited lights."""

    kind: str = "vector"
    bands: int = 5                # bands of the lights too: the side light's lobe has energy above band 3
    num_rays: int = 4096
    seed: int = 7                 # independent of the training (0) and full-PRT (0) seeds
    # of error_filtered's anti-aliased reference: None = the largest tested, which every tested one divides
    resolution: Optional[int] = None  # noqa: UP045


@dataclass
class EvaluationSettings:
    """Held-out shapes, lights, and the error the front and the rules use."""

    distances: list[float] = field(default_factory=lambda: [0.5, 1.0, 1.5])
    per_distance: int = 2
    seed: int = 1000
    coefficients: Any = "all"     # which coefficients the held-out shapes vary
    lights: list[str] = field(default_factory=lambda: ["side", "ambient"])
    error: str = "mean"           # mean | max over the lights, or one light's name


@dataclass
class CameraSettings:
    """The frontal camera."""

    distance: float = 600.0       # mm
    margin: float = 1.05          # field of view / the baked region's extent


@dataclass
class KnobSettings:
    """The values tried per knob (an empty list skips a knob)."""

    full_prt_rays: list[int] = field(default_factory=lambda: [64, 256, 1024])
    full_prt_bands: list[int] = field(default_factory=lambda: [2, 3, 4, 5])
    full_prt_kinds: list[str] = field(default_factory=lambda: ["vector", "matrix"])
    full_prt_knob_rays: int = 1024    # rays of the full-PRT bands and kind knobs
    training_rays: list[int] = field(default_factory=lambda: [64, 256, 512])
    bands: list[int] = field(default_factory=lambda: [2, 3, 4])
    kinds: list[str] = field(default_factory=lambda: ["vector", "matrix"])
    # P: the first ceil(P/2) shape + P//2 expression components; "all": every one; or explicit specs
    coefficients: list[Any] = field(default_factory=lambda: [2, 6, 12, "all"])
    training_sizes: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    # fixed ridge weights (the baseline picks one from training.ridge_grid on held-out shapes)
    ridges: list[float] = field(default_factory=lambda: [0.0, 1e-2, 100.0])
    per_pixel: list[bool] = field(default_factory=lambda: [False, True])
    resolutions: list[int] = field(default_factory=lambda: [128, 256, 512])
    dtypes: list[str] = field(default_factory=lambda: ["float32", "float64"])
    references: list[str] = field(
        default_factory=lambda: ["local", "full_prt_ground_truth_settings"])


@dataclass
class TimingSettings:
    """Round-robin timing."""

    repeats: int = 15             # timed rounds (median reported) after warmup rounds
    warmup: int = 2
    min_time: float = 0.0
    clock: str = "cpu"            # cpu (process CPU time: robust to other jobs) | wall
    rebake_every: int = 10        # full PRT fitting re-bakes every 10 iterations (the fitter's default)
    fit_iterations: bool = True
    bake_repeats: int = 3         # offline cost: median of this many bakes of the mean shape (after warm-up)


@dataclass
class RecommendSettings:
    """The rules that turn the table into recommendations (see :func:`recommend`)."""

    frame_budget_ms: float = 33.0       # interactive: lowest error within this frame time
    error_tolerance: float = 1.0        # fitting: fastest iteration with error <= this (% of white)
    ground_truth_budget_s: float = 60.0  # ground truth: lowest error within this time per frame
    error_tie: float = 0.02             # errors within 2 % of the lowest count as equal: the faster wins
    resolution: Any = "baseline"        # output size the overall picks must have (baseline | px | None)


#: ``{section: dataclass}`` of :class:`ParetoSettings`
SECTIONS = {"baseline": BaselineSettings, "training": TrainingSettings, "ground_truth": GroundTruthSettings,
             "evaluation": EvaluationSettings, "camera": CameraSettings, "knobs": KnobSettings,
             "timing": TimingSettings, "recommend": RecommendSettings}
_REFERENCES = ("local", "full_prt_ground_truth_settings")


@dataclass
class ParetoSettings:
    """Every option of :func:`run_pareto`, by section: the only home of their defaults
    (``configs/pareto.yaml`` composes its sections, stored as ``pareto/<section>`` by
    :func:`momoprt_torch.config_store.register_configs`).

    Example:
        >>> s = ParetoSettings.coerce({"baseline": {"n": 64}, "knobs": {"resolutions": [128]}})
        >>> s.baseline.n, s.baseline.kind, s.resolutions(), s.ground_truth_resolution()
        (64, 'matrix', [128, 256], 256)
        >>> ParetoSettings.coerce({"timing": {"repeat": 3}})  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: timing: unknown option(s) ['repeat']; expected keys from [...]
    """

    baseline: BaselineSettings = field(default_factory=BaselineSettings)
    training: TrainingSettings = field(default_factory=TrainingSettings)
    ground_truth: GroundTruthSettings = field(default_factory=GroundTruthSettings)
    evaluation: EvaluationSettings = field(default_factory=EvaluationSettings)
    camera: CameraSettings = field(default_factory=CameraSettings)
    knobs: KnobSettings = field(default_factory=KnobSettings)
    timing: TimingSettings = field(default_factory=TimingSettings)
    recommend: RecommendSettings = field(default_factory=RecommendSettings)

    @classmethod
    def coerce(cls, sections: Mapping[str, Any] | None = None) -> ParetoSettings:
        """From ``{section: options}`` (mappings, dataclasses or ``None``); unknown sections and options
        fail, naming them. Unknown ``training`` options go to ``training.options`` (passed on to
        :func:`~momoprt_torch.prt.bake_training_set`). Validates the combination (see :meth:`validate`)."""
        sections = dict(sections or {})
        unknown = set(sections) - set(SECTIONS)
        if unknown:
            raise ValueError(f"pareto settings: unknown sections {sorted(unknown)}; expected some of "
                             f"{sorted(SECTIONS)}")
        values = {name: _coerce_section(name, sections.get(name)) for name in SECTIONS}
        out = cls(**values)
        out.validate()
        return out

    def resolutions(self) -> list[int]:
        """Every tested output size, the baseline's included."""
        return sorted({int(self.baseline.resolution), *[int(r) for r in self.knobs.resolutions]})

    def ground_truth_resolution(self) -> int:
        return int(self.ground_truth.resolution or max(self.resolutions()))

    def validate(self) -> None:
        """Fail before any bake on combinations that cannot be measured."""
        _dtype(self.baseline.dtype)
        for d in self.knobs.dtypes:
            _dtype(d)
        gt_res, resolutions = self.ground_truth_resolution(), self.resolutions()
        if any(gt_res % r for r in resolutions):
            raise ValueError(f"ground_truth.resolution: {gt_res} px must be a multiple of every tested "
                             f"resolution ({resolutions}) so the ground truth can be box-filtered to it")
        bands = [self.baseline.bands, *self.knobs.bands, *self.knobs.full_prt_bands]
        if max(int(b) for b in bands) > int(self.ground_truth.bands):
            raise ValueError(f"ground_truth.bands: {self.ground_truth.bands} must be at least the largest "
                             f"tested band count ({max(int(b) for b in bands)}): the light is defined in the "
                             "ground truth's bands")
        ev = self.evaluation
        if ev.error not in ("mean", "max", *ev.lights):
            raise ValueError(f"evaluation.error: expected 'mean', 'max' or one of {list(ev.lights)}, got "
                             f"{ev.error!r}")
        unknown = set(self.knobs.references) - set(_REFERENCES)
        if unknown:
            raise ValueError(f"knobs.references: unknown {sorted(unknown)}; expected one of "
                             f"{list(_REFERENCES)}")


def _coerce_section(name: str, given: Any):
    if name == "training" and isinstance(given, Mapping):
        known = {f.name for f in fields(TrainingSettings)}
        extra = {k: v for k, v in given.items() if k not in known}
        given = {**{k: v for k, v in given.items() if k in known},
                 "options": {**dict(given.get("options") or {}), **extra}}
    return coerce_settings(SECTIONS[name], given, name)


#: The defaults of every section of :class:`ParetoSettings`, as plain dicts.
DEFAULTS: dict[str, dict[str, Any]] = {name: asdict(cls()) for name, cls in SECTIONS.items()}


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


def _knob_label(row: Mapping, own: Sequence[Mapping]) -> str:
    return BASELINE if row not in own else str(row["setting"])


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
        label = functools.partial(_knob_label, own=own)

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


class _Scene:
    """What every phase shares: the model in each dtype, the baked region, the held-out shapes, lights and
    cameras (cached per resolution and dtype)."""

    def __init__(self, model: MorphableModel, settings: ParetoSettings, regions: Sequence[str] | None,
                 cache_dir: str | Path, workers: int, progress: bool):
        self.settings, self.cache_dir, self.workers, self.progress = settings, cache_dir, workers, progress
        self.clock = str(settings.timing.clock)
        self.model = model
        self.vertex_index = model.region_indices(regions).cpu()
        self.mask = torch.zeros(model.num_vertices, dtype=torch.bool)
        self.mask[self.vertex_index] = True
        self.faces = model.faces.cpu()
        self.face_in_region = self.mask[self.faces].all(1)
        ev = settings.evaluation
        self.base_coeffs = _coefficients(settings.baseline.coefficients, model)
        self.shapes = evaluation_shapes(model, _coefficients(ev.coefficients, model),
                                        distances=[float(d) for d in ev.distances],
                                        per_distance=int(ev.per_distance), seed=int(ev.seed))
        self.num_shapes = int(self.shapes.distance.numel())
        self.gt_bands = int(settings.ground_truth.bands)
        self.lights = list(ev.lights)
        self.lights64 = {name: light_preset(name, bands=self.gt_bands, dtype=torch.float64)
                         for name in self.lights}
        # the model per dtype (the float64 variant runs everything in float64)
        self.models = {torch.float32: model if model.dtype == torch.float32
                       else copy.deepcopy(model).to(torch.float32)}
        used = {_dtype(settings.baseline.dtype), torch.float64, *[_dtype(d) for d in settings.knobs.dtypes]}
        for dt in used - set(self.models):
            self.models[dt] = copy.deepcopy(self.models[torch.float32]).to(dt)
        with torch.no_grad():
            self.region_mean = self.models[torch.float64].mean[self.vertex_index]
        self.extent = float((self.region_mean.amax(0) - self.region_mean.amin(0))[:2].max())
        self._cameras: dict = {}

    def camera(self, res: int, dt: torch.dtype):
        if (res, dt) not in self._cameras:
            cam = self.settings.camera
            self._cameras[(res, dt)] = framing_camera(self.region_mean.to(dt), res,
                                                      distance=float(cam.distance),
                                                      field_of_view_mm=float(cam.margin) * self.extent)
        return self._cameras[(res, dt)]

    def light(self, name: str, bands: int, dt: torch.dtype) -> torch.Tensor:
        return self.lights64[name][: bands * bands].to(dt)  # truncation = the same preset in fewer bands

    def coefficients(self, i: int, dt: torch.dtype):
        return self.shapes.shape[i : i + 1].to(dt), self.shapes.expression[i : i + 1].to(dt)


class _GroundTruth:
    """Cached ground-truth bakes of the held-out shapes, rendered per resolution, and box-filtered."""

    def __init__(self, scene: _Scene):
        gt = scene.settings.ground_truth
        self.scene, self.resolution = scene, scene.settings.ground_truth_resolution()
        bake = {"num_rays": int(gt.num_rays), "seed": int(gt.seed), "workers": scene.workers}
        self.transfers, self.bake_s = cached_reference_transfers(
            scene.model, scene.shapes, scene.gt_bands, str(gt.kind), scene.vertex_index, bake,
            scene.cache_dir, scene.progress)
        self._renders: dict[int, tuple[list, list]] = {}
        self._filtered: dict[int, tuple[list, list]] = {}

    def at(self, res: int):
        """Ground-truth images ``[{light: (res, res, 3)}]`` and baked-region pixel masks, one per shape (the
        same pixel centres as the image it is compared with)."""
        if res not in self._renders:
            sc, m64 = self.scene, self.scene.models[torch.float64]
            images, regions = [], []
            for i in range(sc.num_shapes):
                s, e = sc.coefficients(i, torch.float64)
                with torch.no_grad():
                    verts = m64(s, e)
                    imgs = {}
                    for lname in sc.lights:
                        out = render(verts, m64.faces, m64.albedo_mean, sc.lights64[lname],
                                     sc.camera(res, torch.float64), shading="full_prt",
                                     transfer=self.transfers[i][None], transfer_vertices=sc.vertex_index,
                                     per_pixel=True)
                        imgs[lname] = out.image[0]
                tri = out.fragments.triangle_id[0]
                regions.append((tri >= 0) & sc.face_in_region[tri.clamp(min=0)])
                images.append(imgs)
            self._renders[res] = (images, regions)
        return self._renders[res]

    def filtered(self, res: int):
        """The ground truth at its own resolution box-filtered to ``res`` (the ideal anti-aliased image) and
        the pixels whose whole footprint lies in the baked region."""
        if res not in self._filtered:
            images, regions = self.at(self.resolution)
            imgs = [{k: box_downsample(v, res) for k, v in d.items()} for d in images]
            masks = [box_downsample(r.double(), res) >= 1.0 - 1e-12 for r in regions]
            self._filtered[res] = (imgs, masks)
        return self._filtered[res]


class _Trainer:
    """MoMo-PRT variants: training sets (cached, shared with ``scripts/train.py``), the ridge fits and their
    offline cost."""

    def __init__(self, scene: _Scene):
        self.scene = scene
        tr = scene.settings.training
        self.sample_opts = {"k": tr.k, "seed": tr.seed, "shard_size": tr.shard_size,
                            "random_shape": tr.random_shape, "random_expression": tr.random_expression,
                            **tr.options}
        for key, size in (("random_shape", scene.model.num_shape),
                          ("random_expression", scene.model.num_expression)):
            if self.sample_opts.get(key) == "all":
                self.sample_opts[key] = size
        self._sets: dict[tuple, Any] = {}
        self._bake_s: dict[tuple, float] = {}
        self.bar = tqdm(desc="fits", disable=not scene.progress, leave=False)

    def training_set(self, kind: str, bands: int, rays: int):
        key = (kind, bands, rays)
        if key not in self._sets:
            sc = self.scene
            opts = dict(bands=bands, kind=kind, num_rays=rays, n=int(sc.settings.baseline.n),
                        **self.sample_opts, vertex_mask=sc.mask)
            self._sets[key] = bake_training_set(sc.model, training_set_dir(sc.cache_dir, sc.model, opts),
                                                workers=sc.workers, progress=sc.progress, **opts)
        return self._sets[key]

    def bake_seconds_per_shape(self, kind: str, bands: int, rays: int) -> float:
        """Median of timed bakes of the mean shape with these settings (after a warm-up)."""
        key = (kind, bands, rays)
        if key not in self._bake_s:
            sc = self.scene
            with torch.no_grad():
                mean_verts = sc.model.mean.detach().cpu()
            bake = functools.partial(bake_transfer, mean_verts, sc.faces, bands=bands, kind=kind,
                                     num_rays=rays, vertex_mask=sc.mask, workers=1, progress=False)
            stats = time_round_robin({"bake": bake}, repeats=int(sc.settings.timing.bake_repeats), warmup=1,
                                     clock=sc.clock)
            self._bake_s[key] = stats["bake"].median
        return self._bake_s[key]

    def fit(self, kind: str, bands: int, rays: int, coefficients, n: int, source_bands: int | None = None,
            ridge: float | None = None):
        """A regression on the first ``n`` shapes of a training set (a ``source_bands`` bake truncated to
        ``bands``), the ridge chosen on held-out shapes unless fixed; returns ``(module, offline cost)``."""
        sc, tr = self.scene, self.scene.settings.training
        source_bands = source_bands or bands
        ts = self.training_set(kind, source_bands, rays)
        nv = int(ts.num_vertices)
        grid = [float(r) for r in tr.ridge_grid] if ridge is None else [float(ridge)]  # fixed: no selection
        n_val = max(1, int(round(float(tr.holdout_fraction) * n))) if len(grid) > 1 else 0
        train = _truncated(training_batches(ts, coefficients, range(n - n_val)), nv, kind, source_bands,
                           bands)
        val = (_truncated(training_batches(ts, coefficients, range(n - n_val, n)), nv, kind, source_bands,
                          bands) if n_val else None)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # rank messages of tiny prefixes are expected and logged below
            secs, result = time_once(functools.partial(fit_ridge, train, ridge=grid if n_val else grid[:1],
                                                       validation=val), sc.clock)
        for msg in result.report.get("warnings", []):
            log.info("fit %s %d bands n=%d P=%d: %s", kind, bands, n, len(coefficients), msg)
        module = result.to_module(bands, kind, coefficients, vertex_index=ts.vertex_index,
                                  model_hash=sc.model.model_hash())
        offline = {"training_shapes": n, "bake_s_per_shape": self.bake_seconds_per_shape(kind, bands, rays),
                   "fit_s": secs, "ridge": result.ridge}
        offline["offline_s"] = n * offline["bake_s_per_shape"] + secs
        self.bar.update()
        return module, offline

    def variant(self, knob: str, setting: str, **change) -> _Variant:
        """A MoMo-PRT row: the baseline with ``change`` (``kind``, ``bands``, ``rays``, ``coefficients``,
        ``n``, ``ridge``, ``per_pixel``, ``resolution``, ``dtype``, or a trained ``module`` and its
        ``offline`` cost to reuse; ``timed_as``: the row whose per-frame timing this one shares)."""
        base = self.scene.settings.baseline
        kind, bands = change.get("kind", str(base.kind)), change.get("bands", int(base.bands))
        rays, n = change.get("rays", int(base.num_rays)), change.get("n", int(base.n))
        dtype = change.get("dtype", _dtype(base.dtype))
        module, offline = change.get("module"), change.get("offline")
        if module is None:
            # fewer bands than the baseline's: the baseline's bake truncated (exactly a bake with fewer bands)
            source = int(base.bands) if (kind == base.kind and rays == base.num_rays
                                         and bands < base.bands) else None
            coefficients = change.get("coefficients", self.scene.base_coeffs)
            module, offline = self.fit(kind, bands, rays, coefficients, n, source, change.get("ridge"))
        if dtype != module.dtype:
            module = copy.deepcopy(module).to(dtype)
        return _Variant(knob, setting, MOMO, kind, bands, change.get("per_pixel", bool(base.per_pixel)),
                        change.get("resolution", int(base.resolution)), dtype, module=module,
                        offline=dict(offline or {}), timed_as=change.get("timed_as"))


_SHADING_NAME = {True: "per-pixel", False: "per-vertex"}


def momo_prt_variants(trainer: _Trainer) -> list[_Variant]:
    """The baseline and one MoMo-PRT row per value of each MoMo-PRT knob (the baseline first)."""
    sc = trainer.scene
    base, kn = sc.settings.baseline, sc.settings.knobs
    base_v = trainer.variant(
        BASELINE, f"{MOMO}: {base.kind}, {base.bands} bands, {_coefficient_label(sc.base_coeffs)} driving "
        f"coefficients, {_SHADING_NAME[bool(base.per_pixel)]}, {base.resolution} px, {base.dtype}, "
        f"{base.n} shapes x {base.num_rays} rays")
    out = [base_v]
    same_frame = {"timed_as": base_v.name}
    trained = {"module": base_v.module, "offline": base_v.offline}
    for n in (int(n) for n in kn.training_sizes):
        if n > base.n:
            warnings.warn(f"knobs.training_sizes: {n} exceeds the baseline training set ({base.n} "
                          "shapes); skipped", stacklevel=3)
        elif n != base.n:
            out.append(trainer.variant("training shapes", str(n), n=n, **same_frame))
    out += [trainer.variant("ridge weight", f"{float(r):g}", ridge=float(r), **same_frame) for r in kn.ridges]
    out += [trainer.variant("bake rays (training)", str(int(r)), rays=int(r), **same_frame)
            for r in kn.training_rays if int(r) != base.num_rays]
    for spec in kn.coefficients:
        c = _coefficients(spec, sc.model)
        if c != sc.base_coeffs:
            label = _coefficient_label(c) if spec != "all" else f"all: {_coefficient_label(c)}"
            out.append(trainer.variant("driving coefficients", label, coefficients=c))
    out += [trainer.variant("transfer kind", str(k), kind=str(k)) for k in kn.kinds if k != base.kind]
    out += [trainer.variant("SH bands", str(b), bands=b)
            for b in sorted({int(b) for b in kn.bands} - {base.bands})]
    out += [trainer.variant("shading", _SHADING_NAME[bool(pp)], per_pixel=bool(pp), **trained)
            for pp in kn.per_pixel if bool(pp) != bool(base.per_pixel)]
    out += [trainer.variant("resolution", f"{int(r)} px", resolution=int(r), **trained)
            for r in kn.resolutions if int(r) != base.resolution]
    out += [trainer.variant("precision", str(d), dtype=_dtype(d), **trained)
            for d in kn.dtypes if _dtype(d) != _dtype(base.dtype)]
    base_v.baseline_of = list(dict.fromkeys(v.knob for v in out[1:]))
    trainer.bar.close()
    return out


def reference_variants(settings: ParetoSettings) -> list[_Variant]:
    """Local shading and the full-PRT rows (a bake of every held-out shape): its ray, band and kind knobs
    and, as a reference, the ground truth's own settings with another seed."""
    base, kn, gt = settings.baseline, settings.knobs, settings.ground_truth
    out = []
    if "local" in kn.references:
        out.append(_Variant(REFERENCE, "local (no shadows)", LOCAL, "none", int(base.bands),
                            bool(base.per_pixel), int(base.resolution), _dtype(base.dtype)))
    knob_rays = int(kn.full_prt_knob_rays)
    spec = {"kind": str(base.kind), "bands": int(base.bands), "num_rays": knob_rays, "seed": 0}
    full = [("bake rays (full PRT)", str(int(r)), {**spec, "num_rays": int(r)}) for r in kn.full_prt_rays]
    knobs = [("SH bands (full PRT)", str(b), {**spec, "bands": b})
             for b in sorted({int(b) for b in kn.full_prt_bands} - {int(base.bands)})]
    knobs += [("transfer kind (full PRT)", str(k), {**spec, "kind": str(k)}) for k in kn.full_prt_kinds
              if k != base.kind]
    if knobs and knob_rays not in [int(r) for r in kn.full_prt_rays]:
        full.append(("bake rays (full PRT)", str(knob_rays), spec))
    full += knobs
    if "full_prt_ground_truth_settings" in kn.references:
        setting = (f"full PRT with the ground truth's settings ({gt.kind}, {gt.bands} bands, "
                   f"{int(gt.num_rays)} rays, another seed)")
        full.append((REFERENCE, setting,
                     {"kind": str(gt.kind), "bands": int(gt.bands), "num_rays": int(gt.num_rays), "seed": 0}))
    for knob, setting, bake in full:
        v = _Variant(knob, setting, FULL, bake["kind"], bake["bands"], bool(base.per_pixel),
                     int(base.resolution), _dtype(base.dtype), bake=bake)
        if knob == "bake rays (full PRT)" and setting == str(knob_rays):
            v.baseline_of = list(dict.fromkeys(k for k, _, _ in knobs))
        out.append(v)
    return out


def bake_full_prt(scene: _Scene, variants: Sequence[_Variant]) -> None:
    """Bake every held-out shape for each full-PRT row, timing each bake (one process: the per-frame cost)."""
    full = [v for v in variants if v.pipeline == FULL]
    model32 = scene.models[torch.float32]
    bar = tqdm(total=len(full) * scene.num_shapes, desc="full PRT bakes", disable=not scene.progress,
               leave=False)
    for v in full:
        for i in range(scene.num_shapes):
            with torch.no_grad():
                verts = model32(*scene.coefficients(i, torch.float32))[0].cpu()
                normals = model32.vertex_normals(verts)
            b = v.bake
            secs, res = time_once(functools.partial(
                bake_transfer, verts, scene.faces, normals=normals, bands=b["bands"], kind=b["kind"],
                num_rays=b["num_rays"], seed=b["seed"], vertex_mask=scene.mask, workers=1, progress=False),
                scene.clock)
            v.transfers.append(res.transfer)
            v.bake_seconds.append(secs)
            bar.update()
    bar.close()


def _shade(scene: _Scene, v: _Variant, i: int, light_t: torch.Tensor, shape, expr, camera, albedo=None):
    """The image of row ``v`` for held-out shape ``i`` (whose bake full PRT uses) at these coefficients."""
    mdl = scene.models[v.dtype]
    verts = mdl(shape, expr)
    kw: dict[str, Any] = {"per_pixel": v.per_pixel, "normals": mdl.vertex_normals(verts)}
    if v.pipeline == MOMO:
        kw.update(shading="momo_prt", transfer=v.module, theta=v.module.theta_from_coefficients(shape, expr))
    elif v.pipeline == FULL:
        kw.update(shading="full_prt", transfer=v.transfers[i][None].to(v.dtype),
                  transfer_vertices=scene.vertex_index)
    albedo = mdl.albedo_mean if albedo is None else albedo
    return render(verts, mdl.faces, albedo, light_t, camera, **kw).image[0]


def _example_label(v: _Variant) -> str:
    return ("MoMo-PRT (baseline)" if v.knob == BASELINE else "local" if v.pipeline == LOCAL
            else f"full PRT, {v.setting} rays")


def measure_errors(scene: _Scene, truth: _GroundTruth, variants: Sequence[_Variant]):
    """Per row and light, the mean image error (% of white) over the held-out shapes against the ground
    truth at the same resolution and against its box-filtered version; and the first shape's images of the
    baseline, local and the most-rayed full PRT (for ``examples.png``)."""
    first_light = scene.lights[0]
    shown = {variants[0].name, *[v.name for v in variants if v.pipeline == LOCAL],
             *[v.name for v in variants if v.pipeline == FULL and v.knob == "bake rays (full PRT)"][-1:]}
    errors, filtered, examples = {}, {}, {}
    for v in tqdm(variants, desc="errors", disable=not scene.progress, leave=False):
        refs_r, masks_r = truth.at(v.resolution)
        refs_f, masks_f = truth.filtered(v.resolution)
        per_light = {name: [] for name in scene.lights}
        per_light_f = {name: [] for name in scene.lights}
        for i in range(scene.num_shapes):
            s, e = scene.coefficients(i, v.dtype)
            for lname in scene.lights:
                with torch.no_grad():
                    img = _shade(scene, v, i, scene.light(lname, v.bands, v.dtype), s, e,
                                 scene.camera(v.resolution, v.dtype))
                per_light[lname].append(masked_rms(img, refs_r[i][lname], masks_r[i]))
                per_light_f[lname].append(masked_rms(img, refs_f[i][lname], masks_f[i]))
                if i == 0 and lname == first_light and v.name in shown:
                    examples[_example_label(v)] = img.double()
        errors[v.name] = {lname: 100.0 * _nanmean(vals) for lname, vals in per_light.items()}
        filtered[v.name] = {lname: 100.0 * _nanmean(vals) for lname, vals in per_light_f.items()}
    return errors, filtered, examples


def _render_frame(scene: _Scene, v: _Variant, shape, expr, light_t, camera):
    with torch.no_grad():
        return _shade(scene, v, 0, light_t, shape, expr, camera)


def _frame(scene: _Scene, v: _Variant) -> Callable[[], object]:
    """One frame of row ``v``: coefficients -> vertices -> normals -> transfer -> shading -> image."""
    s, e = scene.coefficients(0, v.dtype)
    return functools.partial(_render_frame, scene, v, s, e, scene.light(scene.lights[0], v.bands, v.dtype),
                             scene.camera(v.resolution, v.dtype))


def _fit_iteration(scene: _Scene, v: _Variant, params: dict, target: torch.Tensor, camera):
    mdl = scene.models[v.dtype]
    albedo = mdl.albedo(params["color"])[0] if mdl.num_color else None
    img = _shade(scene, v, 0, params["light"], params["shape"], params["expression"],
                 camera.with_pose(params["rotation"], params["translation"]), albedo)
    loss = (img - target).square().mean()
    loss.backward()
    for p in params.values():
        p.grad = None
    return loss


def _fit_step(scene: _Scene, truth: _GroundTruth, v: _Variant) -> Callable[[], object]:
    """One fitting iteration of row ``v``: the frame with gradients (shape, expression, colour, light,
    pose) of an image loss, forward + backward."""
    mdl = scene.models[v.dtype]
    s0, e0 = scene.coefficients(0, v.dtype)
    params = {"shape": s0.clone(), "expression": e0.clone(),
              "color": torch.zeros(1, mdl.num_color, dtype=v.dtype),
              "light": scene.light(scene.lights[0], v.bands, v.dtype).clone(),
              "rotation": torch.zeros(1, 3, dtype=v.dtype), "translation": torch.zeros(1, 3, dtype=v.dtype)}
    params = {k: p.requires_grad_(True) for k, p in params.items() if p.numel()}
    target = truth.at(v.resolution)[0][0][scene.lights[0]].to(v.dtype)
    return functools.partial(_fit_iteration, scene, v, params, target, scene.camera(v.resolution, v.dtype))


def time_variants(scene: _Scene, truth: _GroundTruth, variants: Sequence[_Variant]):
    """Round-robin medians of a frame and of a fitting iteration of every row with its own per-frame work."""
    tm = scene.settings.timing
    timed = [v for v in variants if v.timed_as is None]
    reps = {"repeats": int(tm.repeats), "warmup": int(tm.warmup), "min_time": float(tm.min_time),
            "clock": scene.clock}
    frames = time_round_robin({v.name: _frame(scene, v) for v in timed}, **reps)
    fits = (time_round_robin({v.name: _fit_step(scene, truth, v) for v in timed}, **reps)
            if tm.fit_iterations else {})
    return frames, fits


def _aggregate(per_light: Mapping[str, float], how: str) -> float:
    vals = list(per_light.values())
    return sum(vals) / len(vals) if how == "mean" else max(vals) if how == "max" else per_light[how]


def _row(v: _Variant, errors: Mapping, filtered: Mapping, frames: Mapping, fits: Mapping,
         settings: ParetoSettings) -> dict:
    src = v.timed_as or v.name
    frame_ms = 1e3 * frames[src].median
    fit_ms = 1e3 * fits[src].median if src in fits else float("nan")
    bake_ms = 1e3 * _median(v.bake_seconds) if v.bake_seconds else 0.0
    how = str(settings.evaluation.error)
    return {
        "knob": v.knob, "setting": v.setting, "pipeline": v.pipeline, "kind": v.kind, "bands": v.bands,
        "per_pixel": v.per_pixel, "resolution": v.resolution, "dtype": str(v.dtype).replace("torch.", ""),
        "driving_coefficients": v.module.num_params if v.module is not None else "",
        "frame_ms": frame_ms + bake_ms, "render_ms": frame_ms, "bake_ms": bake_ms,
        "fit_ms": fit_ms + bake_ms / max(int(settings.timing.rebake_every), 1),
        "frame_q1_ms": 1e3 * frames[src].q1 + bake_ms,
        "frame_q3_ms": 1e3 * frames[src].q3 + bake_ms,
        "time_note": ("same per-frame work as the baseline (the knob changes the offline cost only)"
                      if v.timed_as else "bake of the shape + render" if v.pipeline == FULL else "measured"),
        "training_shapes": v.offline.get("training_shapes", ""),
        "offline_bake_s_per_shape": v.offline.get("bake_s_per_shape", float("nan")),
        "offline_fit_s": v.offline.get("fit_s", float("nan")),
        "offline_s": v.offline.get("offline_s", float("nan")),
        "ridge": v.offline.get("ridge", ""),
        "baseline_of": list(v.baseline_of),
        **{f"error_{k}": val for k, val in errors[v.name].items()},
        "error": _aggregate(errors[v.name], how),
        **{f"filtered_{k}": val for k, val in filtered[v.name].items()},
        "error_filtered": _aggregate(filtered[v.name], how),
    }


def _mark_fronts(rows: list[dict], fit_iterations: bool) -> None:
    front = pareto_front([r["frame_ms"] for r in rows], [r["error"] for r in rows])
    fit_front = (pareto_front([r["fit_ms"] for r in rows], [r["error"] for r in rows]) if fit_iterations
                 else [False] * len(rows))
    for r, f, ff in zip(rows, front, fit_front):
        r["pareto"], r["pareto_fit"] = bool(f), bool(ff)


def run_pareto(
    model: MorphableModel,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    regions: Sequence[str] | None = ("face",),
    settings: ParetoSettings | Mapping | None = None,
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

    Phases: the ground truth (:class:`_GroundTruth`), the MoMo-PRT rows (:func:`momo_prt_variants`) and the
    references (:func:`reference_variants`), their full-PRT bakes (:func:`bake_full_prt`), errors
    (:func:`measure_errors`), timing (:func:`time_variants`), then rows, fronts, picks and outputs.

    Args:
        model: the morphable model.
        output_dir: ``pareto.csv``, ``pareto.md``, ``pareto.png``, ``recommendations.md``, ``examples.png``
            and ``metrics.json`` go here.
        cache_dir: training sets (keyed by model hash and every bake setting, shared with
            ``scripts/train.py``) and ground-truth bakes are cached here.
        regions: baked and regressed vertices (all geometry occludes); errors count their pixels only.
        settings: a :class:`ParetoSettings` (or ``{section: options}``); the keyword sections below, when
            given, replace its sections: ``baseline`` (the setting every knob varies from), ``training``,
            ``ground_truth`` (its ``bands`` are the lights' bands too: at least the largest tested),
            ``evaluation``, ``camera``, ``knobs`` (the values tried per knob; an empty list skips one),
            ``timing`` and ``recommend_options`` (the ``recommend`` section). See each section's dataclass
            for its options and defaults.
        workers: ray-casting processes for the training sets and ground truth (timed bakes use one).
        progress: progress bars.

    Returns:
        The flat metrics dict written to ``metrics.json`` (headline keys; every row's numbers are in
        ``pareto.csv``), plus ``"rows"`` (the table as dicts), ``"recommendations"`` (:func:`recommend`) and
        ``"per_knob"`` (:func:`recommend_per_knob`).
    """
    t_start = time.perf_counter()
    sections = asdict(settings) if isinstance(settings, ParetoSettings) else dict(settings or {})
    given = {"baseline": baseline, "training": training, "ground_truth": ground_truth,
             "evaluation": evaluation, "camera": camera, "knobs": knobs, "timing": timing,
             "recommend": recommend_options}
    sections.update({k: v for k, v in given.items() if v is not None})
    settings = ParetoSettings.coerce(sections)
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    scene = _Scene(model, settings, regions, cache_dir, workers, progress)
    log.info("pareto: model %s, %d baked vertices, %d held-out shapes, ground truth %s %d bands %d rays at "
             "%d px", model.name, scene.vertex_index.numel(), scene.num_shapes, settings.ground_truth.kind,
             scene.gt_bands, settings.ground_truth.num_rays, settings.ground_truth_resolution())
    steps = tqdm(total=6, desc="pareto", disable=not progress)
    truth = _GroundTruth(scene)
    truth.at(truth.resolution)
    steps.update()
    variants = momo_prt_variants(_Trainer(scene)) + reference_variants(settings)
    steps.update()
    bake_full_prt(scene, variants)
    steps.update()
    errors, filtered, examples = measure_errors(scene, truth, variants)
    steps.update()
    frames, fits = time_variants(scene, truth, variants)
    steps.update()

    rows = [_row(v, errors, filtered, frames, fits, settings) for v in variants]
    _mark_fronts(rows, bool(settings.timing.fit_iterations))
    rec = settings.recommend
    rules = {k: float(getattr(rec, k))
             for k in ("frame_budget_ms", "error_tolerance", "ground_truth_budget_s", "error_tie")}
    base_res = int(settings.baseline.resolution)
    pick_res = base_res if rec.resolution == "baseline" else None if rec.resolution is None \
        else int(rec.resolution)
    picks = recommend(rows, **rules, resolution=pick_res)
    per_knob = recommend_per_knob(rows, **rules)
    gt, tm = settings.ground_truth, settings.timing
    setup = {
        "model": model.name, "model_hash": model.model_hash(),
        "baked_vertices": int(scene.vertex_index.numel()),
        "held_out_shapes": scene.num_shapes, "distances": list(settings.evaluation.distances),
        "lights": scene.lights, "error": str(settings.evaluation.error),
        "gt": {"kind": gt.kind, "num_rays": gt.num_rays, "seed": gt.seed, "bands": scene.gt_bands,
               "resolution": truth.resolution, "bake_s_per_shape": truth.bake_s},
        "clock": scene.clock, "repeats": int(tm.repeats), "threads": torch.get_num_threads(),
        "workers": workers,
        "rebake_every": int(tm.rebake_every), "rules": _rules(**rules), **rules,
        "pick_resolution": pick_res, "full_prt_knob_rays": int(settings.knobs.full_prt_knob_rays),
    }
    write_outputs(rows, picks, per_knob, setup, output_dir)
    first_images, first_mask = (x[0] for x in truth.at(base_res))
    _plot_examples(examples, first_images, first_mask, scene.lights[0], output_dir / "examples.png")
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
