"""The linear morphable model as an ``nn.Module``: model data in buffers, pure math in functions."""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Iterable, Sequence

import numpy as np
import torch
from torch import nn

from ..checks import ShapeError, as_tensor, check_number, check_shape, check_tensor, name_list
from ..mesh import check_faces, vertex_normals

__all__ = ["NUM_LANDMARKS", "MorphableModel", "linear_combination"]

NUM_LANDMARKS = 68


def linear_combination(mean: torch.Tensor, basis: torch.Tensor, coeffs: torch.Tensor | None) -> torch.Tensor:
    """``mean + basis @ coeffs`` for a ``(V, 3)`` mean and ``(V, 3, K)`` basis.

    Args:
        mean: ``(V, 3)``.
        basis: ``(V, 3, K)`` (already scaled by the standard deviations).
        coeffs: ``(B, K')`` with ``K' <= K`` (missing trailing coefficients are zero), or ``None``.

    Returns:
        ``(B, V, 3)`` (``B = 1`` when ``coeffs`` is ``None``).
    """
    v, _, k = basis.shape
    if coeffs is None:
        return mean.unsqueeze(0)
    kk = coeffs.shape[-1]
    if kk == 0:
        return mean.unsqueeze(0).expand(coeffs.shape[0], v, 3)
    flat = basis.reshape(v * 3, k)[:, :kk]
    # addmm on the flat basis reads it once: this is the memory-bound core of every forward pass.
    out = torch.addmm(mean.reshape(1, v * 3), coeffs.to(basis.dtype), flat.transpose(0, 1))
    return out.reshape(coeffs.shape[0], v, 3)


def _draw_normal(batch: int, n: int, total: int, sigma: float, dtype: torch.dtype, generator) -> torch.Tensor:
    """``(batch, total)``: the first ``n`` columns N(0, sigma^2) (drawn in float64), the rest zero."""
    out = torch.zeros(batch, total, dtype=dtype)
    if n:
        out[:, :n] = torch.randn(batch, n, generator=generator, dtype=torch.float64).to(dtype) * sigma
    return out


class MorphableModel(nn.Module):
    """A linear 3D morphable face model (shape, expression and albedo PCA).

    Coordinates are millimetres, ``y`` up, the face looking along ``+z``. Bases are scaled by their
    standard deviations, so coefficients are ~N(0, 1) (for blendshape expression models, such as
    ICT-FaceKit's, coefficients are blendshape weights in [0, 1]; see ``expression_range``).

    Buffers (all in ``state_dict``):
        mean ``(V, 3)``, shape_basis ``(V, 3, Ks)``, expression_basis ``(V, 3, Ke)``,
        albedo_mean ``(V, 3)`` and albedo_basis ``(V, 3, Kc)`` in linear RGB, faces ``(F, 3)`` int64
        (counter-clockwise from outside), landmarks ``(68,)`` int64 vertex indices (-1 where missing),
        region_masks ``(R, V)`` bool, one row per name in ``region_names``; texture coordinates
        uv ``(T, 2)`` and face_uv ``(F, 3)`` int64 indices into them (``T = 0`` and ``(0, 3)`` when the
        model has none).

    Example:
        >>> from momoprt_torch import load_model
        >>> model = load_model("synthetic")
        >>> coeffs = model.sample(torch.Generator().manual_seed(0), batch=2)
        >>> model(coeffs["shape"], coeffs["expression"]).shape[0]
        2
    """

    def __init__(
        self,
        mean: torch.Tensor,
        shape_basis: torch.Tensor,
        expression_basis: torch.Tensor,
        faces: torch.Tensor,
        albedo_mean: torch.Tensor | None = None,
        albedo_basis: torch.Tensor | None = None,
        landmarks: torch.Tensor | None = None,
        regions: dict[str, torch.Tensor] | None = None,
        name: str = "model",
        expression_names: Sequence[str] | None = None,
        expression_range: tuple[float, float] | None = None,
        metadata: dict | None = None,
        uv: torch.Tensor | None = None,
        face_uv: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        sizes = check_tensor(mean, ("V", 3), "mean")
        check_tensor(shape_basis, ("V", 3, None), "shape_basis", sizes)
        check_tensor(expression_basis, ("V", 3, None), "expression_basis", sizes)
        nv = sizes["V"]
        check_faces(faces, nv)
        dtype = mean.dtype
        if albedo_mean is None:
            albedo_mean = torch.full((nv, 3), 0.5, dtype=dtype)
        check_tensor(albedo_mean, ("V", 3), "albedo_mean", sizes)
        if albedo_basis is None:
            albedo_basis = torch.zeros(nv, 3, 0, dtype=dtype)
        check_tensor(albedo_basis, ("V", 3, None), "albedo_basis", sizes)
        if landmarks is None:
            landmarks = torch.full((NUM_LANDMARKS,), -1, dtype=torch.int64)
        landmarks = torch.as_tensor(landmarks, dtype=torch.int64)
        check_shape(landmarks, (NUM_LANDMARKS,), "landmarks")
        if int(landmarks.max()) >= nv or int(landmarks.min()) < -1:
            raise ShapeError(f"landmarks: expected vertex indices in [0, {nv}) or -1 for missing")
        if uv is None or face_uv is None:
            uv, face_uv = torch.zeros(0, 2, dtype=dtype), torch.zeros(0, 3, dtype=torch.int64)
        else:
            check_tensor(uv, ("T", 2), "uv")
            face_uv = torch.as_tensor(face_uv, dtype=torch.int64)
            check_shape(face_uv, (faces.shape[0], 3), "face_uv")
            if face_uv.numel() and (int(face_uv.max()) >= uv.shape[0] or int(face_uv.min()) < -1):
                raise ShapeError(f"face_uv: expected indices into uv ({uv.shape[0]} rows) or -1 for none")
        regions = dict(regions or {})
        masks = []
        for rname, sel in regions.items():
            sel = torch.as_tensor(sel)
            if sel.dtype == torch.bool:
                check_shape(sel, (nv,), f"regions[{rname!r}]")
                masks.append(sel)
            else:
                m = torch.zeros(nv, dtype=torch.bool)
                m[sel.long()] = True
                masks.append(m)
        self.region_names: list[str] = list(regions)
        self.name = name
        self.expression_names = list(expression_names) if expression_names is not None else [
            f"expression{i}" for i in range(expression_basis.shape[-1])
        ]
        self.expression_range = expression_range
        self.metadata = dict(metadata or {})
        self.register_buffer("mean", mean.contiguous())
        self.register_buffer("shape_basis", shape_basis.to(dtype).contiguous())
        self.register_buffer("expression_basis", expression_basis.to(dtype).contiguous())
        self.register_buffer("albedo_mean", albedo_mean.to(dtype).contiguous())
        self.register_buffer("albedo_basis", albedo_basis.to(dtype).contiguous())
        self.register_buffer("faces", faces.long().contiguous())
        self.register_buffer("landmarks", landmarks.contiguous())
        self.register_buffer("uv", uv.to(dtype).contiguous())
        self.register_buffer("face_uv", face_uv.contiguous())
        self.register_buffer(
            "region_masks", torch.stack(masks) if masks else torch.zeros(0, nv, dtype=torch.bool)
        )

    # ------------------------------------------------------------------ sizes
    @property
    def num_vertices(self) -> int:
        return self.mean.shape[0]

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]

    @property
    def num_shape(self) -> int:
        return self.shape_basis.shape[-1]

    @property
    def num_expression(self) -> int:
        return self.expression_basis.shape[-1]

    @property
    def num_color(self) -> int:
        return self.albedo_basis.shape[-1]

    @property
    def landmark_mask(self) -> torch.Tensor:
        """``(68,)`` bool: which iBUG landmarks this model has."""
        return self.landmarks >= 0

    @property
    def dtype(self) -> torch.dtype:
        return self.mean.dtype

    @property
    def device(self) -> torch.device:
        return self.mean.device

    # ------------------------------------------------------------------ evaluation
    def _coeffs(self, c: torch.Tensor | None, k: int, what: str, batch: int | None) -> torch.Tensor | None:
        if c is None:
            return None
        c = as_tensor(c, what, None if isinstance(c, torch.Tensor) else self.dtype, self.device)
        if c.dim() == 1:
            c = c.unsqueeze(0)
        check_tensor(c, ("B", None), what)
        if c.shape[-1] > k:
            raise ShapeError(f"{what}: expected at most {k} coefficients (B, <= {k}), got {tuple(c.shape)}")
        if batch is not None and c.shape[0] != batch:
            raise ShapeError(f"{what}: expected batch size {batch} to match the other coefficients, got "
                             f"{c.shape[0]}")
        return c

    def forward(self, shape: torch.Tensor | None = None,
                expression: torch.Tensor | None = None) -> torch.Tensor:
        """Vertices for shape and expression coefficients.

        Args:
            shape: ``(B, Ks')`` with ``Ks' <= num_shape``; missing trailing coefficients are zero.
                ``(Ks',)`` is taken as a batch of one. ``None`` means the mean. Lists and numpy arrays
                are converted to the model's dtype.
            expression: ``(B, Ke')`` likewise.

        Returns:
            ``(B, V, 3)`` vertices in millimetres.
        """
        return self._vertices(self.mean, self.shape_basis, self.expression_basis, shape, expression)

    def vertices_at(self, index: torch.Tensor, shape: torch.Tensor | None = None,
                    expression: torch.Tensor | None = None) -> torch.Tensor:
        """The vertices ``index`` ``(N,)`` only, ``(B, N, 3)``: the same rows as :meth:`forward` at a fraction
        of its cost (a landmark fit needs 68 of the model's vertices, not all of them).

        Example:
            >>> from momoprt_torch import load_model
            >>> m = load_model("synthetic", resolution=16)
            >>> s = torch.randn(2, m.num_shape, dtype=m.dtype)
            >>> idx = m.landmarks.clamp_min(0)
            >>> bool(torch.allclose(m.vertices_at(idx, s), m(s)[:, idx]))
            True
        """
        idx = torch.as_tensor(index, dtype=torch.long, device=self.device).reshape(-1)
        return self._vertices(self.mean[idx], self.shape_basis[idx], self.expression_basis[idx], shape,
                              expression)

    def _vertices(self, mean: torch.Tensor, shape_basis: torch.Tensor, expression_basis: torch.Tensor,
                  shape: torch.Tensor | None, expression: torch.Tensor | None) -> torch.Tensor:
        """:meth:`forward` on the rows ``mean (N, 3)`` and bases ``(N, 3, K)`` of some (or all) vertices."""
        s = self._coeffs(shape, self.num_shape, "shape", None)
        e = self._coeffs(expression, self.num_expression, "expression", None if s is None else s.shape[0])
        verts = linear_combination(mean, shape_basis, s)
        if e is not None:
            flat = expression_basis.reshape(mean.shape[0] * 3, -1)[:, : e.shape[-1]]
            verts = verts + (e.to(self.dtype) @ flat.transpose(0, 1)).reshape(e.shape[0], -1, 3)
        return verts

    def albedo(self, color: torch.Tensor | None = None, clamp: bool = False) -> torch.Tensor:
        """Per-vertex albedo in linear RGB, ``(B, V, 3)``, from colour coefficients ``(B, Kc')``.

        ``clamp=True`` clips to [0, 1] (a physical reflectance); off by default so fitting keeps gradients.
        """
        c = self._coeffs(color, self.num_color, "color", None)
        a = linear_combination(self.albedo_mean, self.albedo_basis, c)
        return a.clamp(0.0, 1.0) if clamp else a

    def vertex_normals(self, vertices: torch.Tensor) -> torch.Tensor:
        """Area-weighted unit normals ``(B, V, 3)`` of vertices ``(B, V, 3)`` on this model's faces."""
        return vertex_normals(vertices, self.faces)

    def sample(
        self,
        generator: torch.Generator | None = None,
        batch: int = 1,
        sigma: float = 1.0,
        num_shape: int | None = None,
        num_expression: int | None = None,
        num_color: int | None = None,
    ) -> dict[str, torch.Tensor]:
        """Random coefficients ``{"shape": (B, Ks), "expression": (B, Ke), "color": (B, Kc)}``.

        PCA parts are N(0, sigma^2). Blendshape expressions (``expression_range`` set) are drawn as
        ``|N(0, (sigma / 2)^2)|`` clipped to the range, so ``sigma = 1`` gives moderate expressions.
        ``num_*`` limit how many leading coefficients are non-zero.
        """
        batch = check_number(batch, "batch", minimum=1, integer=True)
        sigma = check_number(sigma, "sigma", minimum=0)
        ks = self.num_shape if num_shape is None else num_shape
        ke = self.num_expression if num_expression is None else num_expression
        kc = self.num_color if num_color is None else num_color
        dt, dev = self.dtype, self.device
        expr = _draw_normal(batch, ke, self.num_expression, sigma, dt, generator)
        if self.expression_range is not None:
            lo, hi = self.expression_range
            expr = (expr.abs() * 0.5).clamp(lo, hi)
        return {
            "shape": _draw_normal(batch, ks, self.num_shape, sigma, dt, generator).to(dev),
            "expression": expr.to(dev),
            "color": _draw_normal(batch, kc, self.num_color, sigma, dt, generator).to(dev),
        }

    # ------------------------------------------------------------------ regions and subsets
    def region(self, name: str) -> torch.Tensor:
        """Bool vertex mask ``(V,)`` of a named region."""
        if name not in self.region_names:
            raise KeyError(f"region {name!r} not in this model; expected one of {self.region_names}")
        return self.region_masks[self.region_names.index(name)]

    def region_mask(self, regions: str | Iterable[str]) -> torch.Tensor:
        """Union of named regions as a bool vertex mask ``(V,)`` (a single name is one region)."""
        names = name_list(regions, "regions", allow_none=False)
        mask = torch.zeros(self.num_vertices, dtype=torch.bool, device=self.device)
        for r in names:
            mask |= self.region(r)
        return mask

    def region_indices(self, regions: str | Iterable[str] | None) -> torch.Tensor:
        """Sorted indices ``(M,)`` int64 of the vertices in the named regions; ``None``/``"all"``: every
        vertex.

        Example:
            >>> from momoprt_torch import load_model
            >>> model = load_model("ict")
            >>> model.region_indices("face").shape, model.region_indices(None).shape
            (torch.Size([9409]), torch.Size([15156]))
        """
        names = name_list(regions, "regions")
        if names is None:
            return torch.arange(self.num_vertices, device=self.device)
        return torch.nonzero(self.region_mask(names)).squeeze(1)

    def subset(
        self,
        regions: Iterable[str] | None = None,
        vertices: torch.Tensor | None = None,
        warn_missing_landmarks: bool = True,
    ) -> MorphableModel:
        """A model restricted to chosen regions and/or vertices, so a scene models only what it needs.

        Faces are kept when all three corners are kept, and re-indexed; vertices left in no kept face
        are dropped too. Landmarks on dropped vertices become -1 and are reported in a warning.

        Args:
            regions: names of regions to keep (union).
            vertices: a bool mask ``(V,)`` or indices of vertices to keep (intersected with ``regions``).

        Returns:
            A new :class:`MorphableModel`; ``metadata["source_vertices"]`` holds the kept source indices.
        """
        keep = torch.ones(self.num_vertices, dtype=torch.bool, device=self.device)
        if regions is not None:
            keep &= self.region_mask(list(regions))
        if vertices is not None:
            vertices = torch.as_tensor(vertices, device=self.device)
            if vertices.dtype == torch.bool:
                check_shape(vertices, (self.num_vertices,), "vertices")
                keep &= vertices
            else:
                vertices = vertices.long().reshape(-1)
                if vertices.numel() and (int(vertices.min()) < 0 or int(vertices.max()) >= self.num_vertices):
                    raise ShapeError(f"vertices: expected indices in [0, {self.num_vertices}), got range "
                                     f"[{int(vertices.min())}, {int(vertices.max())}]")
                m = torch.zeros_like(keep)
                m[vertices] = True
                keep &= m
        face_keep = keep[self.faces].all(dim=1)
        faces = self.faces[face_keep]
        used = torch.zeros_like(keep)
        used[faces.reshape(-1)] = True
        keep &= used
        if not bool(keep.any()):
            raise ValueError("subset: the selection keeps no complete triangle")
        index = torch.full((self.num_vertices,), -1, dtype=torch.int64, device=self.device)
        kept = torch.nonzero(keep).squeeze(1)
        index[kept] = torch.arange(kept.numel(), device=self.device)
        lms = torch.where(self.landmarks >= 0, index[self.landmarks.clamp_min(0)], self.landmarks)
        lost = ((self.landmarks >= 0) & (lms < 0)).nonzero().squeeze(1).tolist()
        if lost and warn_missing_landmarks:
            warnings.warn(f"subset: landmarks {lost} lie on dropped vertices and are now missing (-1)",
                          stacklevel=2)
        meta = dict(self.metadata)
        src = self.metadata.get("source_vertices")
        meta["source_vertices"] = (torch.as_tensor(src)[kept.cpu()] if src is not None
                                   else kept.cpu()).tolist()
        return MorphableModel(
            mean=self.mean[kept],
            shape_basis=self.shape_basis[kept],
            expression_basis=self.expression_basis[kept],
            faces=index[faces],
            albedo_mean=self.albedo_mean[kept],
            albedo_basis=self.albedo_basis[kept],
            landmarks=lms,
            regions={n: self.region_masks[i][kept] for i, n in enumerate(self.region_names)},
            name=self.name,
            expression_names=self.expression_names,
            expression_range=self.expression_range,
            metadata=meta,
            uv=self.uv if self.uv.shape[0] else None,
            face_uv=self.face_uv[face_keep] if self.uv.shape[0] else None,
        ).to(self.device)

    # ------------------------------------------------------------------ identity
    def model_hash(self) -> str:
        """A short content hash of the geometry (mean, bases, faces): checkpoints and baked shards
        record it and refuse to be used with another model."""
        h = hashlib.sha256()
        for t in (self.mean, self.shape_basis, self.expression_basis, self.faces):
            arr = t.detach().cpu()
            arr = arr.to(torch.float32) if arr.is_floating_point() else arr
            h.update(str(tuple(arr.shape)).encode())
            # Round so that float32/float64 copies of the same model hash alike.
            a = arr.numpy()
            if a.dtype.kind == "f":
                a = np.round(a.astype(np.float64), 3).astype(np.float32)
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]

    def summary(self) -> dict:
        """Sizes and names, for logs and reports."""
        ext = (self.mean.amax(0) - self.mean.amin(0)).tolist()
        return {
            "name": self.name,
            "hash": self.model_hash(),
            "vertices": self.num_vertices,
            "faces": self.num_faces,
            "shape_components": self.num_shape,
            "expression_components": self.num_expression,
            "color_components": self.num_color,
            "landmarks": int(self.landmark_mask.sum()),
            "regions": list(self.region_names),
            "extent_mm": [round(e, 2) for e in ext],
            "dtype": str(self.dtype).replace("torch.", ""),
        }

    def extra_repr(self) -> str:
        return (f"name={self.name!r}, vertices={self.num_vertices}, faces={self.num_faces}, "
                f"shape={self.num_shape}, expression={self.num_expression}, color={self.num_color}")
