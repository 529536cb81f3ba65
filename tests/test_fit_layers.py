"""Layers of a fit (shading decomposition, light sphere / env map, AO) and the mesh exports."""

import math

import numpy as np
import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.fitting import default_camera
from momoprt_torch.fitting.export import albedo_texture, pack_udim, uv_vertex_map, write_obj, write_ply
from momoprt_torch.fitting.layers import fit_transfer, light_envmap, light_sphere, shading_layers, vertex_ao
from momoprt_torch.prt import bake_transfer
from momoprt_torch.rendering import render
from momoprt_torch.sh import irradiance, light_preset, project_envmap, sh_basis

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scene():
    m = load_model("synthetic", resolution=32)
    c = m.sample(torch.Generator().manual_seed(3), sigma=0.7)
    v = m(c["shape"], c["expression"])
    alb = m.albedo(c["color"])
    t = bake_transfer(v[0], m.faces, kind="matrix", num_rays=64, progress=False, return_ao=False).transfer
    return m, c, v, alb, t.unsqueeze(0), default_camera(m, 48)


def test_layers_decompose_the_renderer_image(scene):
    m, _, v, alb, t, cam = scene
    light = light_preset("side")
    lay = shading_layers(v, m.faces, alb, light, cam, t)
    # the renderer's own path
    ref = render(v, m.faces, alb, light, cam, shading="full_prt", transfer=t).image
    mask = lay["mask"]
    assert torch.allclose(lay["render"][mask], ref[mask], atol=1e-5)
    assert torch.allclose(lay["render"], lay["albedo"] * lay["shading"], atol=1e-6)
    e_u, e_s = lay["shading_unshadowed"][mask], lay["shading"][mask]
    ok = e_u.abs() > 1e-3
    assert torch.allclose(lay["shadowing"][mask][ok], (e_s / e_u)[ok], atol=1e-4)
    # an occluding bake darkens: shadowing <= 1 on most pixels and < 0.95 somewhere (the eye sockets)
    s = lay["shadowing"][mask][ok]
    assert float((s <= 1.02).float().mean()) > 0.97 and float(s.min()) < 0.95
    local = shading_layers(v, m.faces, alb, light, cam, None)
    assert torch.equal(local["shadowing"], torch.ones_like(local["shadowing"]) * mask[..., None]) or \
        torch.allclose(local["shadowing"][mask], torch.ones_like(local["shadowing"][mask]))
    assert torch.allclose(local["shading"], local["shading_unshadowed"])
    assert torch.allclose(local["shading_unshadowed"], lay["shading_unshadowed"])


def test_fit_transfer_local_is_none_and_full_prt_bakes_the_fitted_shape(scene):
    m, c, v, _, t, _ = scene
    assert fit_transfer(m, c["shape"], c["expression"], "local") is None
    full = fit_transfer(m, c["shape"], c["expression"], "full_prt", vertices=v,
                        full_prt={"num_rays": 64, "regions": None})
    assert full.shape == t.shape
    with pytest.raises(ValueError, match="momo_prt"):
        fit_transfer(m, c["shape"], c["expression"], "momo_prt")


def test_light_envmap_follows_the_readme_convention_and_projects_back():
    light = torch.zeros(9, 3)
    light[2] = 1.0          # radiance ~ z: brightest toward +z, the image centre of the lat-long map
    env = light_envmap(light, 32)
    assert env.shape == (32, 64, 3)
    v, u = divmod(int(env[..., 0].argmax()), 64)
    assert abs(v - 15.5) <= 1 and abs(u - 31.5) <= 1
    side = light_preset("side")
    back = project_envmap(light_envmap(side, 64), 3)
    assert torch.allclose(back, side, atol=2e-3)
    # the README's formula, written out here: row v at polar angle pi (v + 0.5) / H from +y, column u at
    # azimuth 2 pi (u + 0.5) / W - pi from +z toward +x
    hh, ww = 8, 16
    th = (torch.arange(hh, dtype=torch.float64) + 0.5) * math.pi / hh
    ph = (torch.arange(ww, dtype=torch.float64) + 0.5) * 2 * math.pi / ww - math.pi
    th, ph = torch.meshgrid(th, ph, indexing="ij")
    dirs = torch.stack([th.sin() * ph.sin(), th.cos(), th.sin() * ph.cos()], -1)
    expected = sh_basis(dirs, 3) @ side.double()
    assert torch.allclose(light_envmap(side.double(), hh).double(), expected, atol=1e-9)


def test_light_sphere_is_the_unit_albedo_irradiance():
    light = light_preset("side")
    img = light_sphere(light, 65)
    centre = irradiance(torch.tensor([[0.0, 0.0, 1.0]]), light)[0] / math.pi
    assert torch.allclose(img[32, 32], centre, atol=2e-3)                  # the centre faces +z
    y = 1 - 1 / 65                                                          # row 0: image top = model +y
    top = irradiance(torch.tensor([[0.0, y, math.sqrt(1 - y * y)]]), light)[0] / math.pi
    assert torch.allclose(img[0, 32], top, atol=1e-4)
    assert torch.equal(img[0, 0], torch.zeros(3))                           # outside the disc
    assert sh_basis(torch.tensor([0.0, 0.0, 1.0]), 1).shape == (1,)


def test_vertex_ao_floor_in_front_of_a_wall():
    """A floor point at distance d from an infinite-ish wall of height H sees (1 + d / sqrt(d^2 + H^2)) / 2
    of the cosine-weighted sky; an open floor sees all of it."""
    d, h, w = 10.0, 30.0, 2000.0
    floor = torch.tensor([[-w, 0, -w], [w, 0, -w], [w, 0, w], [-w, 0, w], [0, 0, d], [0, 0, -500.0]])
    wall = torch.tensor([[-w, 0, 0], [w, 0, 0], [w, h, 0], [-w, h, 0.0]])
    verts = torch.cat([floor, wall])
    faces = torch.tensor([[0, 3, 4], [3, 2, 4], [2, 1, 4], [1, 0, 4], [6, 7, 9], [6, 9, 8]])
    # floor triangles fan around the probe vertex 4 (normals +y); the wall (z = 0) faces +z
    ao = vertex_ao(verts, faces, num_rays=2048)
    expected = (1 + d / math.sqrt(d * d + h * h)) / 2
    assert abs(float(ao[4]) - expected) < 0.02, (float(ao[4]), expected)


def test_pack_udim_remaps_tiles_side_by_side():
    uv = torch.tensor([[0.1, 0.2], [0.9, 0.2], [0.5, 0.9], [1.1, 0.2], [1.9, 0.2], [1.5, 0.9], [4.5, 0.5]])
    face_uv = torch.tensor([[0, 1, 2], [3, 4, 5]])
    packed, tiles = pack_udim(uv, face_uv)
    assert tiles == [1001, 1002]                        # the unused tile 1005 is not packed
    assert torch.allclose(packed[:3, 0], uv[:3, 0] / 2) and torch.allclose(packed[3:6, 0],
                                                                           (uv[3:6, 0] - 1 + 1) / 2)
    assert torch.allclose(packed[:, 1], uv[:, 1] - uv[:, 1].floor())
    with pytest.raises(ValueError, match="spans two UDIM tiles"):
        pack_udim(uv, torch.tensor([[0, 1, 3]]))


def test_albedo_texture_of_ict_holds_the_vertex_colours():
    m = load_model("ict")
    alb = (m.mean - m.mean.amin(0)) / (m.mean.amax(0) - m.mean.amin(0))       # a smooth colour ramp
    tex, packed, tiles = albedo_texture(alb, m.faces, m.uv, m.face_uv, tile_size=256)
    assert tiles == [1001, 1002] and tex.shape == (256, 512, 3)
    vmap = uv_vertex_map(m.faces, m.face_uv, m.uv.shape[0])
    used = vmap >= 0
    # sample the texture at every used UV vertex (nearest texel) and compare with its vertex's colour
    col = (packed[used, 0] * 512).floor().clamp(0, 511).long()
    row = ((1 - packed[used, 1]) * 256).floor().clamp(0, 255).long()
    err = (tex[row, col] - alb[vmap[used]]).abs().amax(-1)
    # ICT's two eyeballs share one UV chart, so the texture can hold only one of them: skin only here
    skin = m.region_mask(["face", "head_and_neck", "eye_socket_left", "eye_socket_right"])[vmap[used]]
    # (measured: median 0.003, 96 % within 0.08; the rest are texels of sub-texel triangles at chart borders)
    assert float(err[skin].median()) < 0.01 and float((err[skin] < 0.08).float().mean()) > 0.93


def test_obj_and_ply_read_back(tmp_path):
    import trimesh

    m = load_model("synthetic", resolution=16)
    alb = torch.rand(m.num_vertices, 3, generator=torch.Generator().manual_seed(0))
    ao = torch.rand(m.num_vertices, generator=torch.Generator().manual_seed(1))
    write_ply(tmp_path / "m.ply", m.mean, m.faces, alb, ao)
    ply = trimesh.load(tmp_path / "m.ply", process=False)
    raw = ply.metadata["_ply_raw"]["vertex"]["data"]
    assert np.allclose(ply.vertices, m.mean.numpy(), atol=1e-5) and np.array_equal(ply.faces, m.faces.numpy())
    assert np.allclose(raw["ao"], ao.numpy())
    write_obj(tmp_path / "c.obj", m.mean, m.faces, albedo=alb)
    obj = trimesh.load(tmp_path / "c.obj", process=False)
    assert obj.vertices.shape == (m.num_vertices, 3)
    uv = torch.rand(m.num_vertices, 2, generator=torch.Generator().manual_seed(2))
    write_obj(tmp_path / "t.obj", m.mean, m.faces, uv, m.faces, torch.full((8, 8, 3), 0.5))
    assert (tmp_path / "t.mtl").read_text().strip().endswith("map_Kd t_albedo.png")
    assert (tmp_path / "t_albedo.png").is_file()
    tob = trimesh.load(tmp_path / "t.obj", process=False)
    assert np.allclose(tob.visual.uv, uv.numpy(), atol=1e-5)
