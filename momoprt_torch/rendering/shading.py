"""Lambertian SH shading: local (unshadowed), and PRT with vector or matrix transfer.

Conventions (see :mod:`momoprt_torch.sh`):

* light ``l`` is ``(K, 3)`` or ``(B, K, 3)`` RGB SH coefficients of radiance;
* local: ``E(n) = sum_k A_l(k) Y_k(n) l_k``;
* vector transfer ``t_i`` ``(B, V, K)``: ``E_i = t_i . l``;
* matrix transfer ``T_i`` ``(B, V, K, K)``: ``E_i = sum_j A_l(j) Y_j(n_i) (T_i l)_j``;
* a Lambertian surface shows ``albedo / pi * E``.

Zero shadowing, ``t = A_l Y(n)`` or ``T = I`` (:func:`unshadowed_transfer`), gives the local model exactly.
The matrix model is contracted with the light first (``T l`` is ``(B, V, K, 3)``) so nothing bigger
than the transfer itself is built.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Union

import torch

from ..checks import ShapeError, check_tensor
from ..radiance import cosine_lobe, unshadowed_transfer, vecmat
from ..sh import bands_from_coeffs

__all__ = [
    "SHADING_MODES",
    "TransferLike",
    "batch_light",
    "irradiance_from_transferred",
    "lambertian",
    "local_irradiance",
    "resolve_transfer",
    "transfer_kind",
    "transferred_light",
    "unshadowed_transfer",
    "vertex_irradiance",
]

SHADING_MODES = ("local", "momo_prt", "full_prt")
TransferLike = Union[torch.Tensor, Callable[..., torch.Tensor]]  # noqa: UP007 (a runtime alias)


def batch_light(light: torch.Tensor, batch: int) -> torch.Tensor:
    """SH light ``(K, 3)`` or ``(B, K, 3)`` (``B`` = 1 or ``batch``), validated and expanded to
    ``(batch, K, 3)``."""
    if light.dim() == 2:
        light = light.unsqueeze(0)
    check_tensor(light, (None, None, 3), "light")
    if light.shape[0] not in (1, batch):
        raise ShapeError(f"light: expected shape (K, 3) or (B, K, 3) with B = 1 or {batch}, got "
                         f"{tuple(light.shape)}")
    return light.expand(batch, -1, -1)


def transfer_kind(transfer: torch.Tensor, num_vertices: int, num_coeffs: int) -> str:
    """``"vector"`` for ``(V, K)`` / ``(B, V, K)``, ``"matrix"`` for ``(V, K, K)`` / ``(B, V, K, K)``."""
    shape = tuple(transfer.shape)
    v, k = num_vertices, num_coeffs
    if len(shape) == 2 and shape == (v, k):
        return "vector"
    if len(shape) == 3 and shape[1:] == (v, k):
        return "vector"
    if len(shape) == 3 and shape == (v, k, k):
        return "matrix"
    if len(shape) == 4 and shape[1:] == (v, k, k):
        return "matrix"
    raise ShapeError(
        f"transfer: expected shape (B, V, K) or (B, V, K, K) (or without B) with V={v}, K={k}, got {shape}"
    )


def resolve_transfer(transfer: TransferLike | None, theta: torch.Tensor | None = None) -> torch.Tensor | None:
    """A transfer tensor, or the result of calling ``transfer(theta)`` (``transfer()`` without theta),
    e.g. a :class:`momoprt_torch.transfer.TransferRegression` or a bake function."""
    if transfer is None or isinstance(transfer, torch.Tensor):
        return transfer
    if callable(transfer):
        out = transfer(theta) if theta is not None else transfer()
        if not isinstance(out, torch.Tensor):
            raise TypeError(f"transfer callable: expected it to return a tensor, got {type(out).__name__}")
        return out
    raise TypeError(f"transfer: expected a tensor or a callable, got {type(transfer).__name__}")


def local_irradiance(normals: torch.Tensor, light: torch.Tensor) -> torch.Tensor:
    """Unshadowed irradiance ``(B, N, 3)`` of unit normals ``(B, N, 3)`` under ``(B, K, 3)`` light."""
    bands = bands_from_coeffs(light.shape[-2])
    y = cosine_lobe(normals, bands)
    return torch.bmm(y, light.to(normals.dtype))


def transferred_light(transfer: torch.Tensor, light: torch.Tensor) -> torch.Tensor:
    """``T l``: ``(B, V, K, K)`` with ``(B, K, 3)`` -> ``(B, V, K, 3)`` (one GEMM per batch element)."""
    b, v, k, _ = transfer.shape
    lt = light.to(transfer.dtype).expand(b, -1, -1)
    return torch.bmm(transfer.reshape(b, v * k, k), lt).view(b, v, k, lt.shape[-1])


def irradiance_from_transferred(normals: torch.Tensor, tl: torch.Tensor) -> torch.Tensor:
    """``E = sum_j A_l(j) Y_j(n) (T l)_j`` for normals ``(..., 3)`` and ``T l`` ``(..., K, 3)``."""
    return vecmat(cosine_lobe(normals, bands_from_coeffs(tl.shape[-2])), tl)


def vertex_irradiance(
    normals: torch.Tensor, light: torch.Tensor, transfer: torch.Tensor | None = None
) -> torch.Tensor:
    """Irradiance at the vertices ``(B, V, 3)``: local when ``transfer`` is ``None``, else PRT.

    Args:
        normals: ``(B, V, 3)`` unit vertex normals (needed for local and matrix transfer).
        light: ``(K, 3)`` or ``(B, K, 3)``.
        transfer: ``None``, vector ``(B, V, K)`` / ``(V, K)`` or matrix ``(B, V, K, K)`` / ``(V, K, K)``.
    """
    check_tensor(normals, (None, None, 3), "normals")
    bsz, nv, _ = normals.shape
    light = batch_light(light, bsz)
    if transfer is None:
        return local_irradiance(normals, light)
    kind = transfer_kind(transfer, nv, light.shape[1])
    if kind == "vector":
        t = transfer if transfer.dim() == 3 else transfer.unsqueeze(0)
        return torch.matmul(t.to(normals.dtype), light.to(normals.dtype)).expand(bsz, -1, -1)
    t = transfer if transfer.dim() == 4 else transfer.unsqueeze(0)
    t = t.expand(bsz, -1, -1, -1)
    return irradiance_from_transferred(normals, transferred_light(t.to(normals.dtype), light))


def lambertian(albedo: torch.Tensor, irradiance: torch.Tensor) -> torch.Tensor:
    """Outgoing radiance of a Lambertian surface, ``albedo / pi * E``."""
    return albedo * irradiance * (1.0 / math.pi)
