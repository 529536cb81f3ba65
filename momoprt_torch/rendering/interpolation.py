"""Differentiable barycentric interpolation of vertex attributes into images."""

from __future__ import annotations

from dataclasses import replace

import torch
import torch.nn.functional as F

from ..checks import ShapeError, check_tensor
from .rasterizer import Fragments

__all__ = ["interpolate", "interpolate_pixels", "interpolate_rows", "scatter_pixels"]

#: attribute widths up to which :func:`interpolate_pixels` backpropagates by scatter-add
NARROW_CHANNELS = 32
#: elements of the (pixels, 3, C) temporaries of one chunk of :class:`_NarrowInterpolate`'s backward
_CHUNK_ELEMENTS = 1 << 20


def interpolate_pixels(attributes: torch.Tensor, fragments: Fragments) -> torch.Tensor:
    """Interpolate vertex attributes at the covered pixels only: ``(P, C)``.

    Args:
        attributes: ``(B, V, C)`` per-batch or ``(V, C)`` shared attributes.
        fragments: from :func:`~momoprt_torch.rendering.rasterize`.

    Returns:
        ``(P, C)`` in the order of ``fragments.pixel_index``; differentiable with respect to the
        attributes and (through the barycentrics) to vertex positions and camera.
    """
    bsz = fragments.triangle_id.shape[0]
    if attributes.dim() == 2:
        flat, offs = attributes, None
    elif attributes.dim() == 3:
        if attributes.shape[0] not in (1, bsz):
            raise ShapeError(
                f"attributes: expected shape (B, V, C) with B = 1 or {bsz}, or (V, C), got "
                f"{tuple(attributes.shape)}"
            )
        if attributes.shape[0] == 1:
            flat, offs = attributes[0], None
        else:
            flat, offs = attributes.reshape(-1,
                                            attributes.shape[-1]), fragments.pixel_batch * attributes.shape[1]
    else:
        raise ShapeError(f"attributes: expected shape (B, V, C) or (V, C), got {tuple(attributes.shape)}")
    pv = fragments.pixel_vertices
    if pv.numel() and int(pv.max()) >= (attributes.shape[-2]):
        raise ShapeError(f"attributes: expected at least {int(pv.max()) + 1} vertices, got "
                         f"{attributes.shape[-2]}")
    bary = fragments.pixel_bary.to(flat.dtype)
    if pv.shape[0] == 0:
        return flat[:0]
    index = pv if offs is None else pv + offs[:, None]
    # One fused gather-and-weight kernel: ~9x faster forward (1.2x with backward) than three index_selects
    # at 30k pixels x 27 channels (the per-pixel 9x9 PRT shading); no double backward, which nothing needs.
    # Its backward is slow for narrow attributes (it sorts the indices): a scatter-add is several times
    # faster for 3 channels and still faster for the 27 of the 9x9 PRT shading; for the 81 of a transfer
    # matrix embedding_bag's own wins (measured side by side on the default fit's iteration).
    if flat.shape[-1] <= NARROW_CHANNELS and torch.is_grad_enabled() and (flat.requires_grad or
                                                                         bary.requires_grad):
        return _NarrowInterpolate.apply(flat, index, bary)
    return F.embedding_bag(index, flat, per_sample_weights=bary, mode="sum")


def interpolate_rows(rows: torch.Tensor, index: torch.Tensor, num_vertices: int,
                     fragments: Fragments) -> torch.Tensor:
    """Interpolate an attribute given on some vertices only, zero on the others: ``(P, C)``.

    The same numbers as scattering ``rows`` into a zero ``(B, V, C)`` tensor and calling
    :func:`interpolate_pixels`, without the ``V``-row tensor: the pixels read the rows through a vertex ->
    row map, uncovered vertices an appended zero row. What a transfer of one region (``T - I`` on its
    rows, 81 channels for 9x9 matrices) costs at the pixels, whatever the size of the rest of the mesh.

    Args:
        rows: ``(B, S, C)`` or ``(S, C)`` values of the vertices ``index``.
        index: ``(S,)`` distinct int64 vertex ids in ``[0, num_vertices)``.
        num_vertices: ``V``, the mesh's vertex count.
        fragments: from :func:`~momoprt_torch.rendering.rasterize` of that mesh.

    Returns:
        ``(P, C)`` in the order of ``fragments.pixel_index``; differentiable with respect to ``rows`` and
        the barycentrics.

    Example:
        >>> from momoprt_torch.rendering import face_camera, rasterize
        >>> v = torch.tensor([[[-50.0, -50, 0], [50, -50, 0], [0, 50, 0]]])
        >>> frags = rasterize(v, torch.tensor([[0, 1, 2]]), face_camera(16, distance=600.0))
        >>> x = interpolate_rows(torch.ones(1, 1), torch.tensor([2]), 3, frags)
        >>> bool(torch.allclose(x, interpolate_pixels(torch.tensor([[0.0], [0.0], [1.0]]), frags)))
        True
    """
    s = rows.shape[-2]
    if rows.dim() not in (2, 3) or index.dim() != 1 or index.numel() != s:
        raise ShapeError(f"rows: expected shape (B, S, C) or (S, C) with S = index.numel() = "
                         f"{index.numel()}, got {tuple(rows.shape)} for index {tuple(index.shape)}")
    if s and (int(index.min()) < 0 or int(index.max()) >= int(num_vertices)):
        raise ShapeError(f"index: expected vertex ids in [0, {int(num_vertices)}), got range "
                         f"[{int(index.min())}, {int(index.max())}]")
    row_of = torch.full((int(num_vertices),), s, dtype=torch.long, device=index.device)
    row_of[index] = torch.arange(s, device=index.device)
    padded = torch.cat([rows, rows.new_zeros(*rows.shape[:-2], 1, rows.shape[-1])], dim=-2)
    return interpolate_pixels(padded, replace(fragments, pixel_vertices=row_of[fragments.pixel_vertices]))


class _NarrowInterpolate(torch.autograd.Function):
    """``embedding_bag`` forward; backward by ``index_add_`` (attributes) and a batched dot (weights)."""

    @staticmethod
    def forward(ctx, flat: torch.Tensor, index: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(flat, index, bary)
        return F.embedding_bag(index, flat, per_sample_weights=bary, mode="sum")

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        flat, index, bary = ctx.saved_tensors
        want_flat, want_bary = ctx.needs_input_grad[0], ctx.needs_input_grad[2]
        grad_flat = flat.new_zeros(flat.shape) if want_flat else None
        grad_bary = bary.new_empty(bary.shape) if want_bary else None
        c = flat.shape[-1]
        # pixel chunks bound the (pixels, 3, C) temporaries, whose fresh pages cost more than the arithmetic
        # in a batch of fits (measured side by side: a batch of 8 MoMo-PRT fits' iteration ~10 % faster)
        step = max(1, _CHUNK_ELEMENTS // (3 * c))
        for s in range(0, index.shape[0], step):
            idx, g = index[s:s + step], grad[s:s + step]
            if want_flat:
                weighted = (bary[s:s + step].unsqueeze(-1) * g.unsqueeze(1)).reshape(-1, c)
                grad_flat.index_add_(0, idx.reshape(-1), weighted)
            if want_bary:
                corners = flat.index_select(0, idx.reshape(-1)).view(*idx.shape, c)
                grad_bary[s:s + step] = torch.bmm(corners, g.unsqueeze(-1)).squeeze(-1)
        return grad_flat, None, grad_bary


def scatter_pixels(values: torch.Tensor, fragments: Fragments,
                   background: float | torch.Tensor = 0.0) -> torch.Tensor:
    """Place per-covered-pixel values ``(P, C)`` into images ``(B, H, W, C)`` over a background
    (a scalar or a ``(C,)`` colour). Differentiable with respect to ``values`` (and ``background``)."""
    bsz, h, w = fragments.triangle_id.shape
    c = values.shape[-1]
    if isinstance(background, torch.Tensor):
        bg = background.to(values.dtype).to(values.device).reshape(-1)
        if bg.numel() not in (1, c):
            raise ShapeError(f"background: expected a scalar or shape ({c},), got {tuple(background.shape)}")
        img = bg.expand(c).repeat(bsz * h * w, 1)
    elif background == 0.0:
        img = values.new_zeros(bsz * h * w, c)
    else:
        img = values.new_full((bsz * h * w, c), float(background))
    return img.index_copy(0, fragments.pixel_index, values).view(bsz, h, w, c)


def interpolate(
    attributes: torch.Tensor, fragments: Fragments, background: float | torch.Tensor = 0.0
) -> torch.Tensor:
    """Barycentric interpolation of vertex attributes: ``(B, V, C)`` or ``(V, C)`` -> ``(B, H, W, C)``.

    Gradients flow to the attributes and, through the perspective-correct barycentrics, to vertex
    positions and camera parameters. Background pixels get ``background``.

    Example:
        >>> from momoprt_torch.rendering import Camera, rasterize
        >>> cam = Camera.create(100.0, width=8, height=8, translation=torch.tensor([0.0, 0.0, 5.0]))
        >>> v = torch.tensor([[-1.0, -1, 0], [1, -1, 0], [0, 1, 0]])
        >>> frags = rasterize(v, torch.tensor([[0, 1, 2]]), cam)
        >>> interpolate(torch.eye(3), frags).shape
        torch.Size([1, 8, 8, 3])
    """
    if not isinstance(fragments, Fragments):
        raise TypeError(f"fragments: expected Fragments, got {type(fragments).__name__}")
    check_tensor(attributes, ("...", None), "attributes")
    return scatter_pixels(interpolate_pixels(attributes, fragments), fragments, background)
