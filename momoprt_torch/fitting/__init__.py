"""Analysis-by-synthesis fitting: shadow-aware illumination (Eq. 8-9), losses, landmark files.

Building blocks:

* :mod:`.illumination`: :func:`estimate_illumination` (closed-form SH light), :func:`saturation_weights`.
* :mod:`.losses`: kornia image loss, landmark reprojection loss, coefficient and light priors,
  :class:`FitLoss` (weights from ``configs/loss``).
* :mod:`.landmarks`: 68-point iBUG landmarks from JSON / ``.pts`` files, index groups, pixel conventions.
* :mod:`.detect`: :func:`detect_landmarks`, 68 iBUG landmarks from a photograph (dlib; the ``photo`` extra).

* :mod:`.options`: :class:`IlluminationOptions`, :class:`FullPRTOptions`, the fitter's typed settings.
* :mod:`.schedule`: :class:`Schedule` / :class:`Stage`, the staged optimisation plan.
* :mod:`.pose`: :func:`default_camera`, :func:`pose_from_landmarks` (POSIT), the fit's set-up.
* :mod:`.result`: :class:`FitResult`, :class:`FitStep`, :class:`FitError`, what a fit returns.
* :mod:`.fitter`: the analysis-by-synthesis fitter: :func:`fit`, :class:`Fitter` (the state and objective;
  :meth:`Fitter.fit` runs the schedule stage by stage).

The subpackage is called ``fitting`` so that the
top-level ``momoprt_torch.fit`` is the function, not a module.
"""

from __future__ import annotations

from .detect import NoFaceError, PhotoExtraMissing, detect_landmarks
from .fitter import Fitter, fit
from .illumination import (
    DEFAULT_PRIOR_STD,
    ILLUMINATION_KINDS,
    IlluminationEstimator,
    estimate_illumination,
    illumination_rows,
    saturation_weights,
)
from .landmarks import (
    IBUG_68_GROUPS,
    NUM_IBUG_LANDMARKS,
    LandmarkError,
    check_landmarks,
    convert_landmark_convention,
    landmark_group_mask,
    read_landmarks,
    write_landmarks,
)
from .losses import (
    FitLoss,
    ImageLoss,
    LandmarkLoss,
    coefficient_prior_loss,
    image_loss,
    landmark_loss,
    light_negativity_loss,
    light_prior_loss,
    masked_mean,
)
from .options import FitterOptions, FullPRTOptions, IlluminationOptions
from .pose import default_camera, pose_from_landmarks
from .result import FitError, FitResult, FitStep
from .schedule import Schedule, Stage

__all__ = [
    "DEFAULT_PRIOR_STD",
    "IBUG_68_GROUPS",
    "ILLUMINATION_KINDS",
    "NUM_IBUG_LANDMARKS",
    "FitError",
    "FitLoss",
    "FitResult",
    "FitStep",
    "Fitter",
    "FitterOptions",
    "FullPRTOptions",
    "IlluminationEstimator",
    "IlluminationOptions",
    "ImageLoss",
    "LandmarkError",
    "LandmarkLoss",
    "NoFaceError",
    "PhotoExtraMissing",
    "Schedule",
    "Stage",
    "check_landmarks",
    "coefficient_prior_loss",
    "convert_landmark_convention",
    "default_camera",
    "detect_landmarks",
    "estimate_illumination",
    "fit",
    "illumination_rows",
    "image_loss",
    "landmark_group_mask",
    "landmark_loss",
    "light_negativity_loss",
    "light_prior_loss",
    "masked_mean",
    "pose_from_landmarks",
    "read_landmarks",
    "saturation_weights",
    "write_landmarks",
]
