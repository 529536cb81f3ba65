"""Fitting schedules: :class:`Stage` s with their loss weights and parameter groups, run in order by
:meth:`~momoprt_torch.fitting.Fitter.fit`. The presets :meth:`Schedule.default` and
:meth:`Schedule.fast` are also the ``fit=default`` / ``fit=fast`` config options
(``momoprt_torch.config_store``); ``configs/fit/*.yaml`` extend them.

Example:
    >>> s = Schedule.fast()
    >>> [(st.name, st.iterations) for st in s.stages]
    [('landmarks', 20), ('photometric', 30)]
    >>> Schedule.coerce({"stages": [{"name": "pose", "iterations": 5}]}).stages[0].optimise
    ('rotation', 'translation')
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from ..checks import check_number
from .losses import DEFAULT_LOSS_WEIGHTS

__all__ = ["DEFAULT_LR", "OPTIMIZERS", "PARAMETER_GROUPS", "Schedule", "Stage"]

PARAMETER_GROUPS = ("shape", "expression", "color", "rotation", "translation", "focal", "light")
OPTIMIZERS = ("adam", "lbfgs")

#: Adam step sizes per parameter group, in the group's units: coefficients in standard deviations (or
#: blendshape weights), rotation in radians, translation in millimetres, focal as log-scale, light in
#: SH coefficients.
DEFAULT_LR: dict[str, float] = {
    "shape": 0.05,
    "expression": 0.03,
    "color": 0.05,
    "rotation": 0.01,
    "translation": 1.0,
    "focal": 0.01,
    "light": 0.05,
}


@dataclass
class Stage:
    """One stage of a fitting schedule.

    Attributes:
        name: shown in the progress bar and in :attr:`FitResult.stages`.
        iterations: maximum optimiser steps.
        optimise: parameter groups optimised (names from :data:`PARAMETER_GROUPS`; ``light`` only acts
            with ``light_mode="optimise"``, ``focal`` only with ``optimise_focal=True``).
        weights: :class:`FitLoss` weight overrides for this stage (e.g. ``{"image": 0}``).
        lr_scale: multiplies every step size of the schedule.
        tolerance: early stopping threshold (``None``: the schedule's).
        optimizer: ``"adam"`` or ``"lbfgs"`` for this stage (``None``: the schedule's), e.g. Adam for the
            landmark stage from a rough pose and L-BFGS for the photometric stage near the optimum.
    """

    name: str = "stage"
    iterations: int = 100
    optimise: tuple[str, ...] = ("rotation", "translation")
    weights: dict[str, float] = field(default_factory=dict)
    lr_scale: float = 1.0
    tolerance: float | None = None
    optimizer: str | None = None

    def __post_init__(self) -> None:
        if self.optimizer is not None and self.optimizer not in OPTIMIZERS:
            raise ValueError(f"stage {self.name!r}: optimizer: expected one of {OPTIMIZERS} or None, got "
                             f"{self.optimizer!r}")
        self.optimise = tuple(self.optimise)
        unknown = set(self.optimise) - set(PARAMETER_GROUPS)
        if unknown:
            raise ValueError(
                f"stage {self.name!r}: unknown parameter groups {sorted(unknown)}; "
                f"expected names from {PARAMETER_GROUPS}"
            )
        bad = set(self.weights) - set(DEFAULT_LOSS_WEIGHTS)
        if bad:
            raise ValueError(
                f"stage {self.name!r}: unknown loss terms {sorted(bad)}; expected names from "
                f"{sorted(DEFAULT_LOSS_WEIGHTS)}"
            )
        self.weights = {
            k: check_number(v, f"stage {self.name!r}: weights.{k}") for k, v in self.weights.items()
        }
        self.iterations = check_number(
            self.iterations, f"stage {self.name!r}: iterations", minimum=0, integer=True
        )
        self.lr_scale = check_number(self.lr_scale, f"stage {self.name!r}: lr_scale", minimum=0, strict=True)
        self.tolerance = check_number(
            self.tolerance, f"stage {self.name!r}: tolerance", minimum=0, allow_none=True
        )


@dataclass
class Schedule:
    """A staged fitting schedule (the ``fit`` config group).

    Attributes:
        stages: the :class:`Stage` s, run in order.
        optimizer: ``"adam"`` or ``"lbfgs"`` (a stage's own ``optimizer`` takes precedence).
        lr: Adam step size per parameter group (missing groups use :data:`DEFAULT_LR`).
        lr_decay: step size at the end of a stage relative to its start (exponential decay; 1 = constant).
        tolerance: early stopping: a stage ends when the best loss of the last ``window`` iterations
            improves on the best before them by less than this fraction.
        window: iterations of the early-stopping window.
        min_iterations: never stop a stage before this many iterations.
        lbfgs: keyword arguments of :class:`torch.optim.LBFGS` (``max_iter`` function evaluations per
            step, ``history_size``, ``line_search_fn``, ``lr``).
    """

    stages: list[Stage]
    optimizer: str = "adam"
    lr: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_LR))
    lr_decay: float = 0.1
    tolerance: float = 1e-4
    window: int = 30
    min_iterations: int = 100
    lbfgs: dict[str, Any] = field(
        default_factory=lambda: {
            "max_iter": 4,
            "history_size": 10,
            "line_search_fn": "strong_wolfe",
            "lr": 1.0,
        }
    )

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer: expected one of {OPTIMIZERS}, got {self.optimizer!r}")
        self.stages = [s if isinstance(s, Stage) else Stage(**dict(s)) for s in self.stages]
        lr = dict(DEFAULT_LR)
        unknown = set(self.lr) - set(lr)
        if unknown:
            raise ValueError(f"lr: unknown parameter groups {sorted(unknown)}; expected {PARAMETER_GROUPS}")
        lr.update({k: check_number(v, f"lr.{k}", minimum=0, strict=True) for k, v in self.lr.items()})
        self.lr = lr
        self.lr_decay = check_number(self.lr_decay, "lr_decay", minimum=0, strict=True, maximum=1)
        self.tolerance = check_number(self.tolerance, "tolerance", minimum=0)
        self.window = check_number(self.window, "window", minimum=1, integer=True)
        self.min_iterations = check_number(self.min_iterations, "min_iterations", minimum=0, integer=True)
        if self.lbfgs is not None and "lr" in self.lbfgs:
            check_number(self.lbfgs["lr"], "lbfgs.lr", minimum=0, strict=True)

    @classmethod
    def from_dict(cls, config: Mapping[str, Any]) -> Schedule:
        """From a plain dict (a resolved ``fit`` config group)."""
        cfg = dict(config)
        cfg.pop("_target_", None)
        cfg["stages"] = [Stage(**dict(s)) for s in cfg.get("stages", [])]
        if "lbfgs" in cfg and cfg["lbfgs"] is not None:
            base = cls(stages=[]).lbfgs
            base.update(dict(cfg["lbfgs"]))
            cfg["lbfgs"] = base
        return cls(**cfg)

    @classmethod
    def default(cls) -> Schedule:
        """Landmarks and pose (150 iterations), then all photometric terms (300); the ``fit=default``
        config option."""
        return cls.landmarks_then_photometric(150, 300)

    @classmethod
    def fast(cls) -> Schedule:
        """A short schedule for previews and tests; the ``fit=fast`` config option."""
        return cls.landmarks_then_photometric(20, 30, lr_decay=0.3, window=10, min_iterations=10)

    @classmethod
    def landmarks_then_photometric(cls, landmarks: int, photometric: int, **options) -> Schedule:
        """The two stages of the presets: pose, shape and expression from the landmarks alone for
        ``landmarks`` iterations, then ``photometric`` iterations of everything against the image at half
        step size, the landmarks kept as a weak anchor; ``options``: other fields.

        The landmark stage's shape prior (0.02 against the mean squared landmark distance) is near the MAP
        weight ``sigma^2 / L`` for ``sigma`` = 1 px noise on ``L`` = 68 landmarks; the former 0.5 shrank
        large true coefficients (docs/reconstruction.md, step 7). Expressions keep a strong prior (0.5
        here, 5e-3 in the photometric stage, 100 x the other photometric priors): a face shows a few
        blendshapes, not all of them a little, and free blendshape weights explain shading that the identity
        shape and the shadows should (step 12)."""
        return cls(
            stages=[
                Stage(
                    "landmarks",
                    landmarks,
                    ("rotation", "translation", "shape", "expression"),
                    {"image": 0.0, "landmarks": 1.0, "shape": 0.02, "expression": 0.5, "color": 0.0},
                ),
                Stage(
                    "photometric",
                    photometric,
                    ("rotation", "translation", "shape", "expression", "color", "light"),
                    {"image": 1.0, "landmarks": 1e-4, "shape": 5e-5, "expression": 5e-3, "color": 5e-5},
                    lr_scale=0.5,
                ),
            ],
            **options,
        )

    @classmethod
    def coerce(cls, schedule: Schedule | str | Mapping | None, optimizer: str | None = None) -> Schedule:
        """A schedule from itself, a preset name (``"default"``, ``"fast"``), a dict, or ``None``."""
        if schedule is None:
            schedule = cls.default()
        elif isinstance(schedule, str):
            presets = {"default": cls.default, "fast": cls.fast}
            if schedule not in presets:
                raise ValueError(
                    f"schedule: expected one of {sorted(presets)}, a Schedule or a dict, got {schedule!r}"
                )
            schedule = presets[schedule]()
        elif isinstance(schedule, Mapping):
            schedule = cls.from_dict(schedule)
        elif not isinstance(schedule, Schedule):
            raise TypeError(
                f"schedule: expected a Schedule, a preset name or a dict, got {type(schedule).__name__}"
            )
        if optimizer is not None and optimizer != schedule.optimizer:
            schedule = replace(schedule, optimizer=optimizer)
        return schedule

