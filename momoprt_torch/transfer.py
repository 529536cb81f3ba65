"""MoMo-PRT: radiance transfer as a linear function of the morphable model coefficients.

For every vertex ``i`` the transfer (a vector ``t_i`` of ``K = bands**2`` coefficients, or a ``K x K``
matrix ``T_i`` stored row-major ``(j, k)`` as ``D = K*K`` numbers) is modelled as

    T_i(theta) = T0_i + W_i theta,        W_i: (D, P),  T0_i: (D,)

where ``theta`` holds ``P`` driving coefficients (by default the first 3 shape and the first 3
expression coefficients, as in the paper). Shading follows the package contract:

* vector: ``E_i = t_i . l``;
* matrix: ``E_i = sum_j A_l(j) Y_j(n_i) (T_i l)_j`` with the normal ``n_i`` of the current shape.

Layout: the weights and the offset are stored packed in ONE contiguous parameter ``basis``
``(P + 1, V, D)`` (rows ``0..P-1`` are the weights of the coefficients, row ``P`` is ``T0``), so that
``T(theta) = [theta, 1] @ basis.view(P + 1, V * D)`` is a single GEMM that reads the weights once and
writes the output once (for ``B = 1`` the same storage feeds ``addmm`` with the offset row, which
avoids the concatenation). ``scripts/benchmark_regression.py`` (1 thread, V = 1k..50k, P = 6..60,
B = 1, 8) measured the forward pass at a median 1.07x of a plain ``torch.matmul`` reading the same
bytes, the ``(V*D, P)`` layout at 1.9x, and ``addmm`` with a separate broadcast offset up to 2x slower
at ``B = 8`` (an extra pass over the output). Contracting with the light first reads the same
storage through one batched GEMM. The paper's ``(V, D, P)`` view is :attr:`TransferRegression.W`.

Training lives in :mod:`momoprt_torch.regression` (streaming ridge least squares, Adam).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import safetensors
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from . import __version__
from .checks import (
    ShapeError,
    as_tensor,
    check_finite,
    check_shape,
    check_tensor,
    check_unit_vectors,
    tensor_checksum,
)
from .radiance import TRANSFER_KINDS, cosine_lobe, transfer_dim, transfer_irradiance, unshadowed_transfer
from .sh import bands_from_coeffs, num_coeffs

__all__ = [
    "DEFAULT_COEFFICIENTS",
    "TRANSFER_KINDS",
    "CheckpointError",
    "ModelMismatchError",
    "TransferRegression",
    "choose_shading_order",
    "coefficient_names",
    "linear_transfer",
    "local_transfer",
    "pack_basis",
    "parse_coefficients",
    "regression_irradiance",
    "shading_cost",
    "theta_from_coefficients",
    "transfer_dim",
    "transfer_irradiance",
]

FORMAT_NAME = "momoprt-torch/transfer-regression"
FORMAT_VERSION = 1

#: The paper's driving coefficients: the first 3 shape and the first 3 expression components.
DEFAULT_COEFFICIENTS: tuple[tuple[str, int], ...] = (
    ("shape", 0), ("shape", 1), ("shape", 2), ("expression", 0), ("expression", 1), ("expression", 2),
)

# Temporary elements per chunk when shading: large enough to keep GEMMs efficient, small enough that
# the intermediate transfer stays in cache and never needs a huge fresh allocation.
_CHUNK_ELEMENTS = 1 << 20


class ModelMismatchError(ValueError):
    """A transfer checkpoint is used with a morphable model other than the one it was trained for."""


class CheckpointError(ValueError):
    """A transfer checkpoint is corrupt: its tensors do not match the checksum in its header."""


# ---------------------------------------------------------------------------------------------- coefficients
def _parse_one(item: Any, limits: dict[str, int | None] | None = None) -> list[tuple[str, int]]:
    """One entry: ``("shape", i)``, ``"shape:i"``, a range ``"shape:0-5"`` or ``"shape:all"``."""
    if isinstance(item, str):
        part, sep, idx = item.partition(":")
        if not sep:
            raise ValueError(f"coefficient {item!r}: expected 'shape:<i>', 'expression:<i>', "
                             "'shape:<i>-<j>', "
                             "'shape:all' or 'all'")
        item = (part.strip(), idx.strip())
    if not isinstance(item, (tuple, list)) or len(item) != 2:
        raise ValueError(f"coefficient {item!r}: expected ('shape', i), ('expression', i) or 'shape:i'")
    part, idx = str(item[0]).strip().lower(), item[1]
    if part not in ("shape", "expression"):
        raise ValueError(f"coefficient {item!r}: expected the part to be 'shape' or 'expression', "
                         f"got {part!r}")
    if idx == "all":
        limit = (limits or {}).get(part)
        if limit is None:
            raise ValueError(f"coefficients: {part}:all needs the model's num_{part}")
        return [(part, i) for i in range(limit)]
    lo, dash, hi = (
        str(idx).partition("-") if isinstance(idx, str) and not idx.startswith("-") else (idx, "", "")
    )
    try:
        first, last = int(lo), int(hi) if dash else int(lo)
    except (TypeError, ValueError):
        raise ValueError(f"coefficient {item!r}: expected an integer index or range, got {idx!r}") from None
    if first < 0 or last < first:
        raise ValueError(
            f"coefficient {item!r}: expected a non-negative index (or range lo-hi with lo <= hi)"
        )
    return [(part, i) for i in range(first, last + 1)]


def parse_coefficients(
    spec: Any = None, num_shape: int | None = None, num_expression: int | None = None
) -> list[tuple[str, int]]:
    """Normalise a description of the driving coefficients to a list of ``(part, index)`` pairs.

    Args:
        spec: ``None`` (the paper's default, :data:`DEFAULT_COEFFICIENTS`); ``"all"`` (every shape and
            expression component); a list of ``("shape", i)`` / ``("expression", i)`` pairs or strings
            ``"shape:i"``, ``"shape:i-j"`` (a range), ``"shape:all"``; the same strings joined by commas;
            or a mapping ``{"shape": n_or_indices, "expression": n_or_indices}`` where an int ``n`` means
            the first ``n`` components and ``"all"`` (or ``-1``) means every component. ``"all"`` needs
            ``num_shape`` / ``num_expression``.
        num_shape, num_expression: sizes of the model, used to resolve ``"all"`` and to validate.

    Returns:
        The list of pairs, duplicates refused.

    Example:
        >>> parse_coefficients({"shape": 2, "expression": [4]})
        [('shape', 0), ('shape', 1), ('expression', 4)]
        >>> parse_coefficients("shape:0-1,expression:all", num_shape=10, num_expression=2)
        [('shape', 0), ('shape', 1), ('expression', 0), ('expression', 1)]
    """
    limits = {"shape": num_shape, "expression": num_expression}
    if isinstance(spec, str) and spec.strip().lower() == "all":
        spec = {"shape": "all", "expression": "all"}
    if spec is None:
        out = list(DEFAULT_COEFFICIENTS)
    elif isinstance(spec, str):
        out = [pair for s in spec.split(",") if s.strip() for pair in _parse_one(s, limits)]
    elif hasattr(spec, "items"):
        out = []
        for part, sel in spec.items():
            part = str(part).lower()
            if part not in limits:
                raise ValueError(f"coefficients: expected keys 'shape' / 'expression', got {part!r}")
            if sel in ("all", -1):
                if limits[part] is None:
                    raise ValueError(f"coefficients: {part}='all' needs num_{part}")
                sel = limits[part]
            idx = range(int(sel)) if isinstance(sel, int) else [int(i) for i in sel]
            out += [(part, int(i)) for i in idx]
    else:
        out = [pair for s in spec for pair in _parse_one(s, limits)]
    if not out:
        raise ValueError(f"coefficients: {spec!r} selects no driving coefficient")
    if len(set(out)) != len(out):
        raise ValueError(f"coefficients: duplicated entries in {coefficient_names(out)}")
    for part, i in out:
        limit = num_shape if part == "shape" else num_expression
        if limit is not None and i >= limit:
            raise ValueError(f"coefficient {part}:{i}: the model has only {limit} {part} components")
    return out


def coefficient_names(coefficients: Sequence[tuple[str, int]]) -> list[str]:
    """``[("shape", 0)] -> ["shape:0"]`` (the form written to configs and checkpoints)."""
    return [f"{p}:{i}" for p, i in coefficients]


def theta_from_coefficients(
    shape: torch.Tensor | None,
    expression: torch.Tensor | None,
    coefficients: Sequence[tuple[str, int]] = DEFAULT_COEFFICIENTS,
) -> torch.Tensor:
    """Gather the driving coefficients ``theta`` from model coefficients (differentiable).

    Components beyond the given ones are zero, as in :class:`~momoprt_torch.MorphableModel`.

    Args:
        shape: ``(B, Ks)`` or ``None`` (all zero).
        expression: ``(B, Ke)`` or ``None``.
        coefficients: ``(part, index)`` pairs, see :func:`parse_coefficients`.

    Returns:
        ``(B, P)``.

    Example:
        >>> theta_from_coefficients(torch.tensor([[1.0, 2.0]]), None, [("shape", 1), ("expression", 0)])
        tensor([[2., 0.]])
    """
    shape = None if shape is None else as_tensor(shape, "shape")
    expression = None if expression is None else as_tensor(expression, "expression")
    ref = shape if shape is not None else expression
    if ref is None:
        raise ValueError("theta_from_coefficients: expected at least one of shape / expression")
    batch = ref.shape[0] if ref.dim() == 2 else 1
    parts = []
    for name, x in (("shape", shape), ("expression", expression)):
        if x is None:
            x = ref.new_zeros(batch, 0)
        if x.dim() == 1:
            x = x.unsqueeze(0)
        check_tensor(x, ("B", None), name, {"B": batch}, finite=False)
        parts.append(x.to(ref.dtype))
    ks, ke = parts[0].shape[1], parts[1].shape[1]
    pool = torch.cat([parts[0], parts[1], ref.new_zeros(batch, 1)], dim=1)
    zero = ks + ke
    idx = [
        (i if i < ks else zero) if p == "shape" else (ks + i if i < ke else zero) for p, i in coefficients
    ]
    return pool[:, torch.tensor(idx, dtype=torch.long, device=pool.device)]


# --------------------------------------------------------------------------------------------- pure functions
def pack_basis(weight: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Pack ``weight (P, V, D)`` and ``offset (V, D)`` into the ``(P + 1, V, D)`` basis (offset last)."""
    sizes = check_tensor(weight, ("P", "V", "D"), "weight")
    check_tensor(offset, ("V", "D"), "offset", sizes)
    return torch.cat([weight, offset.unsqueeze(0).to(weight.dtype)], dim=0)


def _check_theta(theta: torch.Tensor, num_params: int) -> None:
    """``theta`` is a finite ``(B, P)`` batch with ``B >= 1`` (one cheap reduction)."""
    if theta.dim() != 2 or theta.shape[1] != num_params or theta.shape[0] == 0:
        raise ShapeError(f"theta: expected shape (B, {num_params}) with B >= 1, got {tuple(theta.shape)}")
    check_finite(theta, "theta")


def _augment(theta: torch.Tensor) -> torch.Tensor:
    """``[theta, 1]``: ``(B, P + 1)``."""
    return torch.cat([theta, theta.new_ones(theta.shape[0], 1)], dim=1)


def _affine(theta: torch.Tensor, x: torch.Tensor | None, flat: torch.Tensor) -> torch.Tensor:
    """``[theta, 1] @ flat`` for a packed ``(P + 1, M)`` matrix (offset in the last row).

    For one sample ``addmm`` with the offset row is fastest (no concatenation; measured); for a batch
    the packed GEMM avoids ``addmm``'s extra pass over the broadcast output (2x at B = 8).
    """
    if x is None:
        return torch.addmm(flat[-1:], theta, flat[:-1])
    return x @ flat


def linear_transfer(theta: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """``T(theta) = T0 + W theta`` for all vertices as one GEMM ``[theta, 1] @ basis``.

    Args:
        theta: ``(B, P)``.
        basis: ``(P + 1, V, D)`` contiguous, offset ``T0`` in the last row (:func:`pack_basis`).

    Returns:
        ``(B, V, D)``.

    Example:
        >>> basis = torch.stack([torch.ones(2, 3), torch.full((2, 3), 5.0)])  # P = 1
        >>> linear_transfer(torch.tensor([[2.0]]), basis)[0, 0]
        tensor([7., 7., 7.])
    """
    p1, v, d = basis.shape
    _check_theta(theta, p1 - 1)
    theta = theta.to(basis.dtype)
    x = None if theta.shape[0] == 1 else _augment(theta)
    return _affine(theta, x, basis.view(p1, v * d)).view(-1, v, d)


def local_transfer(normals: torch.Tensor, bands: int, kind: str = "vector") -> torch.Tensor:
    """The unshadowed (local) transfer, so that shading it reproduces :func:`momoprt_torch.sh.irradiance`.

    Same as :func:`momoprt_torch.radiance.unshadowed_transfer` (shade it with
    :func:`momoprt_torch.radiance.transfer_irradiance`, re-exported here).

    Args:
        normals: unit normals ``(..., V, 3)``.
        bands: number of SH bands.
        kind: ``"vector"`` -> ``A_l Y(n)`` ``(..., V, K)``; ``"matrix"`` -> the identity
            ``(..., V, K, K)`` (an expanded view; the normal enters at shading time).

    Example:
        >>> n = torch.tensor([[0.0, 0.0, 1.0]])
        >>> local_transfer(n, 2).shape, local_transfer(n, 2, "matrix").shape
        (torch.Size([1, 4]), torch.Size([1, 4, 4]))
    """
    check_tensor(normals, ("...", None, 3), "normals")
    return unshadowed_transfer(normals, bands, kind)


def _check_light(light: torch.Tensor, k: int, batch: int) -> torch.Tensor:
    """Light as ``(1, K, 3)`` (shared) or ``(B, K, 3)``."""
    if light.dim() == 2:
        check_tensor(light, (k, 3), "light")
        return light.unsqueeze(0)
    check_tensor(light, (None, k, 3), "light")
    if light.shape[0] not in (1, batch):
        raise ShapeError(f"light: expected shape ({k}, 3), (1, {k}, 3) or ({batch}, {k}, 3), got "
                         f"{tuple(light.shape)}")
    return light


def shading_cost(
    order: str, batch: int, num_params: int, num_vertices: int, bands: int, kind: str, shared_light: bool
) -> int:
    """Elements read + written by one shading order (the memory traffic that bounds it on CPU).

    With ``W`` the ``(P + 1) V D`` basis and ``K' = 1`` (vector) or ``K`` (matrix):

    * ``theta_first``: read ``W`` once, write and read ``T(theta)`` ``(B, V, D)``, write and read
      ``T l`` ``(B, V, K', 3)``;
    * ``light_first``: per distinct light read ``W`` and write and read ``W l`` ``(P + 1, V, K', 3)``;
      then write and read ``(W l) theta`` ``(B, V, K', 3)``.
    """
    k = num_coeffs(bands)
    d = transfer_dim(bands, kind)
    rows = 1 if kind == "vector" else k
    w = (num_params + 1) * num_vertices * d
    tail = 2 * batch * num_vertices * rows * 3
    if order == "theta_first":
        return w + 2 * batch * num_vertices * d + tail
    if order == "light_first":
        lights = 1 if shared_light else batch
        return lights * (w + 2 * (num_params + 1) * num_vertices * rows * 3) + tail
    raise ValueError(f"order: expected 'theta_first' or 'light_first', got {order!r}")


def choose_shading_order(
    batch: int, num_params: int, num_vertices: int, bands: int, kind: str, shared_light: bool
) -> str:
    """The order with the smaller memory traffic (:func:`shading_cost`); ties go to ``theta_first``.

    In words: with one light shared by the batch, contract the light first when ``W l`` is smaller
    than the batch of transfers, i.e. when ``3 (P + 1) < B K`` (vector and matrix alike: ``K'`` rows of
    3 instead of ``K'`` rows of ``K``); with one light per batch element the light-first order would
    read the weights ``B`` times and is never chosen for ``B > 1``. So a single shape (``B = 1``, the
    fitting loop) always goes ``theta_first``. Measured over the benchmark grid (1 thread) the chosen
    order was within 10% of the faster one in 89% of the configurations and never more than 1.3x
    slower (at ``B = 8``, ``P = 60`` light-first is sometimes faster than the byte count says, as
    the theta-first GEMM then does more arithmetic per weight).
    """
    costs = {
        o: shading_cost(o, batch, num_params, num_vertices, bands, kind, shared_light)
        for o in ("theta_first", "light_first")
    }
    return "light_first" if costs["light_first"] < costs["theta_first"] else "theta_first"


def regression_irradiance(
    theta: torch.Tensor,
    basis: torch.Tensor,
    light: torch.Tensor,
    normals: torch.Tensor | None = None,
    kind: str = "vector",
    order: str = "auto",
    chunk_elements: int = _CHUNK_ELEMENTS,
) -> torch.Tensor:
    """MoMo-PRT irradiance ``E(theta)`` without materialising the full transfer of every vertex.

    Works in vertex chunks; inside a chunk either ``T(theta)`` is formed and shaded
    (``theta_first``) or the light is contracted into the weights first (``light_first``:
    vector ``E = (W l) theta + T0 l``; matrix ``E_i = sum_j u_ij ((W l) theta + T0 l)_ij``,
    ``u_ij = A_l(j) Y_j(n_i)``). ``order="auto"`` picks the order with less memory traffic
    (:func:`choose_shading_order`). The result equals
    ``transfer_irradiance(linear_transfer(theta, basis), light, kind, normals)``.

    Args:
        theta: ``(B, P)``.
        basis: ``(P + 1, V, D)`` (weights, then the offset; :func:`pack_basis`).
        light: ``(K, 3)`` or ``(B, K, 3)``.
        normals: ``(B, V, 3)``, required for matrix transfer.
        kind: ``"vector"`` or ``"matrix"``.
        order: ``"auto"``, ``"theta_first"`` or ``"light_first"``.
        chunk_elements: bound on the temporary elements per chunk.

    Returns:
        ``(B, V, 3)``, differentiable in ``theta``, ``light``, ``normals`` (and the basis).
    """
    if kind not in TRANSFER_KINDS:
        raise ValueError(f"kind: expected one of {TRANSFER_KINDS}, got {kind!r}")
    check_shape(basis, (None, "V", "D"), "basis")
    p1, nv, d = basis.shape
    _check_theta(theta, p1 - 1)
    b = theta.shape[0]
    dtype = basis.dtype
    k = d if kind == "vector" else math.isqrt(d)
    if k * k != d and kind == "matrix":
        raise ShapeError(f"basis: expected D = K*K for matrix transfer, got D={d}")
    bands = bands_from_coeffs(k)
    lt = _check_light(light, k, b).to(dtype)
    shared = lt.shape[0] == 1
    theta = theta.to(dtype)
    x = None if b == 1 else _augment(theta)  # (B, P + 1)
    u = None
    if kind == "matrix":
        if normals is None:
            raise ValueError("regression_irradiance: matrix transfer needs normals (B, V, 3) of the "
                             "current shape")
        check_tensor(normals, (b, nv, 3), "normals", finite=False)
        check_unit_vectors(normals, "normals")  # zero normals would shade as a constant, NaN ones as NaN
        u = cosine_lobe(normals.to(dtype), bands)  # (B, V, K)
    if order == "auto":
        order = choose_shading_order(b, p1 - 1, nv, bands, kind, shared)
    if order not in ("theta_first", "light_first"):
        raise ValueError(f"order: expected 'auto', 'theta_first' or 'light_first', got {order!r}")
    rows = 1 if kind == "vector" else k
    per_vertex = b * d if order == "theta_first" else p1 * rows * 3 * lt.shape[0] + b * rows * 3
    step = max(1, min(nv, chunk_elements // max(per_vertex, 1)))
    l_t = lt[0].transpose(0, 1).contiguous() if shared else None  # (3, K)
    out = []
    for s in range(0, nv, step):
        e = min(nv, s + step)
        nc = e - s
        w = basis[:, s:e].reshape(p1, nc * d)  # views (strided when chunked): W is never copied
        if order == "theta_first":
            t = _affine(theta, x, w)  # (B, Vc*D)
            if not shared:
                tl = t.view(b, nc * rows, k) @ lt  # (B, Vc*K', 3)
            else:
                # (3, K) @ T^T: measured faster than T @ (K, 3) for this skinny product
                n = (l_t @ t.view(b * nc * rows, k).T).view(3, b, nc, rows)
                if kind == "vector":
                    out.append(n[..., 0].permute(1, 2, 0))
                else:
                    out.append((n * u[:, s:e]).sum(-1).permute(1, 2, 0))
                continue
            if kind == "vector":
                out.append(tl.view(b, nc, 3))
                continue
        elif shared:
            w3 = basis[:, s:e].reshape(p1, nc * rows, k)
            wl = torch.matmul(l_t, w3.transpose(1, 2))  # (P+1, 3, Vc*K'): W l, reading W once
            n = _affine(theta, x, wl.view(p1, 3 * nc * rows)).view(b, 3, nc, rows)
            if kind == "vector":
                out.append(n[..., 0].transpose(1, 2))
            else:
                out.append((n * u[:, None, s:e, :]).sum(-1).transpose(1, 2))
            continue
        else:
            w3 = basis[:, s:e].reshape(1, p1, nc * rows, k)
            wl = (w3 @ lt.unsqueeze(1)).view(b, p1, nc * rows * 3)  # (B, P+1, Vc*K'*3): W read B times
            tl = (_augment(theta).unsqueeze(1) @ wl).squeeze(1)
            if kind == "vector":
                out.append(tl.view(b, nc, 3))
                continue
        # sum_j u_ij (T l)_ij as batched (1 x K) @ (K x 3): measured faster than multiply-and-sum.
        out.append((u[:, s:e].unsqueeze(-2) @ tl.view(b, nc, k, 3)).squeeze(-2))
    return out[0].contiguous() if len(out) == 1 else torch.cat(out, dim=1)


# ---------------------------------------------------------------------------------------------- module
def _json_default(o: Any) -> Any:
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


class TransferRegression(nn.Module):
    """Per-vertex linear transfer ``T_i(theta) = T0_i + W_i theta`` (MoMo-PRT) as a plain ``nn.Module``.

    State (all in ``state_dict``):

    * ``basis`` ``(P + 1, V, D)``, an ``nn.Parameter``: rows ``0..P-1`` hold the weights of the
      driving coefficients, row ``P`` the offset ``T0`` (packed so that evaluation is one GEMM).
      Views: :attr:`weight` ``(P, V, D)``, :attr:`offset` = :attr:`T0` ``(V, D)``, :attr:`W`
      ``(V, D, P)``.
    * ``vertex_index`` ``(V,)`` int64 buffer: the vertices of the baked model the rows belong to.

    The basis is a *parameter* so that gradient training and fine-tuning work with any optimiser,
    but it is created frozen (``requires_grad=False``): the usual use is differentiating shading with
    respect to ``theta``, and a trainable basis would make autograd accumulate a basis-sized gradient
    every step. ``trainable=True`` or ``module.requires_grad_(True)`` unfreezes it.

    Args:
        num_vertices: ``V``.
        bands: SH bands (``K = bands**2``).
        kind: ``"vector"`` (``D = K``) or ``"matrix"`` (``D = K*K``, row-major ``(j, k)``).
        coefficients: driving coefficients, see :func:`parse_coefficients` (default: the paper's
            first 3 shape + first 3 expression components).
        weight: optional initial weights ``(P, V, D)`` (or ``(V, D, P)`` with ``weight_layout="vdp"``).
        offset: optional initial ``T0`` ``(V, D)``; default zero.
        basis: alternatively the packed ``(P + 1, V, D)`` basis (used without a copy when it already
            has the dtype, device and contiguity).
        vertex_index: ``(V,)`` model vertex ids; default ``arange(V)``.
        model_hash: :meth:`MorphableModel.model_hash` of the model the transfer belongs to.
        metadata: JSON-serialisable dict (training settings, report, ...), saved with the checkpoint.
        trainable: ``requires_grad`` of the basis.
        dtype, device: of the basis (default: of ``weight``/``offset``, else float32 on CPU).

    Example:
        >>> reg = TransferRegression(num_vertices=100, bands=3, kind="vector")
        >>> theta = torch.zeros(2, reg.num_params, requires_grad=True)
        >>> reg(theta).shape
        torch.Size([2, 100, 9])
        >>> light = torch.randn(9, 3)
        >>> reg.irradiance(theta, light).shape
        torch.Size([2, 100, 3])
    """

    def __init__(
        self,
        num_vertices: int,
        bands: int = 3,
        kind: str = "vector",
        coefficients: Any = None,
        weight: torch.Tensor | None = None,
        offset: torch.Tensor | None = None,
        vertex_index: torch.Tensor | None = None,
        model_hash: str | None = None,
        metadata: dict | None = None,
        trainable: bool = False,
        weight_layout: str = "pvd",
        basis: torch.Tensor | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        mixing: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        if int(num_vertices) < 1:
            raise ValueError(f"num_vertices: expected a positive int, got {num_vertices}")
        nv = int(num_vertices)
        d = transfer_dim(bands, kind)
        coeffs = parse_coefficients(coefficients)
        p = len(coeffs)
        if mixing is not None:
            check_tensor(mixing, (None, p), "mixing")
            p = mixing.shape[0]  # the basis holds one row per code, not per coefficient
        given = basis if basis is not None else weight if weight is not None else offset
        if dtype is None:
            dtype = (given.dtype if given is not None and given.is_floating_point()
                     else torch.get_default_dtype())
        if device is None:
            device = given.device if given is not None else torch.device("cpu")
        if basis is not None:
            if weight is not None or offset is not None:
                raise ValueError("TransferRegression: pass either basis or weight/offset, not both")
            check_tensor(basis, (p + 1, nv, d), "basis")
            basis = basis.detach().to(device=device, dtype=dtype).contiguous()
        else:
            basis = torch.zeros(p + 1, nv, d, dtype=dtype, device=device)
            if weight is not None:
                if weight_layout == "vdp":
                    check_tensor(weight, (nv, d, p), "weight")
                    weight = weight.permute(2, 0, 1)
                elif weight_layout == "pvd":
                    check_tensor(weight, (p, nv, d), "weight")
                else:
                    raise ValueError(f"weight_layout: expected 'pvd' or 'vdp', got {weight_layout!r}")
                basis[:p] = weight.detach()
            if offset is not None:
                check_tensor(offset, (nv, d), "offset")
                basis[p] = offset.detach()
        if vertex_index is None:
            vertex_index = torch.arange(nv)
        vertex_index = torch.as_tensor(vertex_index, dtype=torch.int64)
        check_shape(vertex_index, (nv,), "vertex_index")
        if int(vertex_index.min()) < 0:
            raise ValueError("vertex_index: expected model vertex ids >= 0, got "
                             f"{int((vertex_index < 0).sum())} "
                             f"negative (min {int(vertex_index.min())})")
        self.bands = int(bands)
        self.kind = kind
        self.coefficients: list[tuple[str, int]] = coeffs
        self.model_hash = model_hash
        self.metadata: dict = dict(metadata or {})
        self.basis = nn.Parameter(basis, requires_grad=trainable)
        self.register_buffer("vertex_index", vertex_index.to(device).contiguous())
        # (R, P) low-rank code of a compressed regression (see compress); empty = none, and then not in the
        # state_dict, which stays {basis, vertex_index} as for every uncompressed checkpoint.
        mix = torch.zeros(0, len(coeffs)) if mixing is None else mixing.detach()
        self.register_buffer("mixing", mix.to(device=device, dtype=dtype).contiguous(),
                             persistent=mixing is not None)

    # ------------------------------------------------------------------ sizes and views
    @property
    def num_vertices(self) -> int:
        return self.basis.shape[1]

    @property
    def num_params(self) -> int:
        """``P``, the number of driving coefficients."""
        return len(self.coefficients)

    @property
    def rank(self) -> int:
        """Rows of weights in the basis: ``P``, or ``R < P`` for a :meth:`compress`-ed regression."""
        return self.basis.shape[0] - 1

    @property
    def compressed(self) -> bool:
        return self.mixing.shape[0] > 0

    @property
    def num_coeffs(self) -> int:
        """``K = bands**2``."""
        return num_coeffs(self.bands)

    @property
    def dim(self) -> int:
        """``D`` per vertex: ``K`` (vector) or ``K*K`` (matrix)."""
        return self.basis.shape[2]

    @property
    def coefficient_names(self) -> list[str]:
        return coefficient_names(self.coefficients)

    @property
    def weight(self) -> torch.Tensor:
        """The weights ``(P, V, D)`` (a view of :attr:`basis`; ``(R, V, D)`` codes when compressed)."""
        return self.basis[:-1]

    @property
    def offset(self) -> torch.Tensor:
        """The offset ``T0`` ``(V, D)``: the transfer at ``theta = 0`` (a view of :attr:`basis`)."""
        return self.basis[-1]

    @property
    def W(self) -> torch.Tensor:  # the paper's name
        """The weights as ``(V, D, P)`` (a view of :attr:`basis`; expanded from the codes when compressed)."""
        if self.compressed:
            return torch.einsum("rvd,rp->vdp", self.basis[:-1], self.mixing)
        return self.basis[:-1].permute(1, 2, 0)

    @property
    def T0(self) -> torch.Tensor:
        """Same as :attr:`offset`."""
        return self.basis[-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.basis.dtype

    @property
    def device(self) -> torch.device:
        return self.basis.device

    def _theta(self, theta: torch.Tensor) -> torch.Tensor:
        theta = as_tensor(theta, "theta", None if isinstance(theta, torch.Tensor) else self.dtype,
                          self.device)
        if theta.dim() == 1:
            theta = theta.unsqueeze(0)
        if theta.dim() != 2 or theta.shape[1] != self.num_params or theta.shape[0] == 0:
            raise ShapeError(f"theta: expected shape (B, {self.num_params}) with B >= 1 for coefficients "
                             f"{self.coefficient_names}, got {tuple(theta.shape)}")
        if not theta.is_floating_point():
            raise TypeError(f"theta: expected a floating point tensor, got dtype {theta.dtype}")
        theta = theta.to(self.dtype)
        return theta @ self.mixing.T if self.compressed else theta

    # ------------------------------------------------------------------ evaluation
    def theta_from_coefficients(
        self, shape: torch.Tensor | None = None, expression: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``theta (B, P)`` from model coefficients ``shape (B, Ks)``, ``expression (B, Ke)``."""
        return theta_from_coefficients(shape, expression, self.coefficients).to(self.dtype)

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        """Transfer for driving coefficients.

        Args:
            theta: ``(B, P)`` (``(P,)`` is a batch of one).

        Returns:
            vector ``(B, V, K)`` or matrix ``(B, V, K, K)``; differentiable in ``theta``.
        """
        t = linear_transfer(self._theta(theta), self.basis)
        if self.kind == "matrix":
            k = self.num_coeffs
            return t.view(t.shape[0], self.num_vertices, k, k)
        return t

    def transfer(self, shape: torch.Tensor | None = None,
                 expression: torch.Tensor | None = None) -> torch.Tensor:
        """``forward(theta_from_coefficients(shape, expression))``."""
        return self(self.theta_from_coefficients(shape, expression))

    def transferred_light(self, theta: torch.Tensor, light: torch.Tensor) -> torch.Tensor:
        """``T(theta) l`` for every row: ``(B, V, K, 3)`` (matrix transfer; the renderer shades it with the
        current normals), without forming ``T(theta)`` when it can.

        With one light ``(K, 3)`` and no gradient wanted with respect to it or the basis (rendering a given
        light), the light is contracted into the basis once and cached: each call then reads ``(R + 1) V K 3``
        numbers instead of ``(R + 1) V K K``, a third. Otherwise ``T(theta)`` is formed and multiplied.
        Differentiable in ``theta`` either way.
        """
        self._need_matrix("transferred_light")
        th = self._theta(theta)
        check_finite(th, "theta")
        k = self.num_coeffs
        if light.dim() == 3 and th.shape[0] == 1:  # one shape under several lights
            th = th.expand(light.shape[0], -1)
        lt = _check_light(light, k, th.shape[0]).to(self.dtype)
        needs_grad = torch.is_grad_enabled() and (lt.requires_grad or self.basis.requires_grad)
        if lt.shape[0] == 1 and not needs_grad:
            wl = self._light_contraction(lt[0])  # (R + 1, V * K * 3)
            x = None if th.shape[0] == 1 else _augment(th)
            return _affine(th, x, wl).view(th.shape[0], self.num_vertices, k, 3)
        t = linear_transfer(th, self.basis).view(th.shape[0], self.num_vertices, k, k)
        return t @ lt.unsqueeze(1)

    def _light_contraction(self, light: torch.Tensor) -> torch.Tensor:
        """``W l`` ``(R + 1, V K 3)`` for one light ``(K, 3)``, cached for the last light and basis seen."""
        key = (tuple(light.flatten().tolist()), self.basis.data_ptr(), self.basis._version, self.basis.dtype)
        cache = self.__dict__.get("_light_cache")
        if cache is None or cache[0] != key:
            k = self.num_coeffs
            with torch.no_grad():
                wl = torch.matmul(self.basis.detach().view(-1, self.num_vertices * k, k), light)
            cache = (key, wl.reshape(self.basis.shape[0], -1))
            self.__dict__["_light_cache"] = cache
        return cache[1]

    def irradiance(
        self,
        theta: torch.Tensor,
        light: torch.Tensor,
        normals: torch.Tensor | None = None,
        order: str = "auto",
    ) -> torch.Tensor:
        """Shaded irradiance without materialising more than needed (see :func:`regression_irradiance`).

        Args:
            theta: ``(B, P)``.
            light: ``(K, 3)`` shared or ``(B, K, 3)`` per batch element.
            normals: ``(B, V, 3)`` unit normals of the current shape (matrix transfer only), for the
                vertices of this module (``model_normals[:, module.vertex_index]``).
            order: ``"auto"`` (least memory traffic), ``"theta_first"`` or ``"light_first"``.

        Returns:
            ``(B, V, 3)``; the Lambertian radiance is ``albedo / pi * E``.
        """
        return regression_irradiance(self._theta(theta), self.basis, light, normals, self.kind, order)

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_constant(
        cls,
        transfer: torch.Tensor,
        coefficients: Any = None,
        kind: str | None = None,
        **kwargs,
    ) -> TransferRegression:
        """A regression that ignores ``theta``: ``W = 0``, ``T0 = transfer``.

        Args:
            transfer: vector ``(V, K)`` or matrix ``(V, K, K)`` (e.g. :func:`local_transfer` for the
                local model, or the bake of the mean shape).
            coefficients: driving coefficients (only for the size of ``theta``).
            kind: inferred from ``transfer.dim()`` when ``None``.
        """
        kind = kind or ("vector" if transfer.dim() == 2 else "matrix")
        if kind == "vector":
            check_tensor(transfer, ("V", "K"), "transfer")
        else:
            check_tensor(transfer, ("V", "K", "K"), "transfer")
        bands = bands_from_coeffs(transfer.shape[1])
        nv = transfer.shape[0]
        return cls(nv, bands, kind, coefficients, offset=transfer.reshape(nv, -1), **kwargs)

    def subset(self, vertices: torch.Tensor | Sequence[int]) -> TransferRegression:
        """Keep only some vertices (a bool mask ``(V,)`` or indices into this module's rows).

        The result owns a contiguous copy, so shading a small scene reads only its own weights;
        ``vertex_index`` keeps pointing at the original model's vertices.
        """
        sel = torch.as_tensor(vertices, device=self.device)
        if sel.dtype == torch.bool:
            check_shape(sel, (self.num_vertices,), "vertices")
            sel = torch.nonzero(sel).squeeze(1)
        else:
            sel = sel.long().reshape(-1)
            if sel.numel() and (int(sel.min()) < 0 or int(sel.max()) >= self.num_vertices):
                raise ShapeError(f"vertices: expected indices in [0, {self.num_vertices}), got range "
                                 f"[{int(sel.min())}, {int(sel.max())}]")
        if sel.numel() == 0:
            raise ValueError("subset: the selection keeps no vertex")
        return TransferRegression(
            sel.numel(), self.bands, self.kind, self.coefficients, basis=self.basis.detach()[:, sel],
            vertex_index=self.vertex_index[sel], model_hash=self.model_hash, metadata=self.metadata,
            trainable=self.basis.requires_grad, mixing=self.mixing if self.compressed else None,
        )

    def compress(self, rank: int, scale: torch.Tensor | Sequence[float] | None = None) -> TransferRegression:
        """A low-rank copy: ``W theta ~= U (M theta)`` with ``R = rank`` shared transfer modes ``U``
        ``(R, V, D)`` and a code ``M`` ``(R, P)`` (:attr:`mixing`), the truncated SVD of the weights.

        Evaluation then reads ``(R + 1) V D`` numbers instead of ``(P + 1) V D``: an all-component
        regression (``P`` in the hundreds) costs what an ``R``-coefficient one does. The truncation is
        optimal for coefficients of RMS ``scale`` (default 1 for every coefficient: the model's standard
        deviations; blendshape weights live in [0, 1]). Time and error against rank:
        ``scripts/transfer_limit.py``.

        Args:
            rank: ``R``, ``1 <= R`` (``R >= P`` returns an uncompressed copy).
            scale: ``(P,)`` RMS of each driving coefficient, weighting the truncation.

        Example:
            >>> reg = TransferRegression(50, 2, "vector", {"shape": 6})
            >>> _ = reg.basis.data.normal_()
            >>> small = reg.compress(2)
            >>> small.rank, small.num_params, small(torch.zeros(1, 6)).shape
            (2, 6, torch.Size([1, 50, 4]))
        """
        rank = int(rank)
        if rank < 1:
            raise ValueError(f"rank: expected an integer >= 1, got {rank}")
        w = self.W.permute(2, 0, 1).reshape(self.num_params, -1).to(torch.float64)  # (P, V*D)
        s = torch.ones(self.num_params, dtype=torch.float64) if scale is None else torch.as_tensor(
            scale, dtype=torch.float64).reshape(-1)
        if s.shape != (self.num_params,) or not bool((s > 0).all()) or not bool(torch.isfinite(s).all()):
            raise ValueError(
                f"scale: expected {self.num_params} positive finite values, got {tuple(s.shape)}"
            )
        if rank >= self.num_params:
            u, mix = w, torch.eye(self.num_params, dtype=torch.float64)
        else:
            ws = w * s[:, None]
            # SVD through the (P, P) Gram matrix: P is small, V*D is not.
            evals, evecs = torch.linalg.eigh(ws @ ws.T)
            top = torch.argsort(evals, descending=True)[:rank]
            sv = evals[top].clamp_min(0).sqrt()
            keep = sv > sv[0] * 1e-12
            vt = evecs[:, top].T[keep]  # (R, P), orthonormal rows
            sv = sv[keep]
            u = (vt @ ws) / sv[:, None]  # (R, V*D), orthonormal rows
            mix = sv[:, None] * vt / s[None, :]  # W ~= u^T mix
        basis = torch.cat([u.to(self.dtype).view(-1, self.num_vertices, self.dim),
                           self.offset.detach()[None]])
        meta = {**self.metadata,
                "compressed": {"rank": int(basis.shape[0] - 1), "from_params": self.num_params}}
        return TransferRegression(
            self.num_vertices, self.bands, self.kind, self.coefficients, basis=basis,
            vertex_index=self.vertex_index,
            model_hash=self.model_hash, metadata=meta, mixing=mix.to(self.dtype), dtype=self.dtype,
            device=self.device,
        )

    def shadow_bound(self, ranges: torch.Tensor | Sequence[float] | float = 3.0) -> torch.Tensor:
        """Per row, an upper bound on ``max |T_i(theta) - I|`` (entries, matrix transfer) over
        ``|theta_p| <= ranges_p``: ``max |T0_i - I| + sum_p ranges_p |W_ip|`` ``(V,)``.

        Exact but pessimistic when many coefficients drive the transfer (the worst case adds every
        weight); :meth:`shadow_deviation` measures it on coefficient samples instead.
        """
        self._need_matrix("shadow_bound")
        r = torch.as_tensor(ranges, dtype=self.dtype, device=self.device).expand(self.num_params)
        with torch.no_grad():
            dev = (self.offset - self._identity()).abs()  # (V, D)
            if self.compressed:
                code = (self.mixing.abs() * r).sum(1)  # (R,) a looser but cheap bound through the codes
                dev = dev + torch.einsum("rvd,r->vd", self.basis[:-1].abs(), code)
            else:
                dev = dev + torch.einsum("pvd,p->vd", self.basis[:-1].abs(), r)
            return dev.amax(1)

    def shadow_deviation(self, theta: torch.Tensor, batch: int = 16) -> torch.Tensor:
        """Per row, ``max |T_i(theta) - I|`` (entries, matrix transfer) over the samples ``theta (N, P)``
        ``(V,)``: how far from unshadowed each vertex gets on faces drawn as they occur."""
        self._need_matrix("shadow_deviation")
        eye = self._identity()
        out = torch.zeros(self.num_vertices, dtype=self.dtype, device=self.device)
        with torch.no_grad():
            for s in range(0, theta.shape[0], batch):
                dev = (self(theta[s:s + batch]).flatten(2) - eye).abs().amax(2).amax(0)
                out = torch.maximum(out, dev)
        return out

    def _need_matrix(self, what: str) -> None:
        if self.kind != "matrix":
            raise ValueError(f"{what}: matrix transfer only (a vector transfer carries the normal, which the "
                             "regression does not see)")

    def _identity(self) -> torch.Tensor:
        return torch.eye(self.num_coeffs, dtype=self.dtype, device=self.device).reshape(-1)

    def coefficient_ranges(self, model: Any = None, sigma: float = 3.0) -> torch.Tensor:
        """``(P,)`` bound on ``|theta_p|``: ``sigma`` standard deviations, or the largest blendshape weight of
        ``model.expression_range`` (e.g. 1 for ICT-FaceKit) for its expression coefficients."""
        expr = getattr(model, "expression_range", None)
        top = max(abs(float(expr[0])), abs(float(expr[1]))) if expr is not None else float(sigma)
        return torch.tensor([top if part == "expression" else float(sigma) for part, _ in self.coefficients],
                            dtype=self.dtype, device=self.device)

    def prune(self, tolerance: float, ranges: torch.Tensor | Sequence[float] | float = 3.0,
              theta: torch.Tensor | None = None) -> TransferRegression:
        """Keep only the rows that get shadowed: deviation from ``T = I`` above ``tolerance`` (matrix
        transfer).

        The deviation is :meth:`shadow_deviation` on coefficient samples ``theta (N, P)`` when given (faces as
        they occur), else the worst-case :meth:`shadow_bound` over ``ranges`` (default +-3 standard
        deviations; :meth:`coefficient_ranges` gives 1 for blendshape weights in [0, 1]). The dropped
        vertices are shaded by the local model wherever the transfer is used
        (:func:`~momoprt_torch.rendering.render`,
        the fitter), so a scene pays for shadows only where they are. Time and error against ``tolerance``:
        ``scripts/transfer_limit.py``.
        """
        if not tolerance >= 0:
            raise ValueError(f"tolerance: expected a number >= 0, got {tolerance}")
        dev = self.shadow_bound(ranges) if theta is None else self.shadow_deviation(self._theta_in(theta))
        keep = dev > tolerance
        if not bool(keep.any()):
            keep[0] = True  # keep one row: an empty module has no shape
        out = self.subset(keep)
        out.metadata = {**self.metadata, "pruned": {"tolerance": float(tolerance), "kept": int(keep.sum()),
                                                    "of": self.num_vertices,
                                                    "by": "bound" if theta is None
                                                    else f"{theta.shape[0]} samples"}}
        return out

    def _theta_in(self, theta: torch.Tensor) -> torch.Tensor:
        check_tensor(theta, (None, self.num_params), "theta")
        return theta.to(self.dtype)

    # ------------------------------------------------------------------ model identity
    def check_model(self, model: Any) -> None:
        """Raise :class:`ModelMismatchError` unless ``model`` (a :class:`MorphableModel` or a hash
        string) is the model this transfer was trained for."""
        if self.model_hash is None:
            return
        other = model if isinstance(model, str) else model.model_hash()
        if other != self.model_hash:
            name = getattr(model, "name", "given")
            raise ModelMismatchError(
                f"transfer regression was trained for model hash {self.model_hash}, but the {name} model "
                f"has hash {other}; retrain it for this model (python scripts/train.py model=...) or "
                "load the model it was trained on"
            )
        nv = getattr(model, "num_vertices", None)
        if nv is not None and int(self.vertex_index.max()) >= nv:
            raise ModelMismatchError(
                f"transfer regression covers model vertices up to {int(self.vertex_index.max())}, "
                f"but the model has {nv} vertices"
            )

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, metadata: dict | None = None) -> Path:
        """Write a safetensors checkpoint (tensors ``basis`` and ``vertex_index``).

        The header metadata holds the format name and version, ``model_hash``, ``coefficients``,
        ``bands``, ``kind``, ``num_vertices``, ``dtype``, ``metadata`` (this module's dict updated with
        the argument: training settings, report...), library versions and ``checksum`` (sha256 of the
        tensors, :func:`~momoprt_torch.checks.tensor_checksum`, verified by :meth:`load`).
        """
        meta = dict(self.metadata)
        meta.update(metadata or {})
        header = {
            "format": FORMAT_NAME,
            "format_version": str(FORMAT_VERSION),
            "model_hash": self.model_hash or "",
            "coefficients": json.dumps(self.coefficient_names),
            "bands": str(self.bands),
            "kind": self.kind,
            "num_vertices": str(self.num_vertices),
            "dtype": str(self.dtype).replace("torch.", ""),
            "metadata": json.dumps(meta, default=_json_default),
            "versions": json.dumps({
                "momoprt_torch": __version__, "torch": torch.__version__,
                "safetensors": getattr(safetensors, "__version__", "unknown"),
            }),
        }
        tensors = {
            "basis": self.basis.detach().cpu().contiguous(),
            "vertex_index": self.vertex_index.cpu().contiguous(),
        }
        if self.compressed:
            tensors["mixing"] = self.mixing.detach().cpu().contiguous()
        header["checksum"] = tensor_checksum(tensors)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file(tensors, str(path), metadata=header)
        return path

    @staticmethod
    def read_metadata(path: str | os.PathLike) -> dict:
        """The decoded header of a checkpoint (without loading the tensors)."""
        try:
            with safe_open(str(path), framework="pt") as f:
                raw = f.metadata() or {}
        except SafetensorError as err:
            raise CheckpointError(f"{path}: unreadable checkpoint ({err})") from err
        if raw.get("format") != FORMAT_NAME:
            raise ValueError(f"{path}: not a {FORMAT_NAME} checkpoint (format={raw.get('format')!r})")
        out: dict[str, Any] = dict(raw)
        for key in ("coefficients", "metadata", "versions"):
            out[key] = json.loads(raw.get(key, "null"))
        out["bands"] = int(raw["bands"])
        out["num_vertices"] = int(raw["num_vertices"])
        out["format_version"] = int(raw["format_version"])
        out["model_hash"] = raw.get("model_hash") or None
        return out

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        model: Any = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype | None = None,
        trainable: bool = False,
    ) -> TransferRegression:
        """Load a checkpoint written by :meth:`save`.

        Args:
            path: the ``.safetensors`` file.
            model: a :class:`MorphableModel` (or its hash string) to check the checkpoint against;
                a different model raises :class:`ModelMismatchError` naming both hashes.
            device, dtype: where to put the basis (default: CPU, the saved dtype).
            trainable: ``requires_grad`` of the basis.

        Raises:
            CheckpointError: the tensors do not match the header's checksum (a corrupt file); a
                checkpoint written before checksums existed loads with a warning.
            ModelMismatchError: ``model`` is not the model the checkpoint was trained for.

        Example:
            >>> path = "outputs/train/.../transfer.safetensors"
            >>> reg = TransferRegression.load(path, model=model)  # doctest: +SKIP
        """
        meta = cls.read_metadata(path)
        if meta["format_version"] > FORMAT_VERSION:
            raise ValueError(f"{path}: format version {meta['format_version']} is newer than this library "
                             f"supports ({FORMAT_VERSION}); upgrade momoprt-torch")
        if model is not None and meta["model_hash"] is not None:
            other = model if isinstance(model, str) else model.model_hash()
            if other != meta["model_hash"]:
                name = getattr(model, "name", "given")
                raise ModelMismatchError(
                    f"{path}: checkpoint was trained for model hash {meta['model_hash']}, but the "
                    f"{name} model "
                    f"has hash {other}; retrain it for this model (python scripts/train.py "
                    "model=...) or load "
                    "the model it was trained on"
                )
        try:
            tensors = load_file(str(path))  # on the CPU, as written: the checksum is over these bytes
        except SafetensorError as err:
            raise CheckpointError(f"{path}: unreadable checkpoint ({err})") from err
        if meta.get("checksum"):
            if tensor_checksum(tensors) != meta["checksum"]:
                raise CheckpointError(f"{path}: checksum mismatch: the checkpoint's tensors are corrupt (a "
                                      "changed or truncated file); retrain it or restore a good copy")
        else:
            warnings.warn(f"{path}: checkpoint has no checksum (written by an older version), so its "
                          "integrity "
                          "cannot be verified; save it again to add one", stacklevel=2)
        out = cls(
            meta["num_vertices"], meta["bands"], meta["kind"], meta["coefficients"],
            basis=tensors["basis"], vertex_index=tensors["vertex_index"],
            model_hash=meta["model_hash"], metadata=meta["metadata"], trainable=trainable,
            dtype=dtype, device=device, mixing=tensors.get("mixing"),
        )
        if model is not None:
            if out.model_hash is None:
                warnings.warn(f"{path}: checkpoint records no model hash; cannot check it against the model",
                              stacklevel=2)
            else:
                out.check_model(model)
        return out

    def extra_repr(self) -> str:
        rank = f", rank={self.rank}" if self.compressed else ""
        return (f"num_vertices={self.num_vertices}, bands={self.bands}, kind={self.kind!r}, "
                f"coefficients={self.coefficient_names}{rank}, model_hash={self.model_hash!r}")
