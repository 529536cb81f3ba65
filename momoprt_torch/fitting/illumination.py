"""Shadow-aware illumination estimation (paper Sec. 2.4, Eq. 8-9): the SH light by regularised least squares.

Observed radiance is linear in the light, ``L_i = albedo_i / pi * (A_l Y(n_i))^T T_i l`` (Eq. 2), so with
geometry, albedo and transfer fixed the light is the solution of a linear system ``L = A l`` (Eq. 8) with
one row per observation (Eq. 9):

* ``kind="matrix"``: ``albedo_i / pi * (A_l Y(n_i))^T T_i`` (matrix transfer ``T_i (K, K)``),
* ``kind="vector"``: ``albedo_i / pi * t_i`` (vector transfer ``t_i (K,)``),
* ``kind="local"``: ``albedo_i / pi * A_l Y(n_i)`` (no shadowing: the classical local model).

The albedo differs per colour channel, so each channel has its own design matrix and its own ``K x K``
normal equations; the three systems are solved batched. The solve runs in float64 and is differentiable
(``torch.linalg.solve``), so the closed-form light can sit inside an autograd loop or initialise a fit.

Regularisation (MAP under a Gaussian prior on the light): the solver minimises per channel ``c``::

    sum_i w_ic (L_ic - A_ic . l_c)^2  +  prior_weight * sum_k ((l_kc - p_kc) / s_k)^2

with prior mean ``p`` (``prior``, default the zero light) and per-coefficient standard deviation ``s_k``
taken from the band of ``k`` (``prior_std``, default :data:`DEFAULT_PRIOR_STD`: wide for band 0, the
overall brightness that even one pixel determines, narrower for higher bands, which few or
similar normals cannot resolve). ``prior_weight`` plays the role of the pixel noise variance: with
unit weights the data term is a plain sum over observations, so the prior matters when there are few
(or degenerate) observations and fades as their number grows. With few visible pixels, all normals equal,
or every weight zero, the system stays positive definite and the light finite (it falls back to the
prior mean where the data say nothing).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from ..checks import ShapeError, check_finite, check_tensor
from ..radiance import unshadowed_transfer, vecmat
from ..sh import bands_from_coeffs, num_coeffs

__all__ = [
    "DEFAULT_PRIOR_STD",
    "ILLUMINATION_KINDS",
    "IlluminationEstimator",
    "band_of_coefficients",
    "estimate_illumination",
    "illumination_rows",
    "prior_std_per_coefficient",
    "saturation_weights",
]

ILLUMINATION_KINDS = ("vector", "matrix", "local")

# Prior standard deviation of the light coefficients per band (radiance units; the ambient preset of
# radiance 1 has l_0 = 2 sqrt(pi) ~ 3.5, a unit directional light has band-1/2 coefficients up to ~2).
# Bands beyond the tuple reuse its last entry.
DEFAULT_PRIOR_STD = (10.0, 2.0, 1.0)


def band_of_coefficients(bands: int, device: torch.device | str | None = None) -> torch.Tensor:
    """``(K,)`` int64: the band ``l`` of every SH coefficient ``k = l(l+1)+m``."""
    num_coeffs(bands)
    return torch.tensor([l for l in range(bands) for _ in range(2 * l + 1)], dtype=torch.int64, device=device)


def prior_std_per_coefficient(
    prior_std: float | Sequence[float] | torch.Tensor | None,
    bands: int,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Expand a per-band prior standard deviation to ``(K,)``.

    Args:
        prior_std: a scalar (all bands), a sequence per band (shorter sequences repeat their last entry),
            a ``(K,)`` tensor used as is, or ``None`` for :data:`DEFAULT_PRIOR_STD`.
        bands: number of SH bands.

    Returns:
        ``(K,)`` positive standard deviations.
    """
    k = num_coeffs(bands)
    if prior_std is None:
        prior_std = DEFAULT_PRIOR_STD
    if isinstance(prior_std, torch.Tensor) and prior_std.dim() == 1 and prior_std.shape[0] == k and k > 1:
        std = prior_std.to(dtype=dtype, device=device)
    else:
        per_band = torch.as_tensor(prior_std, dtype=dtype, device=device).reshape(-1)
        if per_band.numel() == 0:
            raise ValueError("prior_std: expected a scalar or one value per band, got an empty sequence")
        idx = band_of_coefficients(bands, device).clamp_max(per_band.numel() - 1)
        std = per_band[idx]
    if not bool((std > 0).all()) or not bool(torch.isfinite(std).all()):
        raise ValueError(f"prior_std: expected positive finite values, got {std.tolist()}")
    return std


def _check_kind(kind: str) -> None:
    if kind not in ILLUMINATION_KINDS:
        raise ValueError(f"kind: expected one of {ILLUMINATION_KINDS}, got {kind!r}")


def illumination_rows(
    transfer: torch.Tensor | None = None,
    kind: str = "vector",
    normals: torch.Tensor | None = None,
    bands: int = 3,
) -> torch.Tensor:
    """The albedo-free part of the rows of Eq. 9: irradiance ``E_i = row_i . l`` for every observation.

    Args:
        transfer: ``(..., N, K)`` (vector) or ``(..., N, K, K)`` (matrix); ignored for ``"local"``.
        kind: ``"vector"``, ``"matrix"`` or ``"local"``.
        normals: ``(..., N, 3)`` unit normals (matrix and local).
        bands: number of SH bands (local only; otherwise taken from ``transfer``).

    Returns:
        ``(..., N, K)``: ``t_i``, ``(A_l Y(n_i))^T T_i`` or ``A_l Y(n_i)``. Multiplied by ``albedo / pi``
        per channel these are the rows of the design matrix ``A``.
    """
    _check_kind(kind)
    if kind == "local":
        if normals is None:
            raise ValueError("normals: the local model needs the normals (..., N, 3)")
        check_tensor(normals, ("...", None, 3), "normals", finite=False)
        return unshadowed_transfer(normals, bands, "vector")
    if transfer is None:
        raise ValueError(
            f"transfer: kind={kind!r} needs the transfer ((..., N, K) vector or (..., N, K, K) matrix)"
        )
    if kind == "vector":
        check_tensor(transfer, ("...", None, None), "transfer", finite=False)
        bands_from_coeffs(transfer.shape[-1])
        return transfer
    check_tensor(transfer, ("...", None, "K", "K"), "transfer", finite=False)
    b = bands_from_coeffs(transfer.shape[-1])
    if normals is None:
        raise ValueError("normals: matrix transfer needs the normals (..., N, 3) of the current shape")
    check_tensor(normals, ("...", transfer.shape[-3], 3), "normals", finite=False)
    # The cosine lobe A_l Y(n) is the unshadowed vector transfer; contracting it with T_i gives the row.
    lobe = unshadowed_transfer(normals.to(transfer.dtype), b, "vector")
    return vecmat(lobe, transfer)


def saturation_weights(
    observed: torch.Tensor,
    low: float | None = None,
    high: float | None = 0.99,
    per_pixel: bool = True,
) -> torch.Tensor:
    """Zero weights for clipped observations (saturated highlights, crushed blacks), one elsewhere.

    A clipped value only bounds the true radiance, so it must not enter the least squares as if exact.

    Args:
        observed: ``(..., N, 3)`` linear RGB.
        low: values ``<= low`` count as clipped black (``None``: never). Genuinely dark pixels in cast
            shadows carry information for the shadow-aware model; set ``low`` only for crushed blacks.
        high: values ``>= high`` count as saturated (``None``: never).
        per_pixel: drop the whole pixel if any channel is clipped (a clipped channel also corrupts the
            hue), giving ``(..., N)``; otherwise per channel ``(..., N, 3)``.

    Returns:
        Float weights in ``{0, 1}`` with the dtype of ``observed``.
    """
    check_tensor(observed, ("...", None, 3), "observed")
    ok = torch.ones_like(observed, dtype=torch.bool)
    if low is not None:
        ok = ok & (observed > low)
    if high is not None:
        ok = ok & (observed < high)
    if low is not None and high is not None and not low < high:
        raise ValueError(f"saturation_weights: expected low < high, got low={low}, high={high}")
    if per_pixel:
        ok = ok.all(dim=-1)
    return ok.to(observed.dtype)


def _observation_weights(weights: torch.Tensor | None, n: int, device) -> torch.Tensor:
    """Float64 weights broadcastable to ``(..., N, 3)``: ``(..., N)`` per pixel or ``(..., N, 3)`` per
    channel, non-negative (``None``: one)."""
    if weights is None:
        return torch.ones((), dtype=torch.float64, device=device)
    per_channel = weights.dim() >= 2 and tuple(weights.shape[-2:]) == (n, 3)
    check_tensor(weights, ("...", "N", 3) if per_channel else ("...", "N"), "weights", {"N": n}, finite=False)
    if bool((weights < 0).any()):
        raise ValueError("weights: expected non-negative values")
    return weights.to(torch.float64) if per_channel else weights.to(torch.float64).unsqueeze(-1)


def _explain_non_finite(inputs: dict, out_dtype: torch.dtype) -> None:
    """Raise for a non-finite light: naming the first non-finite input, else the overflow of ``out_dtype``
    (inputs are checked only then, since a scan of a large transfer costs more than the solve)."""
    for name, x in inputs.items():
        if x is not None:
            check_finite(x, name)
    raise ValueError(
        "estimate_illumination: the light is not finite although every input is; the values "
        f"overflow {out_dtype} (rescale the input)"
    )


def estimate_illumination(
    observed: torch.Tensor,
    albedo: torch.Tensor,
    transfer: torch.Tensor | None = None,
    kind: str = "vector",
    normals: torch.Tensor | None = None,
    weights: torch.Tensor | None = None,
    prior: torch.Tensor | None = None,
    prior_weight: float | torch.Tensor = 1e-4,
    prior_std: float | Sequence[float] | torch.Tensor | None = None,
    bands: int | None = None,
) -> torch.Tensor:
    """Least-squares SH light from observed radiance (Eq. 8-9), weighted and regularised toward a prior.

    Args:
        observed: ``(..., N, 3)`` linear radiance of the visible pixels or vertices (masked and flattened).
        albedo: ``(..., N, 3)`` linear albedo (broadcast against ``observed``).
        transfer: ``(..., N, K)`` for ``kind="vector"``, ``(..., N, K, K)`` for ``"matrix"``; unused for
            ``"local"``.
        kind: ``"vector"``, ``"matrix"`` or ``"local"`` (unshadowed ``A_l Y(n)``).
        normals: ``(..., N, 3)`` unit normals of the current shape (``"matrix"`` and ``"local"``).
        weights: ``(..., N)`` or ``(..., N, 3)`` non-negative per-observation weights (e.g.
            :func:`saturation_weights`, or pixel coverage); default all one.
        prior: ``(K, 3)`` or ``(..., K, 3)`` prior mean light; default the zero light.
        prior_weight: strength of the prior (observation noise variance in units of squared linear
            radiance); ``0`` disables it (then the system must be well posed; a relative jitter of
            ``1e-12`` only keeps it numerically solvable).
        prior_std: per-band standard deviation of the light coefficients (see
            :func:`prior_std_per_coefficient`); default :data:`DEFAULT_PRIOR_STD`.
        bands: number of SH bands; default from the transfer, else from ``prior``, else 3 (the local
            model has no transfer to take it from).

    Returns:
        ``(..., K, 3)`` light with the dtype of ``observed``.

    Example:
        >>> from momoprt_torch.sh import side_light, fibonacci_sphere
        >>> from momoprt_torch.radiance import transfer_irradiance, unshadowed_transfer
        >>> n = fibonacci_sphere(200, torch.float64)
        >>> t = 0.8 * unshadowed_transfer(n, 3, "vector")     # uniformly 20 % occluded
        >>> albedo = torch.full((200, 3), 0.6, dtype=torch.float64)
        >>> light = side_light(3, torch.float64)
        >>> obs = albedo / torch.pi * transfer_irradiance(t, light, "vector")
        >>> est = estimate_illumination(obs, albedo, t, "vector", prior_weight=0.0)
        >>> bool(torch.allclose(est, light, atol=1e-8))
        True
    """
    _check_kind(kind)
    # Finiteness is checked on the (tiny) result instead of on every large input: a scan of an
    # (N, K, K) transfer would cost more than the solve inside a fitting loop.
    check_tensor(observed, ("...", "N", 3), "observed", finite=False)
    sizes = {"N": observed.shape[-2]}
    check_tensor(albedo, ("...", "N", 3), "albedo", sizes, finite=False)
    if kind != "local" and transfer is not None:
        bands_t = bands_from_coeffs(transfer.shape[-1])
        if bands is not None and bands_t != bands:
            raise ShapeError(
                f"transfer: expected K = bands**2 = {bands * bands} coefficients, got {tuple(transfer.shape)}"
            )
        bands = bands_t
    elif bands is None:
        bands = bands_from_coeffs(prior.shape[-2]) if prior is not None else 3
    k = num_coeffs(bands)
    out_dtype = observed.dtype
    f64 = torch.float64
    rows = illumination_rows(
        None if transfer is None else transfer.to(f64),
        kind,
        None if normals is None else normals.to(f64),
        bands,
    )
    if rows.shape[-2] != sizes["N"]:
        raise ShapeError(f"transfer/normals: expected N={sizes['N']} observations, got {tuple(rows.shape)}")

    obs = observed.to(f64)
    a = albedo.to(f64) / math.pi  # per-channel scale of the rows
    w = _observation_weights(weights, sizes["N"], obs.device)
    # Normal equations per channel c: G_c = sum_i w_ic a_ic^2 r_i r_i^T, b_c = sum_i w_ic a_ic L_ic r_i.
    wa = w * a  # (..., N, 3)
    coef_g = (wa * a).movedim(-1, -2).unsqueeze(-1)  # (..., 3, N, 1)
    r = rows.unsqueeze(-3)  # (..., 1, N, K)
    gram = r.transpose(-1, -2) @ (coef_g * r)  # (..., 3, K, K)
    rhs = ((wa * obs).movedim(-1, -2).unsqueeze(-2) @ r).squeeze(-2)  # (..., 3, K)

    std = prior_std_per_coefficient(prior_std, bands, f64, obs.device)
    pw = torch.as_tensor(prior_weight, dtype=f64, device=obs.device)
    if pw.dim() != 0:
        raise ShapeError(f"prior_weight: expected a scalar, got shape {tuple(pw.shape)}")
    if not bool(pw >= 0):
        raise ValueError(f"prior_weight: expected >= 0, got {float(pw)}")
    lam = pw / std**2  # (K,)
    if prior is None:
        prior_ct = torch.zeros(k, 3, dtype=f64, device=obs.device)
    else:
        check_tensor(prior, ("...", k, 3), "prior")
        prior_ct = prior.to(f64)
    prior_ct = prior_ct.movedim(-1, -2)  # (..., 3, K)
    # Relative jitter keeps an otherwise singular system (prior_weight=0, no data) solvable.
    scale = gram.diagonal(dim1=-2, dim2=-1).mean(-1, keepdim=True).detach().clamp_min(1e-30)
    diag = lam + 1e-12 * scale
    system = gram + torch.diag_embed(diag.expand(*gram.shape[:-1]))
    rhs = rhs + lam * prior_ct
    light = torch.linalg.solve(system, rhs.unsqueeze(-1)).squeeze(-1)  # (..., 3, K)
    light = light.movedim(-1, -2).to(out_dtype)
    if not bool(torch.isfinite(light).all()):
        _explain_non_finite({"observed": observed, "albedo": albedo, "transfer": transfer, "normals": normals,
                             "weights": weights, "prior": prior}, out_dtype)
    return light


class IlluminationEstimator(nn.Module):
    """:func:`estimate_illumination` with its prior held as buffers (``state_dict`` compatible).

    Args:
        bands: number of SH bands.
        kind: ``"vector"``, ``"matrix"`` or ``"local"``.
        prior: ``(K, 3)`` prior mean (default zero light).
        prior_weight: see :func:`estimate_illumination`.
        prior_std: per-band standard deviations (default :data:`DEFAULT_PRIOR_STD`).

    Example:
        >>> est = IlluminationEstimator(bands=3, kind="local")
        >>> n = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
        >>> est(torch.rand(50, 3), torch.full((50, 3), 0.5), normals=n).shape
        torch.Size([9, 3])
    """

    def __init__(
        self,
        bands: int = 3,
        kind: str = "vector",
        prior: torch.Tensor | None = None,
        prior_weight: float = 1e-4,
        prior_std: float | Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        _check_kind(kind)
        k = num_coeffs(bands)
        self.bands = bands
        self.kind = kind
        if prior is None:
            prior = torch.zeros(k, 3)
        check_tensor(prior, (k, 3), "prior")
        self.register_buffer("prior", prior.clone())
        self.register_buffer("prior_std", prior_std_per_coefficient(prior_std, bands, prior.dtype))
        self.register_buffer("prior_weight", torch.tensor(float(prior_weight), dtype=prior.dtype))

    def forward(
        self,
        observed: torch.Tensor,
        albedo: torch.Tensor,
        transfer: torch.Tensor | None = None,
        normals: torch.Tensor | None = None,
        weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return estimate_illumination(
            observed,
            albedo,
            transfer,
            self.kind,
            normals,
            weights,
            self.prior,
            self.prior_weight,
            self.prior_std,
            self.bands,
        )

    def extra_repr(self) -> str:
        return f"bands={self.bands}, kind={self.kind!r}, prior_weight={float(self.prior_weight):g}"
