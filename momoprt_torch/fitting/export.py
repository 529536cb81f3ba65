"""Meshes of a fit for other tools: OBJ with the model's UVs and an albedo texture, PLY with vertex
colours and per-vertex ambient occlusion.

UDIM layouts (ICT-FaceKit: the skin spans ``u`` in [0, 2), mouth and eye parts further right): the used
tiles are packed side by side, in increasing tile order, into **one** texture image of ``n`` square tiles
and the written OBJ's ``u`` is remapped to ``(slot + frac(u)) / n`` (``v`` unchanged), so any viewer shows
it without UDIM support. Every triangle lies inside one tile (checked). Overlapping charts (ICT's two
eyeballs share one) can hold only one colour per texel.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from ..checks import check_tensor
from ..io import linear_to_srgb, write_image
from ..rendering import Camera, interpolate, rasterize

__all__ = ["albedo_texture", "pack_udim", "uv_vertex_map", "write_obj", "write_ply"]


def pack_udim(uv: torch.Tensor, face_uv: torch.Tensor) -> tuple[torch.Tensor, list[int]]:
    """Pack the used UDIM tiles into one row: ``(T, 2)`` UVs in [0, 1]^2 and the tile numbers (1001 + u
    tile + 10 v tile) in slot order.

    Raises:
        ValueError: a triangle spans two tiles (it could not be packed).
    """
    check_tensor(uv, (None, 2), "uv", finite=True)
    tile = torch.floor(uv).long()
    ft = tile[face_uv]                                    # (F, 3, 2)
    if bool((ft != ft[:, :1]).any()):
        raise ValueError("pack_udim: a triangle spans two UDIM tiles")
    used = tile[torch.unique(face_uv)]
    ids = torch.unique(used[:, 0] + 10 * used[:, 1])      # sorted tile ids
    slot = torch.searchsorted(ids, tile[:, 0] + 10 * tile[:, 1]).clamp_max(ids.numel() - 1)
    frac = uv - tile.to(uv.dtype)
    packed = torch.stack([(slot.to(uv.dtype) + frac[:, 0]) / ids.numel(), frac[:, 1]], -1)
    return packed, [1001 + int(i) for i in ids]


def uv_vertex_map(faces: torch.Tensor, face_uv: torch.Tensor, num_uv: int) -> torch.Tensor:
    """``(T,)`` mesh vertex of every UV vertex (from corresponding triangle corners; -1 if unused)."""
    out = torch.full((num_uv,), -1, dtype=torch.int64)
    out[face_uv.reshape(-1)] = faces.reshape(-1)
    return out


@torch.no_grad()
def albedo_texture(albedo: torch.Tensor, faces: torch.Tensor, uv: torch.Tensor, face_uv: torch.Tensor,
                   tile_size: int = 512, fill: int = 8) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """Per-vertex albedo baked into a packed UDIM texture (:func:`pack_udim`).

    Rasterises the triangles in texture space (orthographic camera), interpolates the albedo, then
    pushes colours ``fill`` texels past every chart border (averages of covered neighbours) so that
    filtering at seams does not blend in the background.

    Returns:
        ``texture (tile_size, n * tile_size, 3)`` linear (row 0 = top = ``v`` 1), ``packed uv (T, 2)``,
        tile numbers.
    """
    check_tensor(albedo, (None, 3), "albedo")
    packed, tiles = pack_udim(uv, face_uv)
    h, w = int(tile_size), int(tile_size) * len(tiles)
    pos = torch.stack([packed[:, 0], 1.0 - packed[:, 1], torch.ones_like(packed[:, 0])], -1).float()
    cam = Camera.create(fx=float(w), fy=float(h), cx=0.0, cy=0.0, width=w, height=h, orthographic=True)
    frags = rasterize(pos, face_uv, cam, cull_backfaces=False)
    vmap = uv_vertex_map(faces, face_uv, uv.shape[0])
    attr = albedo.float()[vmap.clamp_min(0)]
    tex = interpolate(attr, frags)[0]
    covered = frags.mask[0].float()[None, None]
    img = (tex.permute(2, 0, 1)[None] * covered)
    kernel = torch.ones(1, 1, 3, 3)
    for _ in range(int(fill)):
        num = torch.nn.functional.conv2d(img.reshape(3, 1, h, w), kernel, padding=1).reshape(1, 3, h, w)
        den = torch.nn.functional.conv2d(covered, kernel, padding=1)
        grow = (den > 0) & (covered == 0)
        img = torch.where(grow, num / den.clamp_min(1), img)
        covered = torch.maximum(covered, grow.float())
    return img[0].permute(1, 2, 0).contiguous(), packed, tiles


def write_obj(path: str | Path, vertices: torch.Tensor, faces: torch.Tensor, uv: torch.Tensor | None = None,
              face_uv: torch.Tensor | None = None, texture: torch.Tensor | None = None,
              albedo: torch.Tensor | None = None) -> Path:
    """A Wavefront OBJ (model space, mm) with ``vt`` UVs and, given ``texture`` (linear ``(H, W, 3)``), a
    material whose ``map_Kd`` is ``<stem>_albedo.png`` (sRGB) beside it. Without a texture, a linear
    ``(V, 3)`` ``albedo`` is written as sRGB vertex colours (``v x y z r g b``, read by most tools)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    if texture is not None:
        mtl = path.with_suffix(".mtl")
        tex_name = f"{path.stem}_albedo.png"
        write_image(path.parent / tex_name, texture)
        mtl.write_text(f"newmtl albedo\nKa 0 0 0\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {tex_name}\n")
        buf.write(f"mtllib {mtl.name}\nusemtl albedo\n")
    xyz = vertices.detach().cpu().double().numpy()
    if texture is None and albedo is not None:
        check_tensor(albedo, (xyz.shape[0], 3), "albedo")
        rgb = linear_to_srgb(albedo.detach().float().clamp(0, 1)).double().cpu().numpy()
        np.savetxt(buf, np.concatenate([xyz, rgb], 1), fmt="v %.6f %.6f %.6f %.4f %.4f %.4f")
    else:
        np.savetxt(buf, xyz, fmt="v %.6f %.6f %.6f")
    f = faces.cpu().numpy() + 1
    if uv is not None and face_uv is not None:
        np.savetxt(buf, uv.detach().cpu().double().numpy(), fmt="vt %.6f %.6f")
        t = face_uv.cpu().numpy() + 1
        np.savetxt(buf, np.stack([f, t], -1).reshape(-1, 6), fmt="f %d/%d %d/%d %d/%d")
    else:
        np.savetxt(buf, f, fmt="f %d %d %d")
    path.write_text(buf.getvalue())
    return path


def write_ply(path: str | Path, vertices: torch.Tensor, faces: torch.Tensor,
              albedo: torch.Tensor | None = None,
              ao: torch.Tensor | None = None, normals: torch.Tensor | None = None) -> Path:
    """A binary little-endian PLY: ``x y z`` (mm), optional ``nx ny nz``, ``red green blue`` (uchar, the
    sRGB-encoded linear ``albedo``) and ``ao`` (float, per-vertex ambient occlusion, 1 = unoccluded)."""
    check_tensor(vertices, (None, 3), "vertices")
    nv = vertices.shape[0]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols = {"x": vertices[:, 0], "y": vertices[:, 1], "z": vertices[:, 2]}
    if normals is not None:
        check_tensor(normals, (nv, 3), "normals")
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        cols.update(nx=normals[:, 0], ny=normals[:, 1], nz=normals[:, 2])
    if albedo is not None:
        check_tensor(albedo, (nv, 3), "albedo")
        rgb = (linear_to_srgb(albedo.detach().float().clamp(0, 1)) * 255).round().to(torch.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        cols.update(red=rgb[:, 0], green=rgb[:, 1], blue=rgb[:, 2])
    if ao is not None:
        check_tensor(ao, (nv,), "ao")
        fields.append(("ao", "<f4"))
        cols["ao"] = ao
    vert = np.empty(nv, dtype=fields)
    for name, _ in fields:
        vert[name] = cols[name].detach().cpu().numpy()
    face = np.empty(faces.shape[0], dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = faces.cpu().numpy()
    types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {nv}"]
    header += [f"property {types[t]} {n}" for n, t in fields]
    header += [f"element face {faces.shape[0]}", "property list uchar int vertex_indices", "end_header"]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())
    return path
