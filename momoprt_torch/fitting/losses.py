"""Fitting losses: kornia image loss, landmark reprojection, coefficient priors, light regularisation.

Images in this package are channels-last ``(B, H, W, 3)`` linear RGB; the kornia parts work on
``(B, 3, H, W)`` and the conversion happens inside. Every masked mean here returns exactly 0 (with a
zero, finite gradient) when its mask is empty, so a face that leaves the image or a frame without
landmarks does not produce NaN.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import kornia.losses
import torch
from kornia.geometry.transform import build_pyramid
from torch import nn

from ..checks import ShapeError, check_shape, check_tensor
from ..io import linear_to_srgb
from ..sh import bands_from_coeffs, fibonacci_sphere, irradiance
from .illumination import band_of_coefficients
from .landmarks import landmark_group_mask

__all__ = [
    "DEFAULT_LOSS_WEIGHTS",
    "ROBUST_PENALTIES",
    "FitLoss",
    "ImageLoss",
    "LandmarkLoss",
    "coefficient_prior_loss",
    "image_loss",
    "landmark_loss",
    "light_negativity_loss",
    "light_prior_loss",
    "masked_mean",
    "robust_penalty",
]

ROBUST_PENALTIES = ("l2", "l1", "charbonnier")

_DENOM_EPS = 1e-12


def robust_penalty(residual: torch.Tensor, kind: str = "charbonnier", scale: float = 0.01) -> torch.Tensor:
    """Element-wise penalty of residuals.

    * ``"l2"``: ``r^2 / 2``;
    * ``"l1"``: ``|r|`` (subgradient 0 at 0);
    * ``"charbonnier"``: ``c (sqrt((r / c)^2 + 1) - 1)``, via :func:`kornia.losses.charbonnier_loss` on
      ``r / c``: quadratic ``r^2 / (2c)`` below the scale ``c``, ``|r| - c`` above it, smooth everywhere.
    """
    if kind == "l2":
        return 0.5 * residual * residual
    if kind == "l1":
        return residual.abs()
    if kind == "charbonnier":
        if not scale > 0:
            raise ValueError(f"scale: expected > 0 for the Charbonnier penalty, got {scale}")
        r = residual / scale
        return scale * kornia.losses.charbonnier_loss(r, torch.zeros_like(r), reduction="none")
    raise ValueError(f"robust: expected one of {ROBUST_PENALTIES}, got {kind!r}")


def masked_mean(values: torch.Tensor, mask: torch.Tensor, dim=None) -> torch.Tensor:
    """``sum(mask * values) / sum(mask)`` that is 0 (finite value and gradient) for an empty mask.

    ``mask`` broadcasts against ``values``; ``dim`` as in :func:`torch.sum` (``None``: all dims).
    """
    m = mask.to(values.dtype).expand_as(values)
    num = (m * values).sum() if dim is None else (m * values).sum(dim)
    den = m.sum() if dim is None else m.sum(dim)
    # With an empty mask num is exactly 0, so the clamp only avoids 0/0.
    return num / den.clamp_min(_DENOM_EPS)


def _to_bchw(x: torch.Tensor) -> torch.Tensor:
    return x.permute(0, 3, 1, 2)


def _check_images(rendered: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    sizes = check_tensor(rendered, ("B", "H", "W", 3), "rendered", finite=False)
    check_tensor(target, ("B", "H", "W", 3), "target", sizes, finite=False)
    if mask is None:
        return torch.ones(*rendered.shape[:3], 1, dtype=rendered.dtype, device=rendered.device)
    if mask.dim() == 3:
        mask = mask.unsqueeze(-1)
    check_shape(mask, ("B", "H", "W", 1), "mask", sizes)
    return mask.to(rendered.dtype)


def image_loss(
    rendered: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor | None = None,
    robust: str = "charbonnier",
    scale: float = 0.01,
    ssim_weight: float = 0.0,
    ssim_window: int = 11,
    space: str = "linear",
    levels: int = 1,
    level_weights: Sequence[float] | None = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """Masked robust photometric loss, optionally plus SSIM and over an image pyramid.

    Outside the mask the rendered image is replaced by the target before anything is filtered, so the
    pyramid blur and the SSIM window see the same background in both and the boundary adds no spurious
    error. At level ``j`` of the pyramid (:func:`kornia.geometry.transform.build_pyramid`, each level half
    the size) the mask is blurred and downsampled with the images and acts as a soft weight.

    Args:
        rendered: ``(B, H, W, 3)`` linear RGB.
        target: ``(B, H, W, 3)`` linear RGB.
        mask: ``(B, H, W)`` or ``(B, H, W, 1)`` face coverage in [0, 1] (bool allowed); default all pixels.
        robust: per-pixel penalty, one of :data:`ROBUST_PENALTIES`.
        scale: Charbonnier scale (in the units of ``space``).
        ssim_weight: weight of the DSSIM term ``(1 - SSIM) / 2`` (:func:`kornia.losses.ssim_loss`),
            masked-averaged; 0 disables it.
        ssim_window: odd Gaussian window size of SSIM.
        space: ``"linear"`` or ``"srgb"`` (both images encoded with :func:`momoprt_torch.io.linear_to_srgb`,
            which clamps to [0, 1]; the gradient is zero where the rendering exceeds 1).
        levels: number of pyramid levels (1: full resolution only).
        level_weights: ``levels`` weights (default all 1); a zero weight skips the level.
        reduction: ``"mean"`` over the batch (scalar) or ``"none"`` (``(B,)``).

    Returns:
        Scalar or ``(B,)``.

    Example:
        >>> img = torch.rand(1, 16, 16, 3)
        >>> float(image_loss(img, img, torch.ones(1, 16, 16)))
        0.0
    """
    m = _check_images(rendered, target, mask)
    if space not in ("linear", "srgb"):
        raise ValueError(f"space: expected 'linear' or 'srgb', got {space!r}")
    if levels < 1:
        raise ValueError(f"levels: expected >= 1, got {levels}")
    weights = [1.0] * levels if level_weights is None else [float(w) for w in level_weights]
    if len(weights) != levels:
        raise ValueError(f"level_weights: expected {levels} weights, got {len(weights)}")
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction: expected 'mean' or 'none', got {reduction!r}")
    if ssim_weight and (ssim_window < 1 or ssim_window % 2 == 0):
        raise ValueError(f"ssim_window: expected a positive odd size, got {ssim_window}")

    pred = _to_bchw(rendered)
    tgt = _to_bchw(target)
    mm = _to_bchw(m)
    if space == "srgb":
        pred, tgt = linear_to_srgb(pred), linear_to_srgb(tgt)
    # torch.where, not a plain blend, so that an inf/NaN background of the rendering cannot leak in.
    pred = torch.where(mm > 0, mm * pred + (1 - mm) * tgt, tgt)
    if levels > 1:
        if min(pred.shape[-2:]) < 2 ** (levels - 1):
            raise ValueError(
                f"levels: {levels} pyramid levels need images of at least {2 ** (levels - 1)} pixels "
                f"per side, got {tuple(rendered.shape[1:3])}"
            )
        # kornia's max_level counts the levels, the full-resolution one included.
        pyr_p = build_pyramid(pred, levels)
        pyr_t = build_pyramid(tgt, levels)
        pyr_m = build_pyramid(mm, levels)
    else:
        pyr_p, pyr_t, pyr_m = [pred], [tgt], [mm]

    total = rendered.new_zeros(rendered.shape[0])
    for w, p, t, mk in zip(weights, pyr_p, pyr_t, pyr_m):
        if w == 0:
            continue
        per_pixel = robust_penalty(p - t, robust, scale).mean(1, keepdim=True)  # (B, 1, h, w)
        term = masked_mean(per_pixel, mk, dim=(1, 2, 3))
        if ssim_weight:
            # Coarse levels can be smaller than the window: shrink it to the largest odd size that fits.
            side = min(p.shape[-2:])
            win = min(ssim_window, side if side % 2 else side - 1)
            dssim = kornia.losses.ssim_loss(p, t, win, max_val=1.0, reduction="none").mean(1, keepdim=True)
            term = term + ssim_weight * masked_mean(dssim, mk, dim=(1, 2, 3))
        total = total + w * term
    return total.mean() if reduction == "mean" else total


class ImageLoss(nn.Module):
    """:func:`image_loss` with its settings held (for configs).

    Example:
        >>> loss = ImageLoss(robust="l1", levels=2)
        >>> float(loss(torch.zeros(1, 8, 8, 3), torch.ones(1, 8, 8, 3)))
        2.0
    """

    def __init__(
        self,
        robust: str = "charbonnier",
        scale: float = 0.01,
        ssim_weight: float = 0.0,
        ssim_window: int = 11,
        space: str = "linear",
        levels: int = 1,
        level_weights: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        if robust not in ROBUST_PENALTIES:
            raise ValueError(f"robust: expected one of {ROBUST_PENALTIES}, got {robust!r}")
        self.robust, self.scale = robust, float(scale)
        self.ssim_weight, self.ssim_window = float(ssim_weight), int(ssim_window)
        self.space, self.levels = space, int(levels)
        self.level_weights = None if level_weights is None else [float(w) for w in level_weights]

    def forward(
        self,
        rendered: torch.Tensor,
        target: torch.Tensor,
        mask: torch.Tensor | None = None,
        reduction: str = "mean",
    ) -> torch.Tensor:
        return image_loss(
            rendered,
            target,
            mask,
            self.robust,
            self.scale,
            self.ssim_weight,
            self.ssim_window,
            self.space,
            self.levels,
            self.level_weights,
            reduction,
        )

    def extra_repr(self) -> str:
        return (
            f"robust={self.robust!r}, scale={self.scale:g}, ssim_weight={self.ssim_weight:g}, "
            f"space={self.space!r}, levels={self.levels}"
        )


def landmark_loss(
    projected: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor | None = None,
    visible: torch.Tensor | None = None,
    landmark_mask: torch.Tensor | None = None,
    image_size: tuple[int, int] | None = None,
    robust: str = "l2",
    scale: float = 1.0,
    reduction: str = "mean",
) -> torch.Tensor:
    """2D landmark reprojection loss in pixels (68-point iBUG indexing, or any ``L``).

    The penalty acts on the Euclidean distance ``d`` of each landmark: ``"l2"`` ``d^2 / 2``, ``"l1"``
    ``d`` (smoothed: ``sqrt(d^2 + 1e-12)``), ``"charbonnier"`` ``sqrt(d^2 + c^2) - c`` (``c = scale``
    pixels). Landmarks are ignored where the target (missing: NaN from the readers) or the projection is
    non-finite, ``visible`` is False, ``landmark_mask`` is False, or (with ``image_size``) the target lies
    outside the image; the result is the weighted mean over the rest, 0 if none remain.

    Args:
        projected: ``(B, L, 2)`` projected model landmarks, pixels (``"center"`` convention).
        target: ``(B, L, 2)`` or ``(L, 2)`` target landmarks, pixels, NaN where missing.
        weights: ``(B, L)`` or ``(L,)`` non-negative weights (e.g. lower for the jaw contour).
        visible: ``(B, L)`` or ``(L,)`` bool.
        landmark_mask: ``(L,)`` bool subset (e.g.
            :func:`~momoprt_torch.fitting.landmarks.landmark_group_mask`,
            and ``model.landmark_mask`` for landmarks the model lacks).
        image_size: ``(H, W)``; targets outside ``[0, W] x [0, H]`` are ignored.
        robust: ``"l2"``, ``"l1"`` or ``"charbonnier"``.
        scale: Charbonnier scale in pixels.
        reduction: ``"mean"`` over the batch or ``"none"`` (``(B,)``).

    Returns:
        Scalar or ``(B,)``, in pixels (``l1``/``charbonnier``) or pixels squared (``l2``).
    """
    sizes = check_tensor(projected, ("B", "L", 2), "projected", finite=False)
    if target.dim() == 2:
        target = target.unsqueeze(0)
    check_tensor(target, (None, "L", 2), "target", sizes, finite=False)
    target = target.to(projected.dtype).expand_as(projected)
    valid = torch.isfinite(target).all(-1) & torch.isfinite(projected).all(-1).detach()
    if image_size is not None:
        h, w = image_size
        valid = (
            valid
            & (target[..., 0] >= 0)
            & (target[..., 0] <= w)
            & (target[..., 1] >= 0)
            & (target[..., 1] <= h)
        )
    if visible is not None:
        check_shape(visible, ("...", "L"), "visible", sizes)
        valid = valid & visible.bool()
    if landmark_mask is not None:
        check_shape(landmark_mask, ("L",), "landmark_mask", sizes)
        valid = valid & landmark_mask.bool().to(valid.device)
    wt = valid.to(projected.dtype)
    if weights is not None:
        check_shape(weights, ("...", "L"), "weights", sizes)
        if bool((weights < 0).any()):
            raise ValueError("weights: expected non-negative landmark weights")
        wt = wt * weights.to(projected.dtype)
    # Substitute invalid entries before any arithmetic so NaN never reaches the graph.
    zero = torch.zeros_like(projected)
    diff = torch.where(valid[..., None], projected - torch.where(valid[..., None], target, zero), zero)
    sq = (diff * diff).sum(-1)
    if robust == "l2":
        pen = 0.5 * sq
    elif robust == "l1":
        pen = torch.sqrt(sq + 1e-12)
    elif robust == "charbonnier":
        if not scale > 0:
            raise ValueError(f"scale: expected > 0, got {scale}")
        pen = torch.sqrt(sq + scale * scale) - scale
    else:
        raise ValueError(f"robust: expected one of {ROBUST_PENALTIES}, got {robust!r}")
    per_batch = masked_mean(pen, wt, dim=-1)
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction: expected 'mean' or 'none', got {reduction!r}")
    return per_batch.mean() if reduction == "mean" else per_batch


class LandmarkLoss(nn.Module):
    """:func:`landmark_loss` with a fixed landmark subset and per-landmark weights as buffers.

    Args:
        landmark_mask: ``(L,)`` bool subset (default all).
        weights: ``(L,)`` per-landmark weights (default 1).
        robust, scale: as in :func:`landmark_loss`.
        num_landmarks: ``L`` when neither tensor is given.
    """

    def __init__(
        self,
        landmark_mask: torch.Tensor | None = None,
        weights: torch.Tensor | None = None,
        robust: str = "l2",
        scale: float = 1.0,
        num_landmarks: int = 68,
    ) -> None:
        super().__init__()
        if robust not in ROBUST_PENALTIES:
            raise ValueError(f"robust: expected one of {ROBUST_PENALTIES}, got {robust!r}")
        n = num_landmarks
        if landmark_mask is not None:
            n = landmark_mask.shape[0]
        elif weights is not None:
            n = weights.shape[0]
        mask = (
            torch.ones(n, dtype=torch.bool)
            if landmark_mask is None
            else torch.as_tensor(landmark_mask).bool()
        )
        wts = torch.ones(n) if weights is None else torch.as_tensor(weights, dtype=torch.float32)
        check_shape(mask, (n,), "landmark_mask")
        check_shape(wts, (n,), "weights")
        self.register_buffer("landmark_mask", mask.clone())
        self.register_buffer("weights", wts.clone())
        self.robust, self.scale = robust, float(scale)

    def forward(
        self,
        projected: torch.Tensor,
        target: torch.Tensor,
        visible: torch.Tensor | None = None,
        image_size: tuple[int, int] | None = None,
        weights: torch.Tensor | None = None,
        reduction: str = "mean",
    ) -> torch.Tensor:
        w = self.weights if weights is None else self.weights * weights
        return landmark_loss(
            projected, target, w, visible, self.landmark_mask, image_size, self.robust, self.scale, reduction
        )


def coefficient_prior_loss(
    coefficients: torch.Tensor | Mapping[str, torch.Tensor | None],
    weights: float | Mapping[str, float] = 1.0,
    reduction: str = "mean",
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Gaussian prior ``sum_k c_k^2 / 2`` on coefficients in standard-deviation units, per part.

    Args:
        coefficients: ``(B, K)`` or a dict of parts (``{"shape": (B, Ks), "expression": ...}``; ``None``
            entries skipped).
        weights: a scalar for every part or a dict per part (missing parts weigh 1).
        reduction: ``"mean"`` over the batch or ``"none"``.

    Returns:
        The weighted total and the unweighted per-part terms (scalars or ``(B,)``).
    """
    parts = {"coefficients": coefficients} if isinstance(coefficients, torch.Tensor) else dict(coefficients)
    terms: dict[str, torch.Tensor] = {}
    total = None
    for name, c in parts.items():
        if c is None:
            continue
        check_tensor(c, ("...", None), name, finite=False)
        per = 0.5 * (c * c).sum(-1)
        per = per.mean() if reduction == "mean" else per
        terms[name] = per
        w = float(weights.get(name, 1.0)) if isinstance(weights, Mapping) else float(weights)
        total = w * per if total is None else total + w * per
    if total is None:
        raise ValueError("coefficients: expected at least one tensor")
    return total, terms


def _band_weights(band_weights, bands: int, dtype, device) -> torch.Tensor:
    bw = torch.as_tensor(band_weights, dtype=dtype, device=device).reshape(-1)
    idx = band_of_coefficients(bands, device).clamp_max(bw.numel() - 1)
    return bw[idx]


def light_prior_loss(
    light: torch.Tensor,
    prior: torch.Tensor | None = None,
    band_weights: float | Sequence[float] = (0.0, 1.0, 1.0),
) -> torch.Tensor:
    """Band-weighted squared distance to a prior light: ``sum_k w_l(k) ||l_k - p_k||^2 / 2``.

    Args:
        light: ``(..., K, 3)``.
        prior: ``(K, 3)`` or ``(..., K, 3)``; default the zero light.
        band_weights: per band (shorter sequences repeat their last entry). The default leaves band 0
            (overall brightness and colour) free and pulls the directional bands toward the prior.

    Returns:
        Scalar (mean over leading dims).
    """
    check_tensor(light, ("...", None, 3), "light", finite=False)
    bands = bands_from_coeffs(light.shape[-2])
    diff = light if prior is None else light - prior.to(light.dtype)
    w = _band_weights(band_weights, bands, light.dtype, light.device)
    per = 0.5 * ((diff * diff).sum(-1) * w).sum(-1)
    return per.mean()


def light_negativity_loss(light: torch.Tensor, num_directions: int = 256) -> torch.Tensor:
    """Mean squared negative part of the unshadowed irradiance over a sphere of normals.

    SH lights fitted by least squares can dip below zero in directions the image does not see; this
    penalises ``mean_d relu(-E(d))^2`` over :func:`~momoprt_torch.sh.fibonacci_sphere` directions (all
    three channels).

    Args:
        light: ``(..., K, 3)``.
        num_directions: sphere sample count.

    Returns:
        Scalar.
    """
    check_tensor(light, ("...", None, 3), "light", finite=False)
    dirs = fibonacci_sphere(num_directions, light.dtype, light.device)
    e = irradiance(dirs.expand(*light.shape[:-2], num_directions, 3), light)
    return torch.relu(-e).square().mean()


DEFAULT_LOSS_WEIGHTS: dict[str, float] = {
    "image": 1.0,
    "landmarks": 1e-3,
    "shape": 1e-3,
    "expression": 1e-3,
    "color": 1e-3,
    "light": 1e-3,
    "light_negative": 1.0,
}


class FitLoss(nn.Module):
    """All fitting terms combined with configurable weights; returns the total and the terms.

    Terms (names are the keys of ``weights`` and of the returned dict):

    * ``image``: :class:`ImageLoss` of ``rendered`` vs ``target`` on ``mask``;
    * ``landmarks``: :class:`LandmarkLoss` of projected vs target landmarks (pixels);
    * ``shape``, ``expression``, ``color``: Gaussian priors ``|c|^2 / 2`` of the coefficient parts;
    * ``light``: :func:`light_prior_loss` toward ``light_prior`` (buffer, or given per call);
    * ``light_negative``: :func:`light_negativity_loss`.

    A term is evaluated only if its weight is non-zero and its inputs are given. Built from
    ``configs/loss/default.yaml`` with ``hydra.utils.instantiate``.

    Args:
        weights: per-term weights; missing names use :data:`DEFAULT_LOSS_WEIGHTS`.
        image: keyword arguments of :class:`ImageLoss`.
        landmarks: keyword arguments of :class:`LandmarkLoss` (``robust``, ``scale``, optional ``groups``:
            iBUG group names of the subset to use).
        light_band_weights: per-band weights of :func:`light_prior_loss`.
        light_prior: ``(K, 3)`` prior mean light (default zero, i.e. no directional structure).
        bands: SH bands of ``light_prior`` when it is not given.
        negative_directions: sphere samples of ``light_negative``.

    Example:
        >>> loss = FitLoss(weights={"image": 1.0, "shape": 0.1})
        >>> img = torch.rand(1, 8, 8, 3)
        >>> total, terms = loss(rendered=img, target=img, coefficients={"shape": torch.ones(1, 4)})
        >>> round(float(total), 6), sorted(terms)
        (0.2, ['image', 'shape', 'total'])
    """

    def __init__(
        self,
        weights: Mapping[str, float] | None = None,
        image: Mapping | None = None,
        landmarks: Mapping | None = None,
        light_band_weights: Sequence[float] = (0.0, 1.0, 1.0),
        light_prior: torch.Tensor | None = None,
        bands: int = 3,
        negative_directions: int = 256,
    ) -> None:
        super().__init__()
        w = dict(DEFAULT_LOSS_WEIGHTS)
        unknown = set(weights or {}) - set(w)
        if unknown:
            raise ValueError(f"weights: unknown terms {sorted(unknown)}; expected names from {sorted(w)}")
        w.update({k: float(v) for k, v in (weights or {}).items()})
        self.weights = w
        self.image = ImageLoss(**dict(image or {}))
        lm = dict(landmarks or {})
        groups = lm.pop("groups", None)
        if groups is not None:
            lm["landmark_mask"] = landmark_group_mask(groups)
        self.landmarks = LandmarkLoss(**lm)
        self.light_band_weights = [float(b) for b in light_band_weights]
        if light_prior is None:
            light_prior = torch.zeros(bands * bands, 3)
        check_tensor(light_prior, (None, 3), "light_prior")
        bands_from_coeffs(light_prior.shape[0])
        self.register_buffer("light_prior", light_prior.clone())
        self.negative_directions = int(negative_directions)

    def _on(self, name: str) -> bool:
        return self.weights.get(name, 0.0) != 0.0

    def forward(
        self,
        rendered: torch.Tensor | None = None,
        target: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        landmarks_projected: torch.Tensor | None = None,
        landmarks_target: torch.Tensor | None = None,
        landmarks_visible: torch.Tensor | None = None,
        landmark_weights: torch.Tensor | None = None,
        image_size: tuple[int, int] | None = None,
        coefficients: Mapping[str, torch.Tensor | None] | None = None,
        light: torch.Tensor | None = None,
        light_prior: torch.Tensor | None = None,
        weights: Mapping[str, float] | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Evaluate the enabled terms.

        ``weights`` overrides the configured weights for this call (a staged fitter switches terms on
        and off this way). Returns ``(total, terms)``: ``terms`` holds the unweighted value of every
        evaluated term and ``"total"``, all detached (for loss curves).
        """
        wts = dict(self.weights)
        if weights:
            unknown = set(weights) - set(wts)
            if unknown:
                raise ValueError(f"weights: unknown terms {sorted(unknown)}")
            wts.update({k: float(v) for k, v in weights.items()})
        values: dict[str, torch.Tensor] = {}
        if wts["image"] and rendered is not None and target is not None:
            values["image"] = self.image(rendered, target, mask)
        if wts["landmarks"] and landmarks_projected is not None and landmarks_target is not None:
            if image_size is None and rendered is not None:
                image_size = (rendered.shape[1], rendered.shape[2])
            values["landmarks"] = self.landmarks(
                landmarks_projected, landmarks_target, landmarks_visible, image_size, landmark_weights
            )
        if coefficients:
            for part in ("shape", "expression", "color"):
                c = coefficients.get(part)
                if wts[part] and c is not None and c.numel():
                    values[part] = coefficient_prior_loss(c)[0]
            extra = set(coefficients) - {"shape", "expression", "color"}
            if extra:
                raise ValueError(
                    f"coefficients: expected parts among shape/expression/color, got {sorted(extra)}"
                )
        if light is not None:
            if wts["light"]:
                prior = self.light_prior if light_prior is None else light_prior
                if prior.shape[-2] != light.shape[-2]:
                    raise ShapeError(
                        f"light_prior: expected {light.shape[-2]} coefficients to match light, got "
                        f"{tuple(prior.shape)}"
                    )
                values["light"] = light_prior_loss(light, prior, self.light_band_weights)
            if wts["light_negative"]:
                values["light_negative"] = light_negativity_loss(light, self.negative_directions)
        if not values:
            raise ValueError("FitLoss: no term is enabled with the given inputs")
        total = sum(wts[k] * v for k, v in values.items())
        terms = {k: v.detach() for k, v in values.items()}
        terms["total"] = total.detach()
        return total, terms

    def extra_repr(self) -> str:
        return "weights=" + ", ".join(f"{k}={v:g}" for k, v in self.weights.items())
