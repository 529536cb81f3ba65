"""Input validation that raises clear errors naming what was expected.

Every public function of the package validates its tensors with these helpers instead of ``assert``
(which disappears under ``python -O``) so that bad input fails early with a message such as
``vertices: expected shape (B, V, 3), got (2, 100)`` rather than producing a silent NaN later.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np
import torch

__all__ = [
    "ShapeError",
    "as_batch",
    "as_tensor",
    "check_finite",
    "check_keys",
    "check_number",
    "check_shape",
    "check_tensor",
    "check_unit_vectors",
    "coerce_settings",
    "name_list",
    "tensor_checksum",
    "vertex_mask_indices",
]


class ShapeError(ValueError):
    """A tensor has the wrong number of dimensions or the wrong size along one of them."""


def _format(spec: Sequence[int | str | None]) -> str:
    if len(spec) == 1:
        return f"({'*' if spec[0] is None else spec[0]},)"
    return "(" + ", ".join("*" if s is None else str(s) for s in spec) + ")"


def check_shape(
    x: torch.Tensor, spec: Sequence[int | str | None], name: str, sizes: dict[str, int] | None = None
) -> dict[str, int]:
    """Check ``x`` against a symbolic shape such as ``("B", "V", 3)``.

    Args:
        x: the tensor to check.
        spec: one entry per dimension: an int (that exact size), a string (a named size that must agree
            everywhere it is used, within this call and in ``sizes``) or ``None`` (any size). A leading
            ``"..."`` allows any number of leading dimensions.
        name: the argument name used in the error message.
        sizes: named sizes already bound by earlier checks; updated in place and returned.

    Returns:
        The dictionary of bound named sizes.

    Raises:
        TypeError: ``x`` is not a tensor.
        ShapeError: a dimension does not match.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor of shape {_format(spec)}, got {type(x).__name__}")
    sizes = {} if sizes is None else sizes
    full = list(spec)
    shape = tuple(x.shape)
    if full and full[0] == "...":
        tail = full[1:]
        if len(shape) < len(tail):
            raise ShapeError(f"{name}: expected shape {_format(full)}, got {shape}")
        dims = shape[len(shape) - len(tail):]
    else:
        tail = full
        if len(shape) != len(tail):
            raise ShapeError(f"{name}: expected shape {_format(full)}, got {shape}")
        dims = shape
    for want, got in zip(tail, dims):
        if want is None:
            continue
        if isinstance(want, int):
            if got != want:
                raise ShapeError(f"{name}: expected shape {_format(full)}, got {shape}")
        else:
            bound = sizes.setdefault(want, got)
            if bound != got:
                raise ShapeError(
                    f"{name}: expected shape {_format(full)} with {want}={bound}, got {shape}"
                )
    return sizes


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or infinity (checked without tracking gradients; meta
    tensors have no values and pass)."""
    if not x.is_floating_point() or x.is_meta:
        return
    # A few values (theta, a light): plain Python, no tensor temporaries; measured, tiny torch ops just
    # before a forward pass's large GEMM slowed it by ~10 % (allocator / cache effects).
    if x.numel() <= 64 and all(map(math.isfinite, x.detach().reshape(-1).tolist())):
        return
    with torch.no_grad():
        # The sum is non-finite whenever an entry is, and ~30x cheaper than isfinite(x).all() on CPU; the
        # exact count runs only then (a finite sum that overflowed passes there).
        if x.numel() <= 64 or not bool(torch.isfinite(x.sum())):
            bad = int((~torch.isfinite(x)).sum())
            if bad:
                raise ValueError(f"{name}: expected finite values, found {bad} NaN/inf entries")


def check_tensor(
    x: torch.Tensor,
    spec: Sequence[int | str | None],
    name: str,
    sizes: dict[str, int] | None = None,
    finite: bool = True,
    floating: bool = True,
) -> dict[str, int]:
    """Shape check plus (optionally) floating dtype and finiteness checks. Returns the bound sizes."""
    sizes = check_shape(x, spec, name, sizes)
    if floating and not x.is_floating_point():
        raise TypeError(f"{name}: expected a floating point tensor, got dtype {x.dtype}")
    if finite:
        check_finite(x, name)
    return sizes


def as_batch(x: torch.Tensor, ndim: int) -> tuple[torch.Tensor, bool]:
    """Add a leading batch dimension if ``x`` has ``ndim - 1`` dims. Returns ``(x, was_unbatched)``."""
    if x.dim() == ndim - 1:
        return x.unsqueeze(0), True
    return x, False


def name_list(value, what: str, allow_none: bool = True) -> list[str] | None:
    """A list of names from a config value: ``"face"`` -> ``["face"]`` (not ``["f", "a", "c", "e"]``),
    a list (or ``ListConfig``) -> a list of ``str``, ``None``/``"all"`` -> ``None`` (everything).

    Raises:
        ValueError: an empty list (say ``null`` for everything), or ``None`` when ``allow_none`` is false.
        TypeError: a value that is neither a string nor a sequence of strings.
    """
    if value is None or (isinstance(value, str) and value.strip().lower() in ("all", "null", "none")):
        if not allow_none:
            raise ValueError(f"{what}: expected one or more names, got {value!r}")
        return None
    if isinstance(value, str):
        return [value.strip()]
    try:
        names = [str(v) for v in value]
    except TypeError:
        raise TypeError(f"{what}: expected a name or a list of names, got {type(value).__name__}") from None
    if not names:
        raise ValueError(f"{what}: expected one or more names, got an empty list (use null for all)")
    return names


def as_tensor(x: Any, name: str, dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
    """``x`` as a tensor: tensors pass (cast to ``dtype``/``device`` when given), lists, tuples, numbers
    and numpy arrays are converted; anything else raises ``TypeError`` naming ``name``."""
    if isinstance(x, torch.Tensor):
        return x if dtype is None and device is None else x.to(device=device, dtype=dtype)
    if isinstance(x, (list, tuple, int, float, np.ndarray, np.number)) and not isinstance(x, bool):
        try:
            return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype or torch.get_default_dtype(),
                                   device=device)
        except (TypeError, ValueError) as err:
            raise TypeError(f"{name}: expected numbers (a tensor, list or numpy array), got {x!r}") from err
    raise TypeError(f"{name}: expected a torch.Tensor (or a list / numpy array of numbers), got "
                    f"{type(x).__name__}")


def check_number(
    value: Any,
    name: str,
    *,
    minimum: float | None = None,
    strict: bool = False,
    maximum: float | None = None,
    integer: bool = False,
    allow_none: bool = False,
) -> float | int | None:
    """A finite real number (an ``int`` with ``integer``) ``>= minimum`` (``> minimum`` with ``strict``) and
    ``<= maximum``; returns it as ``float`` / ``int``. Raises ``TypeError`` / ``ValueError`` naming
    ``name``."""
    if value is None and allow_none:
        return None
    what = "an int" if integer else "a number"
    bounds = []
    if minimum is not None:
        bounds.append(f"{'>' if strict else '>='} {minimum:g}")
    if maximum is not None:
        bounds.append(f"<= {maximum:g}")
    want = f"{what}{' ' + ' and '.join(bounds) if bounds else ''}{' or None' if allow_none else ''}"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name}: expected {want}, got {value!r}")
    if integer and not float(value).is_integer():
        raise TypeError(f"{name}: expected {want}, got {value!r}")
    v = int(value) if integer else float(value)
    if not math.isfinite(v) or (minimum is not None and (v <= minimum if strict else v < minimum)) or (
            maximum is not None and v > maximum):
        raise ValueError(f"{name}: expected {want}, got {value!r}")
    return v


def check_keys(options: Mapping[str, Any], allowed: Iterable[str], name: str) -> None:
    """Raise ``ValueError`` naming the unknown keys of ``options`` (a misspelt option must not be
    silently ignored)."""
    allowed = set(allowed)
    unknown = sorted(str(k) for k in options if k not in allowed)
    if unknown:
        raise ValueError(f"{name}: unknown option(s) {unknown}; expected keys from {sorted(allowed)}")


_Settings = TypeVar("_Settings")


def coerce_settings(cls: type[_Settings], value: Any, name: str) -> _Settings:
    """A settings dataclass from ``None`` (its defaults), an instance (a copy) or a mapping of its fields
    (a config node as a dict; a ``_target_`` key is ignored); an unknown key fails, naming it.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Timing:
        ...     repeats: int = 3
        >>> coerce_settings(Timing, {"repeats": 5}, "timing"), coerce_settings(Timing, None, "timing")
        (Timing(repeats=5), Timing(repeats=3))
        >>> coerce_settings(Timing, {"repeat": 5}, "timing")
        Traceback (most recent call last):
        ...
        ValueError: timing: unknown option(s) ['repeat']; expected keys from ['repeats']
    """
    if value is None:
        return cls()
    if isinstance(value, cls):
        return copy.deepcopy(value)
    if not isinstance(value, Mapping):
        raise TypeError(f"{name}: expected a {cls.__name__} or a mapping of its options, got "
                        f"{type(value).__name__}")
    opts = {k: v for k, v in dict(value).items() if k != "_target_"}
    check_keys(opts, {f.name for f in dataclasses.fields(cls)}, name)
    return cls(**copy.deepcopy(opts))


def check_unit_vectors(x: torch.Tensor, name: str, tol: float = 1e-2) -> None:
    """Raise ``ValueError`` unless every ``(..., 3)`` row of ``x`` is finite with unit length (squared length
    within ``tol`` of 1). Zero or NaN normals would otherwise shade as a constant or as NaN. Meta tensors
    pass."""
    if x.is_meta or x.numel() == 0:
        return
    with torch.no_grad():
        sq = (x * x) @ x.new_ones(x.shape[-1])  # ~5x faster than .sum(-1) over a last dim of 3
        lo, hi = torch.aminmax(sq)
        if not (float(lo) >= 1 - tol and float(hi) <= 1 + tol):  # NaN compares False
            bad = ~((sq - 1).abs() <= tol)
            first = tuple(int(i) for i in torch.nonzero(bad)[0])
            nonfinite = int((~torch.isfinite(sq) & bad).sum())
            raise ValueError(
                f"{name}: expected unit vectors, found {int(bad.sum())} that are not ({nonfinite} NaN/inf, "
                f"{int((sq[bad & torch.isfinite(sq)] < 0.5).sum())} (near) zero; first at index {first}); "
                "compute them with momoprt_torch.mesh.vertex_normals or normalise them"
            )


def tensor_checksum(tensors: Mapping[str, torch.Tensor]) -> str:
    """sha256 (hex) over the names, dtypes, shapes and bytes of ``tensors`` (in name order): the integrity
    check of training-set shards and transfer checkpoints."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())  # the raw bytes, for any dtype
    return h.hexdigest()


def vertex_mask_indices(vertex_mask, num_vertices: int) -> torch.Tensor:
    """Sorted-as-given int64 vertex indices from ``vertex_mask``: ``None`` (all vertices), a bool mask
    ``(V,)`` or unique 1-D int indices in ``[0, V)``.

    Example:
        >>> vertex_mask_indices(torch.tensor([True, False, True]), 3)
        tensor([0, 2])
    """
    if vertex_mask is None:
        return torch.arange(num_vertices, dtype=torch.int64)
    m = torch.as_tensor(vertex_mask)
    if m.dtype == torch.bool:
        check_shape(m, (num_vertices,), "vertex_mask")
        return torch.nonzero(m.cpu()).squeeze(1)
    if m.is_floating_point() or m.dim() != 1:
        raise ShapeError(f"vertex_mask: expected a bool mask ({num_vertices},) or 1-D int indices, got "
                         f"{m.dtype} {tuple(m.shape)}")
    m = m.cpu().long()
    if m.numel() and (int(m.min()) < 0 or int(m.max()) >= num_vertices):
        raise ShapeError(f"vertex_mask: expected indices in [0, {num_vertices}), got [{int(m.min())}, "
                         f"{int(m.max())}]")
    if torch.unique(m).numel() != m.numel():
        raise ValueError("vertex_mask: indices must be unique")
    return m
