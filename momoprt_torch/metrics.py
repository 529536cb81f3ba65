"""Error metrics every experiment reports: one definition each.

* :func:`masked_rms`: RMS image difference over masked pixels (renders against references or targets);
* :func:`relative_rms`: RMS of a whole tensor relative to the reference's RMS (transfer, irradiance).
"""

from __future__ import annotations

import torch

from .checks import check_shape

__all__ = ["masked_rms", "relative_rms"]


def masked_rms(image: torch.Tensor, reference: torch.Tensor, mask: torch.Tensor, white: float = 1.0) -> float:
    """RMS over the masked pixels and channels of ``image - reference`` ``(H, W, C)``, relative to ``white``:
    the image error every experiment reports (NaN when the mask is empty). Accumulates in float64.

    Args:
        image, reference: ``(H, W, C)``.
        mask: ``(H, W)``, boolean or weights (non-zero pixels count).
        white: the value errors are relative to.

    Example:
        >>> a = torch.zeros(2, 2, 3); b = torch.full((2, 2, 3), 0.1)
        >>> round(masked_rms(a, b, torch.ones(2, 2, dtype=torch.bool)), 6)
        0.1
    """
    sizes = check_shape(image, ("H", "W", "C"), "image")
    check_shape(reference, ("H", "W", "C"), "reference", sizes)
    check_shape(mask, ("H", "W"), "mask", sizes)
    mask = mask.bool()
    if not bool(mask.any()):
        return float("nan")
    d = image.double()[mask] - reference.double()[mask]
    return float(d.square().mean().sqrt()) / white


def relative_rms(estimate: torch.Tensor, reference: torch.Tensor) -> float:
    """``sqrt(mean((a - b)^2)) / sqrt(mean(b^2))`` over all entries, in float64: the error of a transfer or
    irradiance estimate against a reference (bakes, ray counts).

    Example:
        >>> round(relative_rms(torch.tensor([1.1, 2.2]), torch.tensor([1.0, 2.0])), 6)
        0.1
    """
    a, b = estimate.double(), reference.double()
    return float(torch.sqrt(((a - b) ** 2).mean()) / torch.sqrt((b**2).mean()).clamp_min(1e-300))
