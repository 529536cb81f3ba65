"""Shading with transfer: the one place where the vector/matrix transfer conventions are evaluated.

* vector transfer ``t (..., V, K)``: ``E_i = t_i . l``;
* matrix transfer ``T (..., V, K, K)``: ``E_i = sum_j A_l(j) Y_j(n_i) (T_i l)_j`` with the normal of the
  current shape;
* unoccluded geometry: ``t_i = A_l Y(n_i)`` and ``T_i = I``, which reproduces
  :func:`momoprt_torch.sh.irradiance`.

Light is ``(..., K, 3)`` (RGB) and broadcasts over leading batch dimensions.
"""

from __future__ import annotations

import math

import torch

from .checks import ShapeError, check_shape
from .sh import bands_from_coeffs, lambert_coefficients, num_coeffs, sh_basis

__all__ = [
    "TRANSFER_KINDS",
    "cosine_lobe",
    "lambertian_radiance",
    "transfer_dim",
    "transfer_irradiance",
    "unshadowed_transfer",
    "vecmat",
]

TRANSFER_KINDS = ("vector", "matrix")


def _check_kind(kind: str) -> None:
    if not isinstance(kind, str) or kind not in TRANSFER_KINDS:  # a tensor here: arguments in the wrong order
        raise ValueError(f"kind: expected one of {TRANSFER_KINDS}, got {kind!r}")


def transfer_dim(bands: int, kind: str) -> int:
    """Flattened size ``D`` of one vertex's transfer: ``K`` (vector) or ``K*K`` (matrix)."""
    _check_kind(kind)
    k = num_coeffs(bands)
    return k if kind == "vector" else k * k


def cosine_lobe(normals: torch.Tensor, bands: int) -> torch.Tensor:
    """The clamped-cosine lobe about each normal in SH, ``A_l Y(n)`` ``(..., K)``: the unoccluded transfer
    vector, and what a matrix transfer is contracted with (``E = sum_j A_l(j) Y_j(n) (T l)_j``).

    Example:
        >>> lobe = cosine_lobe(torch.tensor([[0.0, 0.0, 1.0]]), 2)
        >>> round(lobe[0, 0].item() * (4 * math.pi) ** 0.5, 4)  # A_0 Y_0 sqrt(4 pi) = pi
        3.1416
    """
    return sh_basis(normals, bands) * lambert_coefficients(bands, normals.dtype, normals.device)


def unshadowed_transfer(normals: torch.Tensor, bands: int, kind: str) -> torch.Tensor:
    """Transfer of unoccluded geometry: ``A_l Y(n)`` ``(..., V, K)`` or identities ``(..., V, K, K)``."""
    _check_kind(kind)
    check_shape(normals, ("...", 3), "normals")
    k = num_coeffs(bands)
    if kind == "vector":
        return cosine_lobe(normals, bands)
    eye = torch.eye(k, dtype=normals.dtype, device=normals.device)
    return eye.expand(*normals.shape[:-1], k, k)


def transfer_irradiance(
    transfer: torch.Tensor, light: torch.Tensor, kind: str | None = None, normals: torch.Tensor | None = None
) -> torch.Tensor:
    """Shadowed irradiance from transfer (baked or regressed) and SH light.

    Args:
        transfer: ``(..., V, K)`` (vector) or ``(..., V, K, K)`` (matrix).
        light: ``(..., K, C)`` (``C = 3`` for RGB), broadcast against the leading dims of ``transfer``; cast
            to the dtype of ``transfer``.
        kind: ``"vector"`` or ``"matrix"``; default: matrix when ``normals`` are given and the last two
            dimensions of ``transfer`` are ``(K, K)``.
        normals: ``(..., V, 3)`` unit normals of the current shape (matrix transfer only).

    Returns:
        ``(..., V, C)`` irradiance.

    Example:
        >>> from momoprt_torch.sh import ambient_light
        >>> t = cosine_lobe(torch.tensor([[0.0, 0.0, 1.0]]), 3)  # unoccluded transfer vector
        >>> round(transfer_irradiance(t, ambient_light(3))[0, 0].item(), 4)  # ambient radiance 1: E = pi
        3.1416
    """
    check_shape(light, ("...", "K", None), "light")
    k = light.shape[-2]
    bands = bands_from_coeffs(k)
    if kind is None:
        matrix = normals is not None and transfer.dim() >= 3 and tuple(transfer.shape[-2:]) == (k, k)
        kind = "matrix" if matrix else "vector"
    _check_kind(kind)
    light = light.to(transfer.dtype)
    normals = None if normals is None else normals.to(transfer.dtype)
    if kind == "vector":
        check_shape(transfer, ("...", None, k), "transfer")
        return transfer @ light
    check_shape(transfer, ("...", None, k, k), "transfer")
    if normals is None:
        raise ValueError("normals: matrix transfer needs the normals (..., V, 3) of the current shape")
    check_shape(normals, ("...", transfer.shape[-3], 3), "normals")
    # (A Y(n))^T (T l): contract the K x K matrix with the cosine lobe first, which keeps the largest
    # intermediate at (..., V, K) instead of (..., V, K, 3).
    lobe = cosine_lobe(normals, bands)
    row = vecmat(lobe, transfer)  # (..., V, K)
    return row @ light


def lambertian_radiance(albedo: torch.Tensor, irradiance: torch.Tensor) -> torch.Tensor:
    """Outgoing radiance of a Lambertian surface, ``albedo / pi * E`` (shapes broadcast)."""
    if albedo.shape[-1] != 3 or irradiance.shape[-1] != 3:
        raise ShapeError(f"albedo and irradiance: expected RGB (..., 3), got {tuple(albedo.shape)} and "
                         f"{tuple(irradiance.shape)}")
    return albedo * irradiance / math.pi


def vecmat(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """A row vector times a matrix at every point: ``out[..., c] = sum_k v[..., k] m[..., k, c]``.

    The per-pixel contraction of PRT shading (the cosine lobe with ``T l``, or with ``T``). A batched
    ``(1, K) @ (K, C)`` forward (about 2x faster than broadcasting and summing); its backward forms the
    ``(K, C)`` gradient of ``m`` as a broadcast product rather than autograd's batch of ``(K, 1) @ (1, C)``
    matrix products (1.4x faster forward + backward at 37k pixels, ``K = 9``, ``C = 3``).

    Args:
        v: ``(..., K)``.
        m: ``(..., K, C)``; the leading dimensions broadcast with ``v``'s.

    Returns:
        ``(..., C)``.

    Example:
        >>> v, m = torch.randn(4, 9), torch.randn(4, 9, 3)
        >>> bool(torch.allclose(vecmat(v, m), torch.einsum("pk,pkc->pc", v, m), atol=1e-6))
        True
    """
    if v.shape[-1] != m.shape[-2] or m.dim() < 2:
        raise ShapeError(f"vecmat: expected v (..., K) and m (..., K, C) with the same K, got "
                         f"{tuple(v.shape)} and {tuple(m.shape)}")
    lead = torch.broadcast_shapes(v.shape[:-1], m.shape[:-2])
    k, c = m.shape[-2:]
    out = _VecMat.apply(v.expand(*lead, k).reshape(-1, k), m.expand(*lead, k, c).reshape(-1, k, c))
    return out.view(*lead, c)


class _VecMat(torch.autograd.Function):
    @staticmethod
    def forward(ctx, v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(v, m)
        return torch.bmm(v.unsqueeze(1), m).squeeze(1)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        v, m = ctx.saved_tensors
        grad_v = torch.bmm(m, grad.unsqueeze(-1)).squeeze(-1) if ctx.needs_input_grad[0] else None
        grad_m = v.unsqueeze(-1) * grad.unsqueeze(-2) if ctx.needs_input_grad[1] else None
        return grad_v, grad_m
