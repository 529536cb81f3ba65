"""Analysis-by-synthesis fitting of a morphable model to an image with autograd (paper Sec. 2.4).

The fitter optimises shape, expression and colour coefficients, the head pose (axis-angle rotation and
translation of the model in front of a fixed camera), optionally the focal length, and the SH light,
by gradient descent (Adam) or L-BFGS through the differentiable renderer:

    coefficients -> vertices, normals, albedo -> transfer (local | MoMo-PRT | full PRT)
        -> rasterize -> closed-form light (Eq. 8-9) -> shade -> image -> FitLoss -> backward

**Stages.** A :class:`Schedule` is a list of :class:`Stage` s, each with its own loss weights and set
of optimised parameter groups (:data:`PARAMETER_GROUPS`). The default first aligns the pose (and shape
and expression, under Gaussian priors) to the 2D landmarks without rendering at all, then switches the
photometric term on and fits everything. Adam step sizes are per group (in the group's units:
standard deviations, radians, millimetres) and decay exponentially within each stage. A stage stops
early when its loss has improved by less than ``tolerance`` (relative) over the last ``window``
iterations.

**Light.** ``light_mode="closed_form"`` (the default) solves the light at every step by the
shadow-aware least squares of :func:`~momoprt_torch.fitting.estimate_illumination` (Eq. 8-9), with one
row per covered face pixel built exactly as the renderer shades it (per-pixel interpolated transfer
and normals: ``(A_l Y(n_p))^T T_p`` for matrix transfer, ``t_p`` for vector transfer, ``A_l Y(n_p)``
for the local model), clipped pixels dropped (:func:`~momoprt_torch.fitting.saturation_weights`) and
at most ``illumination.max_pixels`` evenly strided pixels per image (27 unknowns need far fewer than
a face's pixels). On a noise-free rendering it returns the true light. The solve is differentiable
(``illumination.differentiable``, default on), so the image loss sees the light that is optimal for
the current geometry and albedo (variable projection); off, the light is treated as a constant per
step (exact for an L2 loss by the envelope theorem; it saves the solve's backward, most with matrix transfer).
In closed-form mode the light's regularisation is the solver's Gaussian prior
(``illumination.prior_weight``, ``.prior_std``), not the ``light`` terms of the loss.
``light_mode="optimise"`` makes the light an ``nn.Parameter`` instead, initialised once in closed form
when its first photometric stage begins, and regularised by the ``light`` / ``light_negative`` terms of
:class:`~momoprt_torch.fitting.FitLoss`.

**Shading.** ``"local"`` (no shadowing), ``"momo_prt"`` (a :class:`~momoprt_torch.TransferRegression`
evaluated at the current driving coefficients, differentiable in them; or a fixed transfer tensor)
and ``"full_prt"`` (an embree bake of the *current* shape, re-baked every ``full_prt.rebake_every``
iterations; the bake itself has no gradient with respect to the shape, but with matrix transfer the
current normals still enter the shading, so shading still responds to every shape coefficient between
bakes. A fixed transfer tensor may be passed instead.) Vertices outside the transfer's vertex set are
shaded unshadowed (local).

**Blendshape expressions.** Models with ``expression_range`` (ICT-FaceKit: weights in [0, 1]) keep
their expression weights in range: ``expression_mode="project"`` (default) clamps them after every
optimiser step (projected gradient descent, which keeps the exact value 0 reachable and keeps the
gradient alive at the bound); ``"sigmoid"`` optimises an unconstrained ``logit`` instead.

Example:
    >>> import torch
    >>> from momoprt_torch import load_model
    >>> from momoprt_torch.fitting import fit
    >>> from momoprt_torch.rendering import render
    >>> from momoprt_torch.fitting import default_camera
    >>> from momoprt_torch.sh import side_light
    >>> model = load_model("synthetic", resolution=24)
    >>> cam = default_camera(model, 32)
    >>> c = model.sample(torch.Generator().manual_seed(0), sigma=0.5)
    >>> target = render(model(c["shape"], c["expression"]), model.faces, model.albedo(c["color"]),
    ...                 side_light(), cam).image
    >>> res = fit(target, model, cam, schedule="fast", progress=False)
    >>> res.image.shape, res.history["image"][-1] < res.history["image"][0]
    (torch.Size([1, 32, 32, 3]), True)
"""

from __future__ import annotations

import functools
import logging
import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import nn
from torch.autograd.profiler import record_function
from tqdm.auto import tqdm

from ..checks import ShapeError, check_number, check_shape, check_tensor
from ..mesh import safe_normalize, vertex_normals
from ..prt import bake_transfer
from ..radiance import vecmat
from ..rendering import (
    Camera,
    antialias,
    edge_neighbours,
    interpolate_pixels,
    interpolate_rows,
    rasterize,
    scatter_pixels,
    shade_fragments,
)
from ..rendering.renderer import expand_transfer
from ..rendering.shading import SHADING_MODES, transfer_kind, unshadowed_transfer
from ..sh import ambient_light, num_coeffs
from .illumination import estimate_illumination, saturation_weights
from .landmarks import LandmarkError, check_landmarks
from .losses import FitLoss
from .options import FitterOptions, FullPRTOptions, IlluminationOptions
from .pose import default_camera, pose_from_landmarks
from .result import FitResult, FitStep, record_step
from .schedule import Schedule, Stage

__all__ = ["EXPRESSION_MODES", "LIGHT_MODES", "STEP_STAGES", "Fitter", "fit"]

log = logging.getLogger(__name__)

#: Labels of the stages of one fitting iteration (``torch.profiler`` ranges; no cost when no profiler runs),
#: in order: what :func:`momoprt_torch.experiments.benchmark_fit.benchmark_fit_step` reports.
STEP_STAGES = {name: f"fit/{name}" for name in (
    "model", "normals", "transfer", "rasterize", "light", "shading", "antialias", "loss", "backward",
    "optimizer")}

LIGHT_MODES = ("closed_form", "optimise")
EXPRESSION_MODES = ("project", "sigmoid")


def _as_batch_image(target: torch.Tensor | None, name: str = "target") -> torch.Tensor | None:
    if target is None:
        return None
    if target.dim() == 3:
        target = target.unsqueeze(0)
    check_tensor(target, ("B", "H", "W", 3), name)
    return target


def _logit(x: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x) - torch.log1p(-x)


@dataclass
class _FitData:
    """What a fit matches: ``(B, H, W, 3)`` target, ``(B, 68, 2)`` landmarks and their visibility, and the
    ``(B, H, W)`` pixel mask of the image loss (each may be ``None``)."""

    target: torch.Tensor | None
    landmarks: torch.Tensor | None
    landmarks_visible: torch.Tensor | None
    pixel_mask: torch.Tensor | None


@dataclass
class _Run:
    """The running state of one :meth:`Fitter.fit` across its stages."""

    history: dict[str, list[float]] = field(default_factory=lambda: {"stage": [], "seconds": []})
    iteration: int = 0
    last_weights: dict[str, float] = field(default_factory=dict)
    warned_gradient: bool = False


def _skip_reason(stage: Stage, params: list, has_data_term: bool) -> str | None:
    """Why a stage is skipped, or ``None`` when it runs."""
    if stage.iterations == 0:
        return "no iterations"
    if not params:
        return "no parameters to optimise"
    if not has_data_term:
        return "no data term (no target / landmarks for its weights)"
    return None


def _optimizer(schedule: Schedule, stage: Stage, params: list[tuple[str, nn.Parameter]]):
    """The stage's optimiser and, for Adam, its exponential step-size decay (``None`` for L-BFGS)."""
    if (stage.optimizer or schedule.optimizer) == "lbfgs":
        return torch.optim.LBFGS([p for _, p in params], **dict(schedule.lbfgs)), None
    opt = torch.optim.Adam(
        [{"params": [p], "lr": schedule.lr[g] * stage.lr_scale, "name": g} for g, p in params]
    )
    gamma = schedule.lr_decay ** (1.0 / max(stage.iterations - 1, 1))
    return opt, torch.optim.lr_scheduler.ExponentialLR(opt, gamma)


def _stalled(totals: Sequence[float], schedule: Schedule, tolerance: float) -> bool:
    """Early stopping: the best loss of the last ``window`` iterations improves on the best before them by
    at most ``tolerance`` (relative), after ``min_iterations`` (and two windows)."""
    n, w = len(totals), schedule.window
    if n < max(schedule.min_iterations, 2 * w) or not math.isfinite(totals[-1]):
        return False
    before, recent = min(totals[: n - w]), min(totals[n - w:])
    return (before - recent) <= tolerance * max(abs(before), 1e-12)


# --------------------------------------------------------------------------------------------- the module
def _zero_padded(x: torch.Tensor, n: int) -> torch.Tensor:
    """``(B, k)`` -> ``(B, n)``: the fitted leading components, zeros after them."""
    return torch.cat([x, x.new_zeros(x.shape[0], n - x.shape[1])], 1)


def _put_start(param: torch.Tensor, value, name: str) -> None:
    """Copy a starting value into ``param``: with or without the batch dimension, coefficient vectors
    zero-padded or truncated to the fitted components."""
    v = torch.as_tensor(value, dtype=param.dtype, device=param.device)
    if v.dim() == param.dim() - 1:
        v = v.unsqueeze(0)
    n = param.shape[-1]
    if param.dim() == 2 and v.dim() == 2:
        v = _zero_padded(v, n) if v.shape[-1] < n else v[:, :n]
    try:
        param.copy_(v.expand_as(param))
    except RuntimeError as e:
        raise ShapeError(f"{name}: expected shape {tuple(param.shape)} (or without the batch), "
                         f"got {tuple(torch.as_tensor(value).shape)}") from e


def _check_modes(model, camera, shading: str, light_mode: str, expression_mode: str) -> None:
    if shading not in SHADING_MODES:
        raise ValueError(f"shading: expected one of {SHADING_MODES}, got {shading!r}")
    if light_mode not in LIGHT_MODES:
        raise ValueError(f"light_mode: expected one of {LIGHT_MODES}, got {light_mode!r}")
    if expression_mode not in EXPRESSION_MODES:
        raise ValueError(f"expression_mode: expected one of {EXPRESSION_MODES}, got {expression_mode!r}")
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a momoprt_torch.rendering.Camera, got {type(camera).__name__}")
    if model.dtype not in (torch.float32, torch.float64):
        # Adam's epsilon (1e-8) and the squared moments underflow in half precision: the first step is NaN.
        raise TypeError(f"model: fitting needs a float32 or float64 model, got {model.dtype}; "
                        "convert it with model.float()")


def _component_count(n: int | None, total: int, what: str) -> int:
    """The leading components fitted (``None``: all ``total``)."""
    n = total if n is None else int(n)
    if not 0 <= n <= total:
        raise ValueError(f"{what}: expected 0..{total} components, got {n}")
    return n


def _checked_transfer(transfer, shading: str, model, bands: int):
    """``(fixed_transfer, regression)`` of a fitter: a fixed ``(B, V, K[, K])`` tensor in the model's dtype,
    or a MoMo-PRT regression checked against the model and ``bands`` (either may be ``None``)."""
    if shading == "momo_prt" and transfer is None:
        raise ValueError("shading='momo_prt' needs transfer: a TransferRegression (or a fixed transfer "
                         "tensor)")
    if shading == "full_prt" and transfer is not None and not isinstance(transfer, torch.Tensor):
        raise TypeError("shading='full_prt': transfer must be None (bake the current shape) or a fixed "
                        f"(B, V, K[, K]) tensor, got {type(transfer).__name__}")
    if shading != "local" and isinstance(transfer, torch.Tensor):
        t = transfer.to(device=model.device, dtype=model.dtype)
        transfer_kind(t, model.num_vertices, num_coeffs(bands))
        return t, None
    if shading != "momo_prt":
        return None, None
    if not callable(transfer):
        raise TypeError(f"transfer: expected a TransferRegression or a tensor, got {type(transfer).__name__}")
    if hasattr(transfer, "check_model"):
        transfer.check_model(model)
    if getattr(transfer, "bands", bands) != bands:
        raise ValueError(f"transfer: has {transfer.bands} SH bands, the fitter uses bands={bands}")
    if getattr(transfer, "kind", "matrix") == "vector":
        warnings.warn("MoMo-PRT with vector transfer: the shading depends on the shape only through the "
                      "driving coefficients (the cosine is folded into t); matrix transfer uses the normals "
                      "of the current shape", stacklevel=3)
    return None, transfer


def _light_pixels(weight: torch.Tensor, pixel_batch: torch.Tensor, batch_size: int,
                  max_pixels: int | None) -> list[torch.Tensor]:
    """Per image, the positions of the covered pixels that count (``weight > 0``), at most ``max_pixels``
    of them, evenly strided (deterministic): 27 unknowns need far fewer than the ~10^4-10^5 pixels of a
    face."""
    keep = []
    for b in range(batch_size):
        idx = torch.nonzero((weight > 0) & (pixel_batch == b)).squeeze(1)
        if max_pixels is not None and idx.numel() > int(max_pixels):
            idx = idx[torch.linspace(0, idx.numel() - 1, int(max_pixels), device=idx.device).round().long()]
        keep.append(idx)
    return keep


def _region_weight(model, image_regions: list[str] | None) -> torch.Tensor:
    """``(V, 1)``: 1 on the vertices of ``image_regions`` (``None``: every vertex), else 0."""
    if not image_regions:
        return torch.ones(model.num_vertices, 1, dtype=model.dtype, device=model.device)
    w = model.region_mask(image_regions).to(model.dtype)
    if not bool(w.any()):
        raise ValueError(f"image_regions {image_regions}: the regions select no vertex")
    return w.reshape(-1, 1).clone()


class Fitter(nn.Module):
    """The fitting state (coefficients, pose, light as ``nn.Parameter`` s) and objective.

    Args:
        model: the :class:`~momoprt_torch.MorphableModel` (a submodule).
        camera: the fixed camera (intrinsics and placement); the head pose is composed into it with
            :meth:`Camera.with_pose`. One camera, or ``batch_size`` cameras.
        batch_size: number of images fitted at once (independent fits).
        shading: ``"local"``, ``"momo_prt"`` or ``"full_prt"``.
        transfer: ``momo_prt``: a :class:`~momoprt_torch.TransferRegression` (a submodule; its
            ``vertex_index`` selects the vertices it covers, the others are shaded unshadowed) or a fixed
            ``(B, V, K)`` / ``(B, V, K, K)`` tensor for all ``V`` model vertices; ``full_prt``: ``None``
            (bake the current shape) or a fixed tensor; ignored for local.
        loss: the :class:`FitLoss` (default ``FitLoss()``; ``configs/loss``).
        light_mode: ``"closed_form"`` or ``"optimise"`` (see the module docstring).
        bands: SH bands of the light.
        num_shape, num_expression, num_color: leading components that are fitted (default all); the
            others stay zero.
        optimise_focal: add a log-scale of the focal length as a parameter (group ``"focal"``).
        per_pixel: shade per pixel (the paper) or per vertex. The closed-form light is exact for
            per-pixel shading; per vertex it uses interpolated rows (exact for constant albedo per face).
        antialias: analytic silhouette antialiasing (outline gradients).
        cull_backfaces: skip back-facing triangles (faster).
        background: linear background colour of the rendering (scalar or 3 values).
        image_regions: model regions whose pixels enter the image loss and the light solve (``None``:
            every covered pixel).
        illumination: the closed-form light's :class:`~momoprt_torch.fitting.IlluminationOptions` (or a
            mapping of some of its fields: ``prior_weight``, ``prior_std``, ``saturation``,
            ``differentiable``, ``max_pixels``).
        full_prt: the bakes of ``shading="full_prt"``: :class:`~momoprt_torch.fitting.FullPRTOptions` (or a
            mapping of some of its fields: ``kind``, ``num_rays``, ``rebake_every``, ``workers``,
            ``regions``, ``seed``, ``offset_scale``).
        expression_mode: ``"project"`` or ``"sigmoid"`` for models with ``expression_range``.
        coefficient_bound: if set, shape and colour coefficients are clamped to ``[-b, b]`` after every
            step (standard deviations).

    Example:
        >>> from momoprt_torch import load_model
        >>> model = load_model("synthetic", resolution=24)
        >>> fitter = Fitter(model, default_camera(model, 32))
        >>> step = fitter(torch.zeros(1, 32, 32, 3))
        >>> sorted(step.terms)[:2], step.image.shape
        (['color', 'expression'], torch.Size([1, 32, 32, 3]))
    """

    def __init__(
        self,
        model,
        camera: Camera,
        *,
        batch_size: int = 1,
        shading: str = "local",
        transfer=None,
        loss: FitLoss | None = None,
        light_mode: str = FitterOptions.light_mode,
        bands: int = FitterOptions.bands,
        num_shape: int | None = FitterOptions.num_shape,
        num_expression: int | None = FitterOptions.num_expression,
        num_color: int | None = FitterOptions.num_color,
        optimise_focal: bool = FitterOptions.optimise_focal,
        per_pixel: bool = FitterOptions.per_pixel,
        antialias: bool = FitterOptions.antialias,
        cull_backfaces: bool = FitterOptions.cull_backfaces,
        background: float | Sequence[float] = FitterOptions.background,
        image_regions: Sequence[str] | None = FitterOptions.image_regions,
        illumination: Mapping[str, Any] | None = None,
        full_prt: Mapping[str, Any] | None = None,
        expression_mode: str = FitterOptions.expression_mode,
        coefficient_bound: float | None = FitterOptions.coefficient_bound,
    ) -> None:
        super().__init__()
        _check_modes(model, camera, shading, light_mode, expression_mode)
        b = check_number(batch_size, "batch_size", minimum=1, integer=True)
        if camera.batch_size not in (1, b):
            raise ShapeError(f"camera: expected 1 or {b} cameras, got {camera.batch_size}")
        self.model = model
        dt, dev = model.dtype, model.device
        self.base_camera = camera.to(device=dev, dtype=dt)
        self.batch_size = b
        self.shading = shading
        self.light_mode = light_mode
        self.bands = check_number(bands, "bands", minimum=1, integer=True)
        self.per_pixel = bool(per_pixel)
        self.antialias = bool(antialias)
        self.cull_backfaces = bool(cull_backfaces)
        self.optimise_focal = bool(optimise_focal)
        self.expression_mode = expression_mode
        self.coefficient_bound = check_number(
            coefficient_bound, "coefficient_bound", minimum=0, strict=True, allow_none=True
        )
        self.loss = loss if loss is not None else FitLoss(bands=self.bands)
        self.illumination = IlluminationOptions.coerce(illumination)
        # fewer rows than light coefficients per channel would leave the solve to the prior alone
        check_number(self.illumination.max_pixels, "illumination.max_pixels", minimum=num_coeffs(self.bands),
                     integer=True, allow_none=True)
        self.full_prt = FullPRTOptions.coerce(full_prt)
        if image_regions is not None and not list(image_regions):
            raise ValueError(
                "image_regions: expected region names, or None for every covered pixel; got an empty list"
            )
        self.image_regions = list(image_regions) if image_regions is not None else None
        if self.full_prt.regions is not None and shading == "full_prt":
            # unknown names fail here, not at the first bake
            model.region_mask(list(self.full_prt.regions))
        ks = _component_count(num_shape, model.num_shape, "num_shape")
        ke = _component_count(num_expression, model.num_expression, "num_expression")
        kc = _component_count(num_color, model.num_color, "num_color")
        k = num_coeffs(self.bands)
        self.shape = nn.Parameter(torch.zeros(b, ks, dtype=dt, device=dev))
        self.expression = nn.Parameter(torch.zeros(b, ke, dtype=dt, device=dev))
        if model.expression_range is not None and expression_mode == "sigmoid":
            lo, hi = model.expression_range
            with torch.no_grad():
                self.expression.copy_(_logit(torch.full_like(self.expression, (0.0 - lo) / (hi - lo))))
        self.color = nn.Parameter(torch.zeros(b, kc, dtype=dt, device=dev))
        self.rotation = nn.Parameter(torch.zeros(b, 3, dtype=dt, device=dev))
        self.translation = nn.Parameter(torch.zeros(b, 3, dtype=dt, device=dev))
        self.log_focal = nn.Parameter(torch.zeros(b, 1, dtype=dt, device=dev))

        self.light = nn.Parameter(
            ambient_light(self.bands, 0.5, dtype=dt, device=dev).expand(b, k, 3).clone()
        )
        self._light_initialised = False

        self._fixed_transfer, regression = _checked_transfer(transfer, shading, model, self.bands)
        if regression is not None:
            self.regression = regression
        self._bake_cache: tuple[torch.Tensor, torch.Tensor] | None = None
        self.bake_seconds = 0.0
        self.num_bakes = 0

        lm = model.landmarks
        self.register_buffer("landmark_index", lm.clamp_min(0).clone())
        self.register_buffer("landmark_exists", (lm >= 0).clone())
        self.register_buffer("region_weight", _region_weight(model, self.image_regions))
        bg = torch.as_tensor(background, dtype=dt).reshape(-1)
        if bg.numel() not in (1, 3):
            raise ShapeError(f"background: expected a scalar or 3 values, got {tuple(bg.shape)}")
        self.register_buffer("background", bg.expand(3).clone().to(dev))
        self.register_buffer(
            "neighbours",
            edge_neighbours(model.faces)
            if self.antialias
            else torch.zeros(0, 3, dtype=torch.int64, device=dev),
        )

    # ------------------------------------------------------------------ parameters -> model quantities
    def parameter_groups(self) -> dict[str, nn.Parameter]:
        """Every parameter group by name (see :data:`PARAMETER_GROUPS`)."""
        return {
            "shape": self.shape,
            "expression": self.expression,
            "color": self.color,
            "rotation": self.rotation,
            "translation": self.translation,
            "focal": self.log_focal,
            "light": self.light,
        }

    def expression_values(self) -> torch.Tensor:
        """``(B, Ke')`` expression coefficients (blendshape weights kept in range)."""
        rng = self.model.expression_range
        if rng is None:
            return self.expression
        lo, hi = rng
        if self.expression_mode == "sigmoid":
            return lo + (hi - lo) * torch.sigmoid(self.expression)
        # Projection keeps the parameter in range; the clamp only guards against a caller's edits.
        return self.expression.clamp(lo, hi)

    def full_coefficients(self) -> dict[str, torch.Tensor]:
        """Model-length ``shape``, ``expression``, ``color`` (unfitted components zero), detached."""
        m = self.model
        return {
            "shape": _zero_padded(self.shape.detach(), m.num_shape),
            "expression": _zero_padded(self.expression_values().detach(), m.num_expression),
            "color": _zero_padded(self.color.detach(), m.num_color),
        }

    def vertices(self) -> torch.Tensor:
        """``(B, V, 3)`` model-space vertices (mm)."""
        return self.model(self.shape, self.expression_values())

    def albedo(self) -> torch.Tensor:
        """``(B, V, 3)`` linear albedo."""
        return self.model.albedo(self.color)

    def camera(self) -> Camera:
        """The posed camera (model space -> camera), with the fitted focal scale."""
        cam = self.base_camera.with_pose(self.rotation, self.translation)
        if self.optimise_focal:
            cam = replace(cam, focal=cam.focal * torch.exp(self.log_focal))
        return cam

    # ------------------------------------------------------------------ initialisation
    @torch.no_grad()
    def initialise(
        self,
        shape=None,
        expression=None,
        color=None,
        axis_angle=None,
        translation=None,
        light=None,
        focal_scale=None,
    ) -> Fitter:
        """Set starting values (``(B, K')`` or ``(K',)`` coefficients, longer ones truncated to the fitted
        components; ``(B, 3)`` / ``(3,)`` pose; ``(K, 3)`` / ``(B, K, 3)`` light). Returns ``self``."""
        if shape is not None:
            _put_start(self.shape, shape, "shape")
        if expression is not None:
            rng = self.model.expression_range
            e = torch.as_tensor(expression, dtype=self.expression.dtype)
            if rng is not None:
                lo, hi = rng
                e = e.clamp(lo, hi)
                if self.expression_mode == "sigmoid":
                    e = _logit((e - lo) / (hi - lo))
            _put_start(self.expression, e, "expression")
        if color is not None:
            _put_start(self.color, color, "color")
        if axis_angle is not None:
            _put_start(self.rotation, axis_angle, "axis_angle")
        if translation is not None:
            _put_start(self.translation, translation, "translation")
        if light is not None:
            _put_start(self.light, light, "light")
            self._light_initialised = True
        if focal_scale is not None:
            _put_start(
                self.log_focal,
                torch.log(torch.as_tensor(focal_scale, dtype=self.log_focal.dtype)).reshape(-1, 1),
                "focal_scale",
            )
        return self

    @torch.no_grad()
    def initialise_pose_from_landmarks(
        self, landmarks: torch.Tensor, visible: torch.Tensor | None = None
    ) -> Fitter:
        """Closed-form pose (:func:`pose_from_landmarks`) of the current shape from ``(B, 68, 2)`` targets."""
        lm = landmarks if landmarks.dim() == 3 else landmarks.unsqueeze(0)
        check_tensor(lm, (None, 68, 2), "landmarks", finite=False)
        verts = self.vertices()
        for i in range(self.batch_size):
            bi = min(i, lm.shape[0] - 1)
            valid = self.landmark_exists.clone()
            if visible is not None:
                vis = visible if visible.dim() == 2 else visible.unsqueeze(0)
                valid = valid & vis[min(i, vis.shape[0] - 1)].bool()
            cam = self.base_camera if self.base_camera.batch_size == 1 else _camera_row(self.base_camera, i)
            aa, tr = pose_from_landmarks(verts[i, self.landmark_index], lm[bi], cam, valid)
            self.rotation[i] = aa
            self.translation[i] = tr
        return self

    @torch.no_grad()
    def project(self) -> None:
        """Apply the constraints after an optimiser step (expression range, coefficient bound)."""
        rng = self.model.expression_range
        if rng is not None and self.expression_mode == "project":
            self.expression.clamp_(*rng)
        if self.coefficient_bound is not None:
            self.shape.clamp_(-self.coefficient_bound, self.coefficient_bound)
            self.color.clamp_(-self.coefficient_bound, self.coefficient_bound)
            if rng is None:
                self.expression.clamp_(-self.coefficient_bound, self.coefficient_bound)

    # ------------------------------------------------------------------ transfer
    def _baked_vertices(self) -> torch.Tensor:
        regions = self.full_prt.regions
        if regions:
            return torch.nonzero(self.model.region_mask(list(regions)).cpu()).squeeze(1)
        return torch.arange(self.model.num_vertices)

    @torch.no_grad()
    def rebake(self) -> None:
        """Bake the transfer of the current shape(s) with embree (full PRT; no gradient)."""
        t0 = time.perf_counter()
        verts = self.vertices().detach()
        index = self._baked_vertices()
        opts = self.full_prt
        rows = []
        for b in range(verts.shape[0]):
            res = bake_transfer(
                verts[b].cpu(),
                self.model.faces.cpu(),
                bands=self.bands,
                kind=opts.kind,
                num_rays=opts.num_rays,
                vertex_mask=index,
                seed=opts.seed,
                workers=opts.workers,
                progress=False,
                return_ao=False,
                offset_scale=float(opts.offset_scale),
            )
            rows.append(res.transfer)
        t = torch.stack(rows).to(device=verts.device, dtype=verts.dtype)
        self._bake_cache = (t, index.to(verts.device))
        self.bake_seconds += time.perf_counter() - t0
        self.num_bakes += 1

    def transfer(self, normals: torch.Tensor) -> torch.Tensor | None:
        """The transfer of the current state for all vertices (``None`` for local shading)."""
        t, index = self.transfer_rows()
        if t is None:
            return None
        t = t.to(normals.dtype)
        return t if index is None else expand_transfer(t, index, normals)

    def transfer_rows(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The transfer of the current state on the vertices it covers: ``(t, index)`` with ``t`` of shape
        ``(1, S, K[, K])`` or ``(S, K[, K])`` and ``index`` the ``(S,)`` vertex ids of its rows, the others
        unshadowed; ``index`` is ``None`` when ``t`` covers every vertex, ``t`` is ``None`` for local
        shading. What :meth:`forward` shades with: the unshadowed rest costs no transfer rows."""
        if self.shading == "local":
            return None, None
        if self._fixed_transfer is not None:
            return self._fixed_transfer, None
        if self.shading == "momo_prt":
            reg = self.regression
            t = reg(reg.theta_from_coefficients(self.shape, self.expression_values()))
            index = getattr(reg, "vertex_index", None)
            if index is not None and reg.num_vertices != self.model.num_vertices:
                return t, index
            return t, None
        if self._bake_cache is None:
            self.rebake()
        t, index = self._bake_cache
        return t, (index if index.numel() != self.model.num_vertices else None)

    # ------------------------------------------------------------------ light
    def closed_form_light(self, fragments, normals, albedo, transfer, target, pixel_weight,
                          transfer_vertices: torch.Tensor | None = None) -> torch.Tensor:
        """Shadow-aware least-squares light ``(B, K, 3)`` from the covered pixels (Eq. 8-9).

        ``transfer`` covers every vertex, or, with ``transfer_vertices``, those vertices only (the others
        unshadowed, as :meth:`transfer_rows` gives it).

        With ``illumination.differentiable`` False the solve runs without autograd. For the L2
        objective the solved light is a minimiser, so its derivative does not change the gradient
        (envelope theorem); with a robust image loss it is an approximation that saves most of the
        backward cost of the per-pixel rows.
        """
        args = (fragments, normals, albedo, transfer, target, pixel_weight, transfer_vertices)
        if not self.illumination.differentiable:
            with torch.no_grad():
                return self._closed_form_light(*args)
        return self._closed_form_light(*args)

    def _closed_form_light(self, fragments, normals, albedo, transfer, target, pixel_weight,
                           transfer_vertices) -> torch.Tensor:
        opts = self.illumination
        obs_all = target.reshape(-1, 3).index_select(0, fragments.pixel_index)
        w_all = pixel_weight
        if opts.saturation is not None:
            w_all = w_all * saturation_weights(obs_all, high=float(opts.saturation))
        keep = _light_pixels(w_all, fragments.pixel_batch, fragments.triangle_id.shape[0], opts.max_pixels)
        sel_all = torch.cat(keep)
        sub = fragments.select(sel_all)
        obs, w = obs_all[sel_all], w_all[sel_all]
        alb = interpolate_pixels(albedo, sub)
        kind, rows, normals_px = self._light_rows(sub, normals, transfer, transfer_vertices)
        lights = []
        start = 0
        for b, idx in enumerate(keep):
            sl = slice(start, start + idx.numel())
            start += idx.numel()
            prior = self.light[b].detach() if self._light_initialised else None
            lights.append(
                estimate_illumination(
                    obs[sl],
                    alb[sl],
                    None if rows is None else rows[sl],
                    kind,
                    None if normals_px is None else normals_px[sl],
                    weights=w[sl],
                    prior=prior,
                    prior_weight=float(opts.prior_weight),
                    prior_std=opts.prior_std,
                    bands=self.bands,
                )
            )
        return torch.stack(lights)

    def _light_rows(self, sub, normals, transfer, transfer_vertices):
        """``(kind, rows, normals)`` of :func:`estimate_illumination` at the solve's pixels ``sub``: the
        interpolated normals for local shading, else the vector rows ``(N, K)`` as the shader forms them."""
        k = num_coeffs(self.bands)
        if transfer is None:
            return "local", None, safe_normalize(interpolate_pixels(normals, sub))
        rows_of = normals.shape[1] if transfer_vertices is None else transfer_vertices.numel()
        if transfer_kind(transfer, rows_of, k) == "vector":
            if transfer_vertices is not None:
                transfer = expand_transfer(transfer, transfer_vertices, normals)
            t = transfer if transfer.dim() == 3 else transfer.unsqueeze(0)
            return "vector", interpolate_pixels(t, sub), None
        # Matrix rows (A_l Y(n_p))^T T_p with T_p and n_p interpolated exactly as the shader does;
        # contracted here in the working dtype so that only (N, K) rows reach the float64 solve.
        t = transfer if transfer.dim() == 4 else transfer.unsqueeze(0)
        lobe = unshadowed_transfer(safe_normalize(interpolate_pixels(normals, sub)).to(t.dtype), self.bands,
                                   "vector")
        if transfer_vertices is None:
            tp = interpolate_pixels(t.reshape(t.shape[0], t.shape[1], k * k), sub).view(-1, k, k)
            return "vector", vecmat(lobe, tp), None
        # T = I off the covered rows: lobe + lobe (T - I)_p, the residual read from the rows themselves (a
        # zero row for uncovered vertices), never a (V, K, K) tensor
        resid = (t - torch.eye(k, dtype=t.dtype, device=t.device)).flatten(-2)
        rp = interpolate_rows(resid, transfer_vertices, normals.shape[1], sub).view(-1, k, k)
        return "vector", lobe + vecmat(lobe, rp), None

    # ------------------------------------------------------------------ objective
    def project_landmarks(self, vertices: torch.Tensor, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 68, 2)`` projected landmarks and ``(B, 68)`` validity (on the model, in front of the
        camera)."""
        return self._project(vertices[:, self.landmark_index], camera)

    def _project(self, pts: torch.Tensor, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`project_landmarks` of the ``(B, 68, 3)`` landmark vertices themselves."""
        if pts.shape[0] != self.batch_size:
            pts = pts.expand(self.batch_size, -1, -1)
        pc = camera.world_to_camera(pts)
        z = pc[..., 2:3]
        near = max(camera.near, 1e-6)
        front = (z[..., 0] > near) | torch.tensor(camera.orthographic, device=z.device)
        # Behind-camera points would project through infinity: a safe depth keeps values and gradients finite.
        zs = torch.where(z > near, z, torch.full_like(z, near)) if not camera.orthographic else z
        uv = camera.project(torch.cat([pc[..., :2], zs], -1))
        return uv, front & self.landmark_exists

    def _render(self, verts, cam, albedo, target, pixel_mask):
        """One rendering of the current state: ``(image, mask, pixel weight image, light)``, the light
        solved in closed form from ``target`` (when given and ``light_mode`` says so)."""
        bsz = verts.shape[0]
        faces = self.model.faces
        with record_function(STEP_STAGES["normals"]):
            normals = vertex_normals(verts, faces)
        with record_function(STEP_STAGES["transfer"]):
            transfer, transfer_index = self.transfer_rows()
            if transfer is not None:
                transfer = transfer.to(normals.dtype)
        with record_function(STEP_STAGES["rasterize"]):
            frags = rasterize(verts, faces, cam, cull_backfaces=self.cull_backfaces)
            # Barycentrics can be a hair outside [0, 1] at edges: clamp the soft region weight.
            pw = interpolate_pixels(self.region_weight, frags)[:, 0].clamp(0.0, 1.0)
            pm = None
            if pixel_mask is not None:
                pm = (pixel_mask if pixel_mask.dim() == 3 else pixel_mask.unsqueeze(0)).to(verts.dtype)
                check_tensor(pm, (None, cam.height, cam.width), "pixel_mask")
                pm = pm.expand(bsz, -1, -1)
                pw = pw * pm.reshape(-1).index_select(0, frags.pixel_index)
        with record_function(STEP_STAGES["light"]):
            if self.light_mode == "closed_form" and target is not None:
                light = self.closed_form_light(frags, normals, albedo, transfer, target, pw, transfer_index)
            else:
                light = self.light
        with record_function(STEP_STAGES["shading"]):
            radiance, _ = shade_fragments(frags, normals, albedo.expand(bsz, -1, -1), light, transfer,
                                          self.per_pixel, transfer_vertices=transfer_index)
            image = scatter_pixels(radiance, frags, self.background)
        if self.antialias:
            with record_function(STEP_STAGES["antialias"]):
                image = antialias(image, frags, verts, faces, cam, self.neighbours)
        weight_img = pm if pm is not None else scatter_pixels(pw.unsqueeze(-1), frags, 0.0)[..., 0]
        return image, frags.mask, weight_img, light

    def forward(
        self,
        target: torch.Tensor | None = None,
        landmarks: torch.Tensor | None = None,
        landmarks_visible: torch.Tensor | None = None,
        weights: Mapping[str, float] | None = None,
        render_image: bool | None = None,
        pixel_mask: torch.Tensor | None = None,
    ) -> FitStep:
        """Evaluate the objective.

        Args:
            target: ``(B, H, W, 3)`` linear target image (the camera's size), or ``None``.
            landmarks: ``(B, 68, 2)`` target landmarks (pixels; NaN = missing), or ``None``.
            landmarks_visible: ``(B, 68)`` bool.
            weights: :class:`FitLoss` weight overrides.
            render_image: render even when the image term is off (default: only when it is on).
            pixel_mask: ``(B, H, W)`` weights of the *target's* pixels in the image loss (e.g. a skin
                segmentation, or :func:`~momoprt_torch.fitting.landmarks.landmark_face_mask`). Given, the
                image loss covers exactly these pixels whatever the fit renders there (its background
                included), so the fit cannot leave badly explained pixels out by moving its own face region;
                the light solve uses the covered pixels inside it (times the ``image_regions`` weight).
                ``None``: the fit's own face-region pixels.
        """
        wts = dict(self.loss.weights)
        wts.update(weights or {})
        image_on = wts.get("image", 0.0) != 0.0 and target is not None
        do_render = image_on if render_image is None else (render_image or image_on)
        bsz = self.batch_size
        with record_function(STEP_STAGES["model"]):
            cam = self.camera()
            if do_render:
                verts = self.vertices()
                uv, lm_valid = self.project_landmarks(verts, cam)
            else:  # a step without an image needs the landmark vertices alone
                verts = None
                uv, lm_valid = self._project(self.model.vertices_at(self.landmark_index, self.shape,
                                                                    self.expression_values()), cam)
        vis = lm_valid
        if landmarks is not None:
            lmt = landmarks if landmarks.dim() == 3 else landmarks.unsqueeze(0)
            check_tensor(lmt, (None, 68, 2), "landmarks", finite=False)
            lmt = lmt.to(uv.dtype).expand(bsz, -1, -1)
            if landmarks_visible is not None:
                lv = landmarks_visible if landmarks_visible.dim() == 2 else landmarks_visible.unsqueeze(0)
                vis = vis & lv.bool().to(vis.device)
        else:
            lmt = None
        if target is not None:
            target = _as_batch_image(target)
            check_tensor(target, (bsz if target.shape[0] != 1 else 1, cam.height, cam.width, 3), "target")
            target = target.to(self.model.dtype).expand(bsz, -1, -1, -1)
        image = mask = pixel_weight_img = light = None
        if do_render:
            with record_function(STEP_STAGES["model"]):
                albedo = self.albedo()
            image, mask, pixel_weight_img, light = self._render(verts.expand(bsz, -1, -1), cam, albedo,
                                                                target, pixel_mask)
        elif self.light_mode == "optimise":
            light = self.light
        coeffs = {"shape": self.shape, "expression": self.expression_values(), "color": self.color}
        loss_light = light if self.light_mode == "optimise" else None
        with record_function(STEP_STAGES["loss"]):
            total, terms = self.loss(
                rendered=image if image_on else None,
                target=target if image_on else None,
                mask=pixel_weight_img,
                landmarks_projected=uv if lmt is not None else None,
                landmarks_target=lmt,
                landmarks_visible=vis,
                image_size=(cam.height, cam.width),
                coefficients=coeffs,
                light=loss_light,
                weights=weights,
            )
        return FitStep(total, terms, image, mask, pixel_weight_img, light, uv, lm_valid)

    # ------------------------------------------------------------------ optimisation
    def _stage_params(self, stage: Stage) -> list[tuple[str, nn.Parameter]]:
        out = []
        for g in stage.optimise:
            if g == "light" and self.light_mode != "optimise":
                continue
            if g == "focal" and not self.optimise_focal:
                continue
            p = self.parameter_groups()[g]
            if p.numel() == 0:
                continue
            out.append((g, p))
        return out

    def fit(
        self,
        target: torch.Tensor | None = None,
        landmarks: torch.Tensor | None = None,
        landmarks_visible: torch.Tensor | None = None,
        schedule: Schedule | str | Mapping | None = None,
        optimizer: str | None = None,
        progress: bool = True,
        callback: Callable[[int, FitStep], None] | None = None,
        pixel_mask: torch.Tensor | None = None,
    ) -> FitResult:
        """Run the schedule; returns a :class:`FitResult` (see :func:`fit` for the arguments)."""
        t_start = time.perf_counter()
        cpu_start = time.process_time()
        schedule = Schedule.coerce(schedule, optimizer)
        data = self._fit_data(target, landmarks, landmarks_visible, pixel_mask)
        run = _Run()
        setup_s = time.perf_counter() - t_start
        stages = [self._run_stage(i, stage, schedule, data, run, progress, callback)
                  for i, stage in enumerate(schedule.stages)]
        t_final = time.perf_counter()
        if self._bakes_current_shape(data) and run.iteration > 0:
            self.rebake()  # the final render with the bake of the final shape
        with torch.no_grad():
            final = self(data.target, data.landmarks, data.landmarks_visible,
                         weights=run.last_weights or None, render_image=True, pixel_mask=data.pixel_mask)
        secs = run.history["seconds"]
        timings = {
            "total_s": time.perf_counter() - t_start,
            "cpu_total_s": time.process_time() - cpu_start,
            "setup_s": setup_s,
            "final_render_s": time.perf_counter() - t_final,
            "iterations": len(secs),
            "mean_iteration_s": float(sum(secs) / len(secs)) if secs else 0.0,
            "median_iteration_s": float(sorted(secs)[len(secs) // 2]) if secs else 0.0,
            "bake_s": self.bake_seconds,
            "bakes": self.num_bakes,
        }
        # non-finite parameters are never a result; an empty face is checked by callers that need one
        return self._result(final, run.history, stages, timings, schedule.optimizer).check(require_face=False)

    def _fit_data(self, target, landmarks, landmarks_visible, pixel_mask) -> _FitData:
        """The fit's targets, checked against the camera and batch and moved to the model's device."""
        dev, dt = self.shape.device, self.shape.dtype
        h, w = self.base_camera.height, self.base_camera.width
        target = _as_batch_image(target)
        if target is not None:
            target = target.to(device=dev, dtype=dt)
            if target.shape[1:3] != (h, w):
                raise ShapeError(
                    f"target: expected {h}x{w} images (the camera's size), got {tuple(target.shape)}"
                )
            if target.shape[0] not in (1, self.batch_size):
                raise ShapeError(f"target: expected batch 1 or {self.batch_size}, got {tuple(target.shape)}")
            if not bool(torch.isfinite(target).all()):
                raise ValueError("target: expected finite pixel values (replace NaN/inf before fitting)")
        if landmarks is not None:
            landmarks = landmarks.to(device=dev, dtype=dt)
            check_landmarks(landmarks, self.base_camera.image_size, landmarks_visible)
        if pixel_mask is not None:
            pixel_mask = pixel_mask if pixel_mask.dim() == 3 else pixel_mask.unsqueeze(0)
            pixel_mask = pixel_mask.to(device=dev, dtype=dt)
            check_tensor(pixel_mask, (None, h, w), "pixel_mask")
            if not bool((pixel_mask > 0).any()):
                raise ValueError("pixel_mask: selects no pixel")
        return _FitData(target, landmarks, landmarks_visible, pixel_mask)

    def _bakes_current_shape(self, data: _FitData) -> bool:
        return self.shading == "full_prt" and self._fixed_transfer is None and data.target is not None

    def _run_stage(self, index: int, stage: Stage, schedule: Schedule, data: _FitData, run: _Run,
                   progress: bool, callback) -> dict:
        """Optimise one stage until its iterations run out or its loss stalls; returns its record for
        :attr:`FitResult.stages`."""
        weights = {**self.loss.weights, **stage.weights}
        image_on = weights.get("image", 0.0) != 0.0 and data.target is not None
        landmarks_on = weights.get("landmarks", 0.0) != 0.0 and data.landmarks is not None
        params = self._stage_params(stage)
        info = {"name": stage.name, "iterations": 0, "stopped_early": False, "seconds": 0.0, "skipped": None}
        info["skipped"] = _skip_reason(stage, params, image_on or landmarks_on)
        if info["skipped"]:
            log.info("fit: skipping stage %r: %s", stage.name, info["skipped"])
            return info
        run.last_weights = stage.weights
        t_stage = time.perf_counter()
        if self.light_mode == "optimise" and image_on and not self._light_initialised:
            with torch.no_grad():
                est = self._initial_light(data.target)
                if est is not None:
                    self.light.copy_(est)
            self._light_initialised = True
        opt, decay = _optimizer(schedule, stage, params)
        tolerance = schedule.tolerance if stage.tolerance is None else stage.tolerance
        rebake_every = self.full_prt.rebake_every
        totals: list[float] = []
        bar = tqdm(range(stage.iterations), desc=f"fit {stage.name}", disable=not progress, leave=False)
        for it in bar:
            t_it = time.perf_counter()
            if image_on and self._bakes_current_shape(data) and (
                self._bake_cache is None or run.iteration % rebake_every == 0
            ):
                self.rebake()
            step = self._iterate(opt, decay, stage, params, data, run)
            record_step(run.history, step.terms, index, time.perf_counter() - t_it)
            totals.append(float(step.terms["total"]))
            if callback is not None:
                callback(run.iteration, step)
            run.iteration += 1
            if progress:
                bar.set_postfix({k: f"{float(v):.4g}" for k, v in step.terms.items()
                                 if k in ("total", "image", "landmarks")})
            info["iterations"] = it + 1
            if _stalled(totals, schedule, tolerance):
                info["stopped_early"] = True
                break
        bar.close()
        info["seconds"] = time.perf_counter() - t_stage
        return info

    def _iterate(self, opt, decay, stage: Stage, params, data: _FitData, run: _Run) -> FitStep:
        """One optimiser iteration (an L-BFGS one may evaluate the objective several times); returns the
        last evaluation."""
        last: list[FitStep] = []
        closure = functools.partial(self._evaluate, opt, stage, params, data, run, last)
        if decay is not None:  # Adam
            closure()
            with record_function(STEP_STAGES["optimizer"]):
                opt.step()
                decay.step()
        else:
            opt.step(closure)
        with record_function(STEP_STAGES["optimizer"]):
            self.project()
        return last[-1]

    def _evaluate(self, opt, stage: Stage, params, data: _FitData, run: _Run, last: list) -> torch.Tensor:
        """The optimiser's closure: loss and gradients at the current parameters (non-finite gradients
        zeroed, with one warning per fit)."""
        opt.zero_grad(set_to_none=True)
        step = self(data.target, data.landmarks, data.landmarks_visible, weights=stage.weights,
                    pixel_mask=data.pixel_mask)
        with record_function(STEP_STAGES["backward"]):
            step.total.backward()
        for _, p in params:
            if p.grad is not None and not bool(torch.isfinite(p.grad).all()):
                if not run.warned_gradient:
                    log.warning("fit: non-finite gradient in stage %r (zeroed)", stage.name)
                    run.warned_gradient = True
                p.grad = torch.nan_to_num(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
        last.append(step)
        return step.total

    @torch.no_grad()
    def _initial_light(self, target: torch.Tensor) -> torch.Tensor | None:
        saved = self.light_mode
        self.light_mode = "closed_form"
        try:
            step = self(target, weights={"image": 1.0})
        finally:
            self.light_mode = saved
        return step.light

    def _result(self, final: FitStep, history, stages, timings, optimizer) -> FitResult:
        cam = self.camera().detach()
        coeffs = self.full_coefficients()
        verts = self.vertices().detach()
        light = final.light.detach() if final.light is not None else self.light.detach()
        return FitResult(
            shape=coeffs["shape"],
            expression=coeffs["expression"],
            color=coeffs["color"],
            axis_angle=self.rotation.detach().clone(),
            translation=self.translation.detach().clone(),
            light=light.clone(),
            focal=cam.focal.clone(),
            camera=cam,
            vertices=verts,
            albedo=self.albedo().detach(),
            image=final.image.detach(),
            mask=final.mask,
            image_weight=final.image_weight.detach(),
            landmarks=final.landmarks.detach(),
            history=history,
            stages=stages,
            timings=timings,
            shading=self.shading,
            light_mode=self.light_mode,
            optimizer=optimizer,
        )

    def extra_repr(self) -> str:
        return (
            f"batch_size={self.batch_size}, shading={self.shading!r}, light_mode={self.light_mode!r}, "
            f"shape={self.shape.shape[1]}, expression={self.expression.shape[1]}, "
            f"color={self.color.shape[1]}, "
            f"per_pixel={self.per_pixel}, optimise_focal={self.optimise_focal}"
        )


def _camera_row(camera: Camera, i: int) -> Camera:
    return replace(
        camera,
        focal=camera.focal[i : i + 1],
        principal=camera.principal[i : i + 1],
        rotation=camera.rotation[i : i + 1],
        translation=camera.translation[i : i + 1],
    )


# --------------------------------------------------------------------------------------------- the function
def fit(
    target_image: torch.Tensor | None,
    model,
    camera: Camera | None = None,
    landmarks: torch.Tensor | None = None,
    landmarks_visible: torch.Tensor | None = None,
    *,
    shading: str = "local",
    transfer=None,
    schedule: Schedule | str | Mapping | None = None,
    loss: FitLoss | None = None,
    optimizer: str | None = None,
    light_mode: str = FitterOptions.light_mode,
    init: Mapping[str, Any] | None = None,
    init_pose: str = "auto",
    progress: bool = True,
    seed: int = 0,
    callback: Callable[[int, FitStep], None] | None = None,
    pixel_mask: torch.Tensor | None = None,
    **options,
) -> FitResult:
    """Fit a morphable model to one image (or a batch) by analysis-by-synthesis.

    Args:
        target_image: ``(H, W, 3)`` or ``(B, H, W, 3)`` linear RGB (decode sRGB first, e.g. with
            :func:`momoprt_torch.io.read_image`), or ``None`` for a landmarks-only fit (then ``camera``
            gives the image size).
        model: the :class:`~momoprt_torch.MorphableModel`.
        camera: the camera (default :func:`default_camera` at the target's size).
        landmarks: ``(68, 2)`` or ``(B, 68, 2)`` iBUG targets in pixels (package convention, NaN =
            missing; points outside the image are ignored), e.g. from
            :func:`~momoprt_torch.fitting.read_landmarks`.
        landmarks_visible: ``(68,)`` or ``(B, 68)`` bool.
        shading: ``"local"``, ``"momo_prt"`` or ``"full_prt"``.
        transfer: a :class:`~momoprt_torch.TransferRegression` for ``momo_prt``, or a fixed transfer tensor;
            ``full_prt`` bakes the current shape when ``None``.
        schedule: a :class:`Schedule`, a preset name (``"default"``, ``"fast"``) or a dict
            (``configs/fit``).
        loss: the :class:`FitLoss` (default weights of ``configs/loss/default.yaml``).
        optimizer: ``"adam"`` or ``"lbfgs"`` (overrides the schedule's).
        light_mode: ``"closed_form"`` (default) or ``"optimise"``.
        init: starting values for :meth:`Fitter.initialise` (``shape``, ``expression``, ``color``,
            ``axis_angle``, ``translation``, ``light``, ``focal_scale``).
        init_pose: ``"auto"`` (from the landmarks when they are given and ``init`` has no pose),
            ``"landmarks"`` or ``"none"``.
        progress: tqdm progress bars.
        seed: seeds torch's global generator (the fit itself draws no random numbers; given for
            reproducible callers).
        callback: called as ``callback(iteration, step)`` after every step.
        pixel_mask: ``(H, W)`` / ``(B, H, W)`` target pixels of the image loss (see :meth:`Fitter.forward`);
            ``None``: the fit's own ``image_regions`` pixels.
        **options: further :class:`Fitter` arguments (``num_shape``, ``optimise_focal``, ``per_pixel``,
            ``antialias``, ``image_regions``, ``illumination``, ``full_prt``, ``expression_mode``, ...).

    Returns:
        :class:`FitResult`.
    """
    torch.manual_seed(int(seed))
    target = _as_batch_image(target_image)
    if camera is None:
        if target is None:
            raise ValueError("fit: give a camera when there is no target image")
        camera = default_camera(model, target.shape[2], target.shape[1])
    bsz = target.shape[0] if target is not None else 1
    if landmarks is not None:
        lm = landmarks if landmarks.dim() == 3 else landmarks.unsqueeze(0)
        check_shape(lm, (None, 68, 2), "landmarks")
        bsz = max(bsz, lm.shape[0])
        check_landmarks(lm, camera.image_size, landmarks_visible)  # before any work, and before the pose
    bsz = max(bsz, camera.batch_size)
    fitter = Fitter(
        model,
        camera,
        batch_size=bsz,
        shading=shading,
        transfer=transfer,
        loss=loss,
        light_mode=light_mode,
        **options,
    )
    init = dict(init or {})
    if init:
        fitter.initialise(**init)
    if init_pose not in ("auto", "landmarks", "none"):
        raise ValueError(f"init_pose: expected 'auto', 'landmarks' or 'none', got {init_pose!r}")
    has_pose = "axis_angle" in init or "translation" in init
    if landmarks is not None and init_pose == "landmarks":
        fitter.initialise_pose_from_landmarks(landmarks.to(model.dtype), landmarks_visible)
    elif landmarks is not None and init_pose == "auto" and not has_pose:
        try:
            fitter.initialise_pose_from_landmarks(landmarks.to(model.dtype), landmarks_visible)
        except LandmarkError:
            raise  # bad target landmarks: fitting them would push the face out of view
        except ValueError as e:  # too few landmarks on the model: keep the camera's default pose
            warnings.warn(
                f"fit: no pose from the landmarks ({e}); starting from the initial pose", stacklevel=2
            )
    elif init_pose == "landmarks":
        raise ValueError("init_pose='landmarks' needs landmarks")
    return fitter.fit(
        target,
        landmarks,
        landmarks_visible,
        schedule=schedule,
        optimizer=optimizer,
        progress=progress,
        callback=callback,
        pixel_mask=pixel_mask,
    )
