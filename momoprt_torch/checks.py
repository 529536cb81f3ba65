"""Input validation that raises clear errors naming what was expected.

Every public function of the package validates its tensors with these helpers instead of ``assert``
(which disappears under ``python -O``) so that bad input fails early with a message such as
``vertices: expected shape (B, V, 3), got (2, 100)`` rather than producing a silent NaN later.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["ShapeError", "as_batch", "check_finite", "check_shape", "check_tensor", "name_list"]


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
    """Raise ``ValueError`` if ``x`` holds NaN or infinity (checked without tracking gradients)."""
    with torch.no_grad():
        if x.is_floating_point() and not bool(torch.isfinite(x).all()):
            bad = int((~torch.isfinite(x)).sum())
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
