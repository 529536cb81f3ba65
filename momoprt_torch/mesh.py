"""Mesh utilities: differentiable, degenerate-safe vertex normals, triangle areas, normals, edges."""

from __future__ import annotations

import torch

from .checks import ShapeError, check_shape

__all__ = ["check_faces", "face_normals", "safe_normalize", "triangle_areas", "vertex_normals"]


def check_faces(faces: torch.Tensor, num_vertices: int, name: str = "faces") -> None:
    """Check that ``faces`` is ``(F, 3)`` integer and indexes ``[0, num_vertices)``."""
    check_shape(faces, (None, 3), name)
    if faces.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"{name}: expected int64 or int32 indices, got {faces.dtype}")
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= num_vertices):
        raise ShapeError(
            f"{name}: expected indices in [0, {num_vertices}), got range [{int(faces.min())}, "
            f"{int(faces.max())}]"
        )


def safe_normalize(v: torch.Tensor, eps: float = 1e-12, fallback: torch.Tensor | None = None) -> torch.Tensor:
    """Normalise ``(..., 3)`` vectors; zero vectors map to ``fallback`` (default ``+z``) with zero
    gradient instead of NaN."""
    sq = (v * v).sum(-1, keepdim=True)
    ok = sq > eps * eps
    # Substitute before sqrt so that neither the value nor the gradient of the masked branch is NaN.
    safe_sq = torch.where(ok, sq, torch.ones_like(sq))
    unit = v / torch.sqrt(safe_sq)
    if fallback is None:
        fallback = torch.zeros_like(v)
        fallback[..., 2] = 1.0
    return torch.where(ok, unit, fallback.expand_as(v).to(v.dtype))


def _corners(vertices: torch.Tensor, faces: torch.Tensor):
    return vertices[..., faces[:, 0], :], vertices[..., faces[:, 1], :], vertices[..., faces[:, 2], :]


def face_normals(vertices: torch.Tensor, faces: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """Triangle normals ``(..., F, 3)`` (counter-clockwise winding faces outward); unnormalised ones
    have length twice the area."""
    check_shape(vertices, ("...", None, 3), "vertices")
    a, b, c = _corners(vertices, faces)
    n = torch.cross(b - a, c - a, dim=-1)
    return safe_normalize(n) if normalize else n


def triangle_areas(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Triangle areas ``(..., F)``; zero-area triangles give 0 with finite gradients."""
    n = face_normals(vertices, faces, normalize=False)
    sq = (n * n).sum(-1)
    ok = sq > 0
    return torch.where(ok, torch.sqrt(torch.where(ok, sq, torch.ones_like(sq))), torch.zeros_like(sq)) * 0.5


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals, differentiable and finite everywhere.

    Each triangle adds its unnormalised normal (length = 2 x area) to its three corners, so the sum is
    area weighted; zero-area triangles add nothing. Vertices in no triangle (or only in degenerate ones)
    get ``+z`` with zero gradient.

    Args:
        vertices: ``(V, 3)`` or ``(B, V, 3)``.
        faces: ``(F, 3)`` int64, counter-clockwise seen from outside.

    Returns:
        Unit normals with the shape and dtype of ``vertices`` (computed in float32 for half-precision
        inputs, whose squared lengths under- and overflow).

    Example:
        >>> v = torch.tensor([[0., 0, 0], [1, 0, 0], [0, 1, 0]])
        >>> vertex_normals(v, torch.tensor([[0, 1, 2]]))[0].tolist()
        [0.0, 0.0, 1.0]
    """
    check_shape(vertices, ("...", None, 3), "vertices")
    check_faces(faces, vertices.shape[-2])
    faces = faces.long()
    out_dtype = vertices.dtype
    if vertices.is_floating_point() and torch.finfo(vertices.dtype).bits < 32:
        vertices = vertices.float()  # fp16 squares of mm-scale lengths overflow (and tiny ones underflow)
    lead = vertices.shape[:-2]
    v = vertices.shape[-2]
    flat = vertices.reshape(-1, 3)  # (B*V, 3): gathers and scatters on dim 0 are much faster on CPU
    b = flat.shape[0] // v if v else 0
    offsets = (torch.arange(b, device=faces.device) * v).view(b, 1, 1)
    idx = (faces.unsqueeze(0) + offsets).reshape(-1, 3)  # (B*F, 3) flat vertex indices
    a, bb, c = (flat.index_select(0, idx[:, 0]), flat.index_select(0, idx[:, 1]),
                flat.index_select(0, idx[:, 2]))
    fn = torch.cross(bb - a, c - a, dim=-1)  # (B*F, 3), length = 2 x area
    acc = torch.zeros(b * v, 3, dtype=vertices.dtype, device=vertices.device)
    for corner in range(3):
        acc = acc.index_add(0, idx[:, corner], fn)
    acc = acc.view(b, v, 3)
    # Relative threshold: a vertex whose accumulated normal is tiny compared with the mesh scale is
    # treated as isolated.
    scale = (vertices.detach().abs().amax() ** 2).clamp_min(1e-30)
    return safe_normalize(acc, eps=float(scale.sqrt()) * 1e-12).reshape(*lead, v, 3).to(out_dtype)
