"""A smooth albedo basis for models that have none (ICT-FaceKit): low-order polynomials over the face.

ICT-FaceKit's light model has a constant skin albedo. A real face (or a benchmark target) varies smoothly in
colour; a fit with a constant albedo must then explain that variation by shading, i.e. by bending the shape.
:func:`with_smooth_albedo` adds colour components that span the polynomials of degree ``1..degree`` in the
normalised mean-shape coordinates of a region, per RGB channel, orthonormalised over the region's vertices and
scaled so that a coefficient of 1 changes the albedo by ``std`` (relative RMS over the region). They vary
slowly over the face, so they can absorb a smooth albedo but not the sharp edges of cast shadows. The
constant is left out: the closed-form light absorbs a global colour scale exactly.

Example:
    >>> from momoprt_torch import load_model
    >>> base = load_model("synthetic", resolution=24, num_color=4)
    >>> model = with_smooth_albedo(base, degree=2, std=0.1)
    >>> model.num_color                     # the 4 of the model, then 9 polynomials of degree 1-2 per channel
    31
    >>> model.model_hash() == base.model_hash()
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .model import MorphableModel

__all__ = ["polynomial_basis", "with_smooth_albedo"]


def polynomial_basis(points: torch.Tensor, degree: int) -> torch.Tensor:
    """``(N, M)`` monomials ``x^a y^b z^c`` with ``1 <= a + b + c <= degree`` of ``(N, 3)`` points."""
    if degree < 1:
        raise ValueError(f"degree: expected >= 1, got {degree}")
    cols = []
    for total in range(1, degree + 1):
        for a in range(total, -1, -1):
            for b in range(total - a, -1, -1):
                c = total - a - b
                cols.append(points[:, 0] ** a * points[:, 1] ** b * points[:, 2] ** c)
    return torch.stack(cols, -1)


def with_smooth_albedo(model: MorphableModel, degree: int = 2, std: float = 0.1,
                       regions: Sequence[str] | None = ("face",)) -> MorphableModel:
    """A copy of ``model`` whose colour components are a smooth polynomial albedo basis (any existing ones
    are kept first).

    Args:
        model: the model (geometry unchanged, so its hash and checkpoints still match).
        degree: polynomial degree (``1``: linear gradients, 3 per channel; ``2``: 9 per channel).
        std: relative albedo change (RMS over the region) of a unit coefficient.
        regions: where the basis lives (zero elsewhere); ``None``: every vertex.

    Returns:
        A new :class:`MorphableModel` with ``num_color`` increased by ``3 x`` the number of polynomials.
    """
    if not std > 0:
        raise ValueError(f"std: expected > 0, got {std}")
    dt = model.dtype
    mask = model.region_mask(list(regions)).cpu() if regions else torch.ones(model.num_vertices,
                                                                             dtype=torch.bool)
    if not bool(mask.any()):
        raise ValueError(f"regions {regions}: select no vertex")
    p = model.mean.detach().cpu().double()
    lo, hi = p[mask].amin(0), p[mask].amax(0)
    x = (p - (lo + hi) / 2) / ((hi - lo) / 2).clamp_min(1e-9)
    poly = polynomial_basis(x, int(degree))
    poly = poly - poly[mask].mean(0)  # orthogonal to the constant, which the light absorbs
    q, r = torch.linalg.qr(poly[mask])
    keep = r.diagonal().abs() > 1e-8 * r.diagonal().abs().max()
    basis = torch.zeros(model.num_vertices, int(keep.sum()), dtype=torch.float64)
    basis[mask] = q[:, keep] * mask.sum().double().sqrt()  # unit RMS over the region
    basis[~mask] = 0.0
    mean_albedo = model.albedo_mean.detach().cpu().double()
    k = basis.shape[1]
    extra = torch.zeros(model.num_vertices, 3, 3 * k, dtype=torch.float64)
    for ch in range(3):
        extra[:, ch, ch * k:(ch + 1) * k] = basis * mean_albedo[:, ch:ch + 1] * float(std)
    albedo_basis = torch.cat([model.albedo_basis.detach().cpu().double(), extra], -1)
    meta = {**model.metadata, "smooth_albedo": {"degree": int(degree), "std": float(std),
                                                "regions": list(regions) if regions else None,
                                                "per_channel": k}}
    return MorphableModel(
        mean=model.mean.detach().cpu(), shape_basis=model.shape_basis.detach().cpu(),
        expression_basis=model.expression_basis.detach().cpu(), faces=model.faces.cpu(),
        albedo_mean=model.albedo_mean.detach().cpu(), albedo_basis=albedo_basis.to(dt),
        landmarks=model.landmarks.cpu(), regions={n: model.region(n).cpu() for n in model.region_names},
        name=model.name, expression_names=model.expression_names, expression_range=model.expression_range,
        metadata=meta,
    ).to(device=model.device, dtype=dt)
