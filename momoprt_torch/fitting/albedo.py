"""Albedo from the photo: de-light the image with the fitted shading, including the self-shadowing.

A model without an albedo model (ICT-FaceKit) fits a face as a uniformly coloured mannequin. The photo
itself holds the albedo: with the fitted geometry, camera, light and transfer, every covered pixel ``p``
is ``I_p = S_p . sum_j b_pj a_j`` (``S_p = E_p / pi`` the shadowed shading, ``b_pj`` the pixel's
barycentrics, ``a_j`` the per-vertex albedo, as the per-pixel renderer shades). Per channel the albedo
is the regularised least-squares solution (one sparse ``V x V`` solve)

    min_a  sum_p w_p (S_p (B a)_p - I_p)^2 + lambda_s a^T L a + lambda_p sum_i r_i (a_i - prior_i)^2

* ``w_p``: face-region weight x facing ``max(0, -n_cam . z)`` (grazing pixels mix skin and background)
  x saturation (clipped pixels dropped);
* ``L``: the mesh's uniform graph Laplacian (smoothness across edges); ``lambda_s``, ``lambda_p`` are
  relative to the mean data weight of a seen vertex, so they do not depend on image size or exposure;
* ``prior``: ``"seen_mean"`` (the least-squares albedo of all data pixels, one colour: a skin mean) or
  the model's albedo;
* mirrored fill: vertices with little data (``confidence`` < 1) whose mirror image across the model's
  ``x = 0`` plane is seen get the mirror's first-pass albedo as their prior, with weight rising as their
  confidence falls.

Because the residual is ``S_p a - I_p`` (not ``a - I_p / S_p``), dark, deeply shadowed pixels carry
little weight instead of amplifying noise. With the local model ``S_p`` has no self-shadowing, so the
eye-socket and nostril shadows stay in the albedo; MoMo-PRT / full-PRT shading takes them out.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from scipy.spatial import cKDTree

from ..checks import check_shape, check_tensor
from ..mesh import safe_normalize, vertex_normals
from ..rendering import Camera, interpolate_pixels, rasterize, shade_fragments
from .illumination import saturation_weights

__all__ = ["delit_albedo", "mesh_laplacian", "mirror_vertices"]



def mesh_laplacian(faces: torch.Tensor, num_vertices: int):
    """The uniform graph Laplacian ``D - A`` of the mesh edges, a ``scipy.sparse`` CSR ``(V, V)`` float64."""
    f = faces.cpu().numpy()
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, 1), axis=0)
    i = np.concatenate([e[:, 0], e[:, 1]])
    j = np.concatenate([e[:, 1], e[:, 0]])
    adj = sp.csr_matrix((np.ones(i.size), (i, j)), shape=(num_vertices, num_vertices))
    return (sp.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsr()


def mirror_vertices(vertices: torch.Tensor, max_distance: float = 2.0) -> torch.Tensor:
    """``(V,)`` the vertex nearest to each vertex's mirror image across ``x = 0`` (model space; -1 when
    farther than ``max_distance`` mm)."""
    check_tensor(vertices, (None, 3), "vertices")
    v = vertices.detach().cpu().double().numpy()
    d, idx = cKDTree(v).query(v * np.array([-1.0, 1.0, 1.0]))
    return torch.from_numpy(np.where(d <= max_distance, idx, -1)).long()


@torch.no_grad()
def _solve_albedo(data: list, rhs: list, smooth, prior_weights: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """Per channel ``(D_c + S + diag(w)) a_c = r_c + w * prior_c``: the regularised albedo ``(V, 3)``."""
    out = np.empty(prior.shape)
    for c in range(3):
        a = (data[c] + smooth + sp.diags(prior_weights)).tocsc()
        out[:, c] = spla.spsolve(a, rhs[c] + prior_weights * prior[:, c])
    return out


def delit_albedo(
    image: torch.Tensor,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    camera: Camera,
    light: torch.Tensor,
    transfer: torch.Tensor | None = None,
    *,
    vertex_weight: torch.Tensor | None = None,
    prior: str | torch.Tensor = "seen_mean",
    smoothness: float = 1.0,
    prior_weight: float = 0.01,
    mirror: torch.Tensor | None = None,
    mirror_weight: float = 1.0,
    saturation: float | None = 0.99,
    cull_backfaces: bool = True,
) -> dict[str, torch.Tensor]:
    """Per-vertex albedo of one fitted face from its photo (module docstring).

    Args:
        image: ``(H, W, 3)`` linear target (the camera's size).
        vertices: ``(V, 3)`` fitted shape (model space); ``camera``: the fitted (posed) camera, one.
        light: ``(K, 3)`` fitted light; ``transfer``: ``(V, K[, K])`` / ``(1, V, K[, K])`` of the fit's
            shading for all vertices, ``None`` for the local model.
        vertex_weight: ``(V,)`` in [0, 1], vertices whose pixels count (e.g. the face region); default all.
        prior: ``"seen_mean"`` (one colour: the least-squares albedo of all data pixels) or a ``(V, 3)``
            albedo (e.g. the fitted model's).
        smoothness, prior_weight: ``lambda_s``, ``lambda_p`` relative to the mean data weight.
        mirror: ``(V,)`` mirror vertex (:func:`mirror_vertices`, -1 = none) for the mirrored fill; ``None``
            skips it.
        mirror_weight: prior weight (relative) of the mirrored fill at zero confidence.
        saturation: pixels with a channel at or above it are dropped (``None`` keeps all).

    Returns:
        ``albedo (V, 3)`` linear, ``confidence (V,)`` in [0, 1] (data weight of the vertex relative to half
        the median of the seen ones), ``prior (V, 3)`` (after the mirrored fill), ``pixels`` (count used).
    """
    check_tensor(image, (camera.height, camera.width, 3), "image")
    check_tensor(vertices, (None, 3), "vertices")
    nv = vertices.shape[0]
    dt = vertices.dtype
    v = vertices.unsqueeze(0)
    normals = vertex_normals(v, faces)
    frags = rasterize(v, faces, camera, cull_backfaces=cull_backfaces)
    if transfer is not None and transfer.dim() in (2, 3) and transfer.shape[0] == nv:
        transfer = transfer.unsqueeze(0)
    _, e = shade_fragments(frags, normals, torch.ones(1, nv, 3, dtype=dt), light, transfer)
    shading = (e / math.pi).double()                                 # (P, 3)
    obs = image.reshape(-1, 3).index_select(0, frags.pixel_index).double()
    w = torch.ones(obs.shape[0], dtype=torch.float64)
    if vertex_weight is not None:
        check_tensor(vertex_weight, (nv,), "vertex_weight")
        w = w * interpolate_pixels(vertex_weight.reshape(-1, 1).to(dt), frags)[:, 0].double().clamp(0, 1)
    n_cam = safe_normalize(interpolate_pixels(normals, frags)) @ camera.rotation[0].T
    w = w * (-n_cam[:, 2]).double().clamp_min(0.0)
    if saturation is not None:
        w = w * saturation_weights(obs, high=float(saturation)).double()
    keep = (w > 0) & (shading > 1e-6).all(-1)
    rows = torch.nonzero(keep).squeeze(1)
    w, shading, obs = w[rows], shading[rows], obs[rows]
    verts = frags.pixel_vertices[rows].cpu().numpy()
    bary = frags.pixel_bary[rows].double().cpu().numpy()
    npx = rows.numel()
    b = sp.csr_matrix((bary.ravel(), (np.repeat(np.arange(npx), 3), verts.ravel())), shape=(npx, nv))
    lap = mesh_laplacian(faces, nv)
    wn, sn, on = w.numpy(), shading.numpy(), obs.numpy()
    data = [(b.T @ sp.diags(wn * sn[:, c] ** 2) @ b).tocsr() for c in range(3)]
    rhs = [b.T @ (wn * sn[:, c] * on[:, c]) for c in range(3)]
    d = np.mean([m.diagonal() for m in data], 0)
    seen = d > 0
    if not seen.any():
        raise ValueError("delit_albedo: no usable pixel (nothing of the weighted region is visible and lit)")
    scale = float(d[seen].mean())
    conf = np.clip(d / (0.5 * np.median(d[seen])), 0.0, 1.0)
    if isinstance(prior, str):
        if prior != "seen_mean":
            raise ValueError(f"prior: expected 'seen_mean' or a (V, 3) albedo, got {prior!r}")
        mean = (wn[:, None] * sn * on).sum(0) / np.maximum((wn[:, None] * sn**2).sum(0), 1e-12)
        prior_np = np.broadcast_to(mean, (nv, 3)).copy()
    else:
        check_tensor(prior, (nv, 3), "prior")
        prior_np = prior.detach().cpu().double().numpy().copy()
    reg_s = float(smoothness) * scale * lap

    r = np.ones(nv)
    albedo = _solve_albedo(data, rhs, reg_s, float(prior_weight) * scale * r, prior_np)
    if mirror is not None:
        check_shape(mirror, (nv,), "mirror")
        m = mirror.cpu().numpy()
        has = m >= 0
        gain = np.zeros(nv)
        gain[has] = conf[m[has]] * (1.0 - conf[has])               # mirror seen, vertex not
        fill = gain > 0.05
        if fill.any():
            prior_np[fill] = albedo[m[fill]]
            r = 1.0 + (float(mirror_weight) / float(prior_weight)) * gain * fill
            albedo = _solve_albedo(data, rhs, reg_s, float(prior_weight) * scale * r, prior_np)
    return {"albedo": torch.from_numpy(albedo).to(dt).clamp_min(0.0),
            "confidence": torch.from_numpy(conf).to(dt),
            "prior": torch.from_numpy(prior_np).to(dt), "pixels": torch.tensor(npx)}

