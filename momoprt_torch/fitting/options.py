"""Typed options of the fitter that travel through configs: the :class:`FitterOptions` of every fit, with
the closed-form light solve and the full-PRT re-bakes inside. The dataclass defaults are the only home of
these defaults: :class:`~momoprt_torch.fitting.Fitter` takes its keyword defaults from them, and
:func:`momoprt_torch.config_store.register_configs` stores :class:`FitterOptions` as the Hydra schema
``fitter`` that ``configs/fit.yaml`` and the other fitting configs compose (so ``fitter.bands=x`` or
``fitter.illumination.max_pixels=many`` is refused on the command line, before any work).

Example:
    >>> IlluminationOptions.coerce({"max_pixels": 4096}).max_pixels
    4096
    >>> IlluminationOptions.coerce({"max_pixel": 4096})  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: illumination: unknown option(s) ['max_pixel']; expected keys from [...]
    >>> FullPRTOptions().rebake_every, FullPRTOptions().regions
    (10, ['face'])
    >>> options = FitterOptions.coerce({"antialias": True, "illumination": {"max_pixels": 4096}})
    >>> options.antialias, options.illumination.max_pixels, options.bands
    (True, 4096, 3)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Optional

from ..checks import check_number, coerce_settings
from ..prt.sampling import KINDS

__all__ = ["FitterOptions", "FullPRTOptions", "IlluminationOptions"]


# typing.Optional, not "X | None": OmegaConf's structured configs read these annotations at runtime.
@dataclass
class IlluminationOptions:
    """The closed-form, shadow-aware light of every fitting step (Eq. 8-9;
    :func:`~momoprt_torch.fitting.estimate_illumination`).

    Attributes:
        prior_weight: weight of the Gaussian prior on the light coefficients.
        prior_std: per-band prior standard deviations (``None``: ``(10, 2, 1)``), or one value.
        saturation: pixels with a channel at or above this are dropped from the solve (``None``: keep all).
        differentiable: backpropagate through the solve (variable projection); off, the light is a
            constant per step (exact for an L2 loss; it saves the solve's backward, most with matrix
            transfer).
        max_pixels: rows per image of the solve, evenly strided (``None``: every face pixel); at least the
            number of light coefficients (checked by the fitter, which knows the bands).
    """

    prior_weight: float = 1e-4
    prior_std: Optional[Any] = None  # noqa: UP045
    saturation: Optional[float] = 0.99  # noqa: UP045
    differentiable: bool = True
    max_pixels: Optional[int] = 8192  # noqa: UP045

    def __post_init__(self) -> None:
        check_number(self.prior_weight, "illumination.prior_weight", minimum=0)
        std = self.prior_std
        for i, v in enumerate([] if std is None else [std] if isinstance(std, (int, float)) else list(std)):
            check_number(v, f"illumination.prior_std[{i}]", minimum=0, strict=True)
        check_number(self.saturation, "illumination.saturation", minimum=0, strict=True, allow_none=True)
        if not isinstance(self.differentiable, bool):
            raise TypeError(f"illumination.differentiable: expected a bool, got {self.differentiable!r}")
        # >= 0 here; the fitter asks for at least the light's coefficient count, which depends on its bands
        self.max_pixels = check_number(self.max_pixels, "illumination.max_pixels", minimum=0, integer=True,
                                       allow_none=True)

    @classmethod
    def coerce(cls, value: IlluminationOptions | Mapping | None) -> IlluminationOptions:
        """From itself, a mapping of options (a misspelt key is an error naming it) or ``None``."""
        return coerce_settings(cls, value, "illumination")


@dataclass
class FullPRTOptions:
    """The embree bakes of ``shading="full_prt"`` fits (:func:`~momoprt_torch.prt.bake_transfer` of the
    current shape, no gradient).

    Attributes:
        kind: ``"matrix"`` or ``"vector"`` transfer.
        num_rays: rays per vertex.
        rebake_every: iterations between bakes.
        workers: ray-casting processes.
        regions: baked vertices (the others are shaded unshadowed); ``None``: every vertex.
        seed: ray seed.
        offset_scale: ray origins move along the normal by this x the bounding-box diagonal.
    """

    kind: str = "matrix"
    num_rays: int = 256
    rebake_every: int = 10
    workers: int = 1
    regions: Optional[list[str]] = field(default_factory=lambda: ["face"])  # noqa: UP045
    seed: int = 0
    offset_scale: float = 1e-4

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"full_prt.kind: expected one of {KINDS}, got {self.kind!r}")
        self.num_rays = check_number(self.num_rays, "full_prt.num_rays", minimum=1, integer=True)
        self.rebake_every = check_number(self.rebake_every, "full_prt.rebake_every", minimum=1, integer=True)
        self.workers = check_number(self.workers, "full_prt.workers", integer=True)
        self.seed = check_number(self.seed, "full_prt.seed", minimum=0, integer=True)
        self.offset_scale = check_number(self.offset_scale, "full_prt.offset_scale", minimum=0)
        if self.regions is not None:
            if isinstance(self.regions, str) or not list(self.regions):
                raise ValueError("full_prt.regions: expected region names (a non-empty list), or None to "
                                 f"bake every vertex; got {self.regions!r}")
            self.regions = list(self.regions)

    @classmethod
    def coerce(cls, value: FullPRTOptions | Mapping | None) -> FullPRTOptions:
        """From itself, a mapping of options (a misspelt key is an error naming it) or ``None``."""
        return coerce_settings(cls, value, "full_prt")



@dataclass
class FitterOptions:
    """The options of a :class:`~momoprt_torch.fitting.Fitter` (and of :func:`~momoprt_torch.fitting.fit`)
    besides the model, camera, shading, transfer and loss: each field is the keyword of the same name, whose
    meaning the Fitter's docstring gives. ``illumination`` and ``full_prt`` nest their own options.

    The cheap path is the default (no antialiasing, every covered pixel); the fitting scripts' configs
    (``configs/fit.yaml``, ``configs/reconstruction.yaml``) set what they need on top.
    """

    light_mode: str = "closed_form"
    bands: int = 3
    num_shape: Optional[int] = None  # noqa: UP045
    num_expression: Optional[int] = None  # noqa: UP045
    num_color: Optional[int] = None  # noqa: UP045
    optimise_focal: bool = False
    per_pixel: bool = True
    antialias: bool = False
    cull_backfaces: bool = True
    background: Any = 0.0
    image_regions: Optional[list[str]] = None  # noqa: UP045
    expression_mode: str = "project"
    coefficient_bound: Optional[float] = None  # noqa: UP045
    illumination: IlluminationOptions = field(default_factory=IlluminationOptions)
    full_prt: FullPRTOptions = field(default_factory=FullPRTOptions)

    def __post_init__(self) -> None:
        self.illumination = IlluminationOptions.coerce(self.illumination)
        self.full_prt = FullPRTOptions.coerce(self.full_prt)

    @classmethod
    def coerce(cls, value: FitterOptions | Mapping | None) -> FitterOptions:
        """From itself, a mapping of options (a misspelt key is an error naming it) or ``None``."""
        return coerce_settings(cls, value, "fitter")
