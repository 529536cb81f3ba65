"""Mitsuba 3 backend (momoprt_torch.rendering.mitsuba) and the path-tracer comparison
(experiments.mitsuba_compare).

Mitsuba is optional: everything that renders is skipped (with the reason) when mitsuba or a recent LLVM is
missing. Monte Carlo checks compare against the noise measured from two independent renders, so they are
statistical but with wide margins (a mirrored env map or camera fails them by an order of magnitude).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from momoprt_torch.checks import ShapeError
from momoprt_torch.experiments.mitsuba_compare import interpolate_loglog
from momoprt_torch.metrics import masked_rms
from momoprt_torch.rendering import Camera, face_camera, look_at, render
from momoprt_torch.rendering import mitsuba as mb
from momoprt_torch.sh import ambient_light, irradiance, light_preset, sh_basis, sh_to_envmap

ROOT = Path(__file__).resolve().parents[1]
AVAILABLE, REASON = mb.mitsuba_available()
needs_mitsuba = pytest.mark.skipif(not AVAILABLE, reason=f"mitsuba unavailable: {REASON}")


def test_mitsuba_is_installed_where_required():
    """CI sets MOMOPRT_REQUIRE_MITSUBA=1 (.ci/run installs the extra and LLVM): there the cross-checks must
    run."""
    if os.environ.get("MOMOPRT_REQUIRE_MITSUBA") == "1":
        assert AVAILABLE, f"mitsuba unavailable: {REASON}"


@pytest.fixture(scope="module")
def mi():
    if not AVAILABLE:
        pytest.skip(f"mitsuba unavailable: {REASON}")
    return mb.import_mitsuba(threads=2)


def _sphere(subdivisions: int = 4, radius: float = 50.0, centre=(0.0, 0.0, 0.0)):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions, radius=radius)
    v = torch.tensor(s.vertices, dtype=torch.float32)
    return v + torch.tensor(centre), torch.tensor(s.faces,
                                                  dtype=torch.int64), torch.nn.functional.normalize(v, dim=-1)


def _grid(n: int, size: float, y: float = 0.0):
    """An n x n quad grid on the plane y, normals +y, CCW seen from above."""
    t = torch.linspace(-size / 2, size / 2, n + 1)
    zz, xx = torch.meshgrid(t, t, indexing="ij")
    v = torch.stack([xx, torch.full_like(xx, y), zz], -1).reshape(-1, 3)
    i = torch.arange(n)
    a = (i[:, None] * (n + 1) + i[None, :]).reshape(-1)
    b, c, d = a + 1, a + n + 1, a + n + 2
    f = torch.cat([torch.stack([a, c, b], 1), torch.stack([b, c, d], 1)])
    return v, f, torch.tensor([0.0, 1.0, 0.0]).expand_as(v).clone()


def _wall_scene():
    """A floor with a thin wall standing on it (open at the bottom): the wall shadows the floor."""
    fv, ff, fn = _grid(24, 240.0)
    x0, x1, h, z = -8.0, 8.0, 70.0, 90.0
    quads = [  # (corners, normal) of the wall's five visible sides, each its own vertices (flat normals)
        ([[x1, 0, -z], [x1, h, -z], [x1, h, z], [x1, 0, z]], [1, 0, 0]),
        ([[x0, 0, z], [x0, h, z], [x0, h, -z], [x0, 0, -z]], [-1, 0, 0]),
        ([[x0, h, -z], [x0, h, z], [x1, h, z], [x1, h, -z]], [0, 1, 0]),
        ([[x0, 0, z], [x1, 0, z], [x1, h, z], [x0, h, z]], [0, 0, 1]),
        ([[x1, 0, -z], [x0, 0, -z], [x0, h, -z], [x1, h, -z]], [0, 0, -1]),
    ]
    verts, faces, normals = [fv], [ff], [fn]
    base = fv.shape[0]
    for corners, n in quads:
        verts.append(torch.tensor(corners, dtype=torch.float32))
        normals.append(torch.tensor([n] * 4, dtype=torch.float32))
        faces.append(torch.tensor([[0, 1, 2], [0, 2, 3]]) + base)
        base += 4
    v, f, n = torch.cat(verts), torch.cat(faces), torch.cat(normals)
    floor_faces = torch.zeros(f.shape[0], dtype=torch.bool)
    floor_faces[: ff.shape[0]] = True
    return v, f, n, floor_faces


def _mc_check(mi_a: torch.Tensor, mi_b: torch.Tensor, ref: torch.Tensor, mask: torch.Tensor,
              slack: float) -> tuple[float, float]:
    """(rms of the mean of two independent Mitsuba renders against ref, its expected noise)."""
    noise = masked_rms(mi_a, mi_b, mask) / 2  # rms noise of (a + b) / 2
    err = masked_rms((mi_a + mi_b) / 2, ref, mask)
    assert err < 1.5 * noise + slack, (err, noise)
    return err, noise


# ------------------------------------------------------------------------------------------ no mitsuba needed
def test_missing_llvm_names_env_var(monkeypatch, tmp_path):
    monkeypatch.setenv(mb.LLVM_ENV_VAR, str(tmp_path / "no-such-libLLVM.so"))
    with pytest.raises(mb.MitsubaUnavailableError, match="DRJIT_LIBLLVM_PATH.*") as info:
        mb.import_mitsuba()
    assert "apt install libllvm19" in str(info.value)


def test_find_libllvm_prefers_newest(tmp_path, monkeypatch):
    for name in ("libLLVM-17.so", "libLLVM-19.so"):
        (tmp_path / name).write_bytes(b"")
    monkeypatch.setattr(mb, "_LLVM_DIRS", (str(tmp_path),))
    assert mb.find_libllvm() == str(tmp_path / "libLLVM-19.so")
    assert mb.find_libllvm((18,)) is None


def test_lobe_light_nonnegative_exact_and_scaled():
    light = mb.lobe_light((1.0, 0.0, 0.0), bands=3, intensity=1.0, ambient=0.0, dtype=torch.float64)
    d = torch.nn.functional.normalize(torch.randn(500, 3, dtype=torch.float64), dim=-1)
    radiance = sh_basis(d, 3) @ light[:, 0]
    shape = ((1 + d[:, 0]) / 2) ** 2
    assert torch.allclose(radiance / shape, (radiance / shape)[:1].expand(500), rtol=1e-7)  # exactly the lobe
    assert mb.negative_radiance(light)["fraction"] == 0.0
    e = irradiance(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), light)
    assert torch.allclose(e, torch.full_like(e, math.pi), rtol=1e-9)
    default = mb.comparison_light("lobe")
    assert float(sh_to_envmap(default.double(), 64, 128).min()) > 0
    with pytest.raises(ValueError, match="bands"):
        mb.lobe_light(bands=1)
    with pytest.raises(ValueError, match="non-zero"):
        mb.lobe_light((0.0, 0.0, 0.0))


def test_negative_presets_and_clamped_light():
    assert mb.negative_radiance(ambient_light(dtype=torch.float64))["fraction"] == 0.0
    side = light_preset("side", dtype=torch.float64)
    info = mb.negative_radiance(side)
    assert 0.3 < info["fraction"] < 0.6 and info["min"] < 0  # the band-limited delta rings below zero
    clamped = mb.clamped_light(side, 64, 128)
    # projecting max(0, L) adds energy (it drops the negative part) and lowers the negative area
    assert float(clamped[0, 0]) > float(side[0, 0])
    assert mb.negative_radiance(clamped)["energy"] < info["energy"]


def test_mitsuba_envmap_layout_matches_ours():
    h, w = 9, 16
    dm = mb.mitsuba_envmap_directions(h, w)
    from momoprt_torch.sh import envmap_directions

    ours = envmap_directions(h, w, torch.float64)
    # same column azimuths, mirrored: our column j is Mitsuba's column W - 1 - j
    az_m = torch.atan2(dm[1, :, 0], dm[1, :, 2])
    az_o = torch.atan2(ours[1, :, 0], ours[1, :, 2])
    assert torch.allclose(torch.cos(az_m.flip(0) - az_o), torch.ones(w, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(dm[0, :, 1], torch.ones(w, dtype=torch.float64)) and torch.allclose(
        dm[-1, :, 1], -torch.ones(w, dtype=torch.float64))
    assert torch.allclose(dm.norm(dim=-1), torch.ones(h, w, dtype=torch.float64))
    with pytest.raises(ValueError, match="3 x 2"):
        mb.mitsuba_envmap_directions(2, 8)


def test_interpolate_loglog():
    spp = [1, 4, 16, 64]
    err = [0.2, 0.1, 0.05, 0.025]  # 1/sqrt(spp)
    x, how = interpolate_loglog(spp, err, 0.0707)
    assert how == "interpolated" and x == pytest.approx(8.0, rel=1e-2)
    x, how = interpolate_loglog(spp, err, 0.0125, slope=-0.5)
    assert how == "extrapolated" and x == pytest.approx(256.0, rel=1e-6)
    assert interpolate_loglog(spp, err, 0.5) == (1.0, "below_first")
    assert interpolate_loglog([1, 2], [0.1, 0.1], 0.05)[1] == "unreachable"


# --------------------------------------------------------------------------------------------- camera
@needs_mitsuba
def test_camera_matches_rasterizer(mi):
    v, f, n = _sphere(3, radius=40.0, centre=(12.0, -6.0, 5.0))
    rot, t = look_at([60.0, 80.0, 300.0], [0.0, 0.0, 0.0])
    cam = Camera.create(70.0, 70.0, 19.3, 26.8, rot, t, width=40, height=48)  # off-centre, non-square image
    scene = mb.load_scene(mb.mitsuba_scene(v, f, torch.full_like(v, 0.5), cam, ambient_light(), normals=n))
    ours = render(v, f, torch.full_like(v, 0.5), ambient_light(), cam, normals=n).mask[0]
    theirs = mb.mitsuba_mask(scene)
    assert theirs.shape == (48, 40) and int(ours.sum()) > 200
    assert float((ours == theirs).float().mean()) > 0.99
    # the primary rays themselves: Mitsuba's sensor through pixel centres = our pixel rays
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, 48 * 40)
    ray = mb._center_rays(scene, 48 * 40, 1, sampler)
    d = torch.from_numpy(np.array(ray.d)).T.reshape(48, 40, 3).double()
    o = torch.from_numpy(np.array(ray.o)).T.reshape(48, 40, 3).double()
    our_o, our_d = cam.to(dtype=torch.float64).pixel_rays()
    assert torch.allclose(d, our_d[0], atol=1e-5)
    # Mitsuba starts rays on the near plane: on our ray, in front of the camera centre
    rel = o - our_o[0]
    assert torch.linalg.cross(rel, our_d[0]).norm(dim=-1).max() < 1e-3 and bool(
        ((rel * our_d[0]).sum(-1) > 0).all()
    )


@needs_mitsuba
def test_update_mesh_moves_the_silhouette(mi):
    v, f, n = _sphere(2, radius=30.0)
    cam = face_camera(32, distance=300.0, field_of_view_mm=150.0)
    scene = mb.load_scene(mb.mitsuba_scene(v, f, torch.full_like(v, 0.5), cam, ambient_light(), normals=n))
    moved = v + torch.tensor([35.0, 0.0, 0.0])
    mb.update_mesh(scene, moved, faces=f)
    ours = render(moved, f, torch.full_like(v, 0.5), ambient_light(), cam).mask[0]
    assert float((mb.mitsuba_mask(scene) == ours).float().mean()) > 0.99
    with pytest.raises(ShapeError):
        mb.update_mesh(scene, moved[:-1], faces=f)
    with pytest.raises(ValueError, match="normals"):
        mb.update_mesh(scene, moved)


@needs_mitsuba
def test_path_traced_scene_interface_agrees_with_the_rasterizer(mi):
    """The backend-neutral interface (rendering.path_traced_scene): coverage, the triangle under each pixel,
    moving the mesh, visibility of points and a render, each checked against our rasterizer or geometry."""
    from momoprt_torch.rendering import PathTracedScene, path_traced_scene

    v, f, n = _sphere(2, radius=30.0)
    cam = face_camera(32, distance=300.0, field_of_view_mm=150.0)
    albedo = torch.full_like(v, 0.5)
    scene = path_traced_scene(v, f, albedo, cam, ambient_light(), normals=n)
    assert isinstance(scene, PathTracedScene) and scene.backend == "mitsuba"
    assert (scene.height, scene.width) == (32, 32)
    ours = render(v, f, albedo, ambient_light(), cam, normals=n)
    assert float((scene.coverage() == ours.mask[0]).float().mean()) > 0.99
    prim = scene.primitives()
    both = (prim >= 0) & (ours.fragments.triangle_id[0] >= 0)
    assert float((prim[both] == ours.fragments.triangle_id[0][both]).float().mean()) > 0.97
    # the sphere's near pole is seen from the camera, its far pole is hidden behind the sphere
    poles = torch.tensor([[0.0, 0.0, 30.0], [0.0, 0.0, -30.0]])
    assert scene.visible(cam.center[0], poles).tolist() == [True, False]
    # ambient light 0.5 on albedo 0.5 with no occlusion: radiance = albedo * light_0 * Y_0 everywhere
    img = scene.render(16, seed=1)
    assert abs(float(img[ours.mask[0]].mean()) - float(ours.image[0][ours.mask[0]].mean())) < 0.01
    scene.update(v + torch.tensor([35.0, 0.0, 0.0]))
    moved = render(v + torch.tensor([35.0, 0.0, 0.0]), f, albedo, ambient_light(), cam).mask[0]
    assert float((scene.coverage() == moved).float().mean()) > 0.99


# --------------------------------------------------------------------------------------------- light
@needs_mitsuba
def test_envmap_orientation_emitter_eval(mi):
    dr = mb._MODULES["dr"]
    light = light_preset("side", dtype=torch.float64)  # asymmetric in x, y and z
    scene = mi.load_dict({"type": "scene", "light": {"type": "envmap", "bitmap": mi.Bitmap(
        mb.mitsuba_envmap(light, 128, 256).numpy().astype(np.float32))}})
    d = torch.nn.functional.normalize(torch.randn(2000, 3, generator=torch.Generator().manual_seed(0),
                                                  dtype=torch.float64), dim=-1)
    si = dr.zeros(mi.SurfaceInteraction3f, d.shape[0])
    si.wi = mi.Vector3f(*(-d).T.numpy())
    got = torch.from_numpy(np.array(scene.emitters()[0].eval(si))).T.double()
    want = sh_basis(d, 3) @ light
    assert float((got - want).abs().max()) < 2e-3 * float(want.abs().max())  # bilinear texels only


@needs_mitsuba
def test_unoccluded_sphere_mitsuba_equals_local_and_full_prt(mi):
    from momoprt_torch.prt import bake_transfer

    v, f, n = _sphere(4)
    cam = face_camera(32, distance=400.0, field_of_view_mm=120.0)
    albedo = torch.rand(v.shape[0], 3, generator=torch.Generator().manual_seed(1)) * 0.6 + 0.2
    light = mb.lobe_light((0.9, 0.3, 0.3), ambient=0.1)  # directional-ish, from +x
    scene = mb.load_scene(mb.mitsuba_scene(v, f, albedo, cam, light, normals=n))
    a = mb.render_mitsuba(scene, 256, seed=1)
    b = mb.render_mitsuba(scene, 256, seed=2)
    out = render(v, f, albedo, light, cam, normals=n)
    mask = out.mask[0]
    _mc_check(a, b, out.image[0], mask, slack=3e-3)
    res = bake_transfer(v, f, n, kind="vector", num_rays=64, progress=False)
    assert float(res.ao.min()) > 0.999  # convex: the bake sees no occlusion
    prt = render(v, f, albedo, light, cam, shading="full_prt", transfer=res.transfer, normals=n).image[0]
    assert masked_rms(prt, out.image[0], mask) < 2e-3
    _mc_check(a, b, prt, mask, slack=3e-3)
    # the test has power: the same light mirrored in x (a flipped env map) is far off
    mirrored = mb.lobe_light((-0.9, 0.3, 0.3), ambient=0.1)
    wrong = render(v, f, albedo, mirrored, cam, normals=n).image[0]
    assert masked_rms((a + b) / 2, wrong, mask) > 10 * masked_rms(a, b, mask) / 2


@needs_mitsuba
def test_occluded_scene_mitsuba_equals_full_prt_not_local(mi):
    from momoprt_torch.prt import bake_transfer

    v, f, n, floor = _wall_scene()
    rot, t = look_at([0.0, 420.0, 160.0], [0.0, 0.0, 0.0])
    cam = Camera.create(48.0, 48.0, 24.0, 24.0, rot, t, width=48, height=48)
    albedo = torch.full_like(v, 0.7)
    light = mb.lobe_light((1.0, 0.45, 0.0), ambient=0.05)  # from +x: the wall shadows the floor at x < 0
    scene = mb.load_scene(mb.mitsuba_scene(v, f, albedo, cam, light, normals=n))
    a = mb.render_mitsuba(scene, 128, seed=3)
    b = mb.render_mitsuba(scene, 128, seed=4)
    frags = render(v, f, albedo, light, cam, normals=n)
    tri = frags.fragments.triangle_id[0]
    mask = (tri >= 0) & floor[tri.clamp_min(0)] & mb.mitsuba_mask(scene)
    assert int(mask.sum()) > 500
    res = bake_transfer(v, f, n, kind="vector", num_rays=1024, progress=False)
    prt = render(v, f, albedo, light, cam, shading="full_prt", transfer=res.transfer, normals=n).image[0]
    local = frags.image[0]
    gt = (a + b) / 2
    e_prt, noise = masked_rms(prt, gt, mask), masked_rms(a, b, mask) / 2
    e_local = masked_rms(local, gt, mask)
    assert e_local > 4 * e_prt, (e_local, e_prt)  # shadows: local is far off, full PRT is not
    # full PRT vector = the path tracer up to the per-vertex interpolation of visibility at the wall base
    assert e_prt < 1.5 * noise + 0.005, (e_prt, noise)
    shadowed = mask & (local - gt).mean(-1).gt(0.05)
    assert int(shadowed.sum()) > 20  # a real shadow, which full PRT reproduces on average
    bias = float((prt - gt)[shadowed].mean())
    assert abs(bias) < 0.1 * float((local - gt)[shadowed].mean()), bias
    # and the bake converges toward the path tracer with its ray count
    errors = {}
    for rays in (8, 64):
        few = bake_transfer(v, f, n, kind="vector", num_rays=rays, progress=False)
        img = render(v, f, albedo, light, cam, shading="full_prt", transfer=few.transfer, normals=n).image[0]
        errors[rays] = masked_rms(img, gt, mask)
    # measured 0.029 (8 rays), 0.0154 (64), 0.0150 (1024) against a path-tracer noise of 0.015: the error
    # falls to the reference's own noise (seeded bakes and renders, so deterministic)
    assert errors[8] > 1.5 * e_prt and errors[64] < 0.75 * errors[8], (errors, e_prt)


@needs_mitsuba
def test_negative_light_modes(mi):
    v, f, n = _sphere(2)
    cam = face_camera(16, distance=400.0, field_of_view_mm=120.0)
    side = light_preset("side")
    with pytest.raises(ValueError, match="negative"):
        mb.mitsuba_scene(v, f, torch.full_like(v, 0.5), cam, side, normals=n)
    with pytest.warns(UserWarning, match="clamped"):
        d = mb.mitsuba_scene(v, f, torch.full_like(v, 0.5), cam, side, normals=n, negative="clamp")
    img = mb.render_mitsuba(mb.load_scene(d), 16, seed=0)
    assert torch.isfinite(img).all() and float(img.min()) >= 0
    # "allow": the signed map is integrated without bias by the BSDF samples: the sphere matches local
    scene = mb.load_scene(mb.mitsuba_scene(v, f, torch.full_like(v, 0.5), cam, side, normals=n,
                                           negative="allow"))
    out = render(v, f, torch.full_like(v, 0.5), side, cam, normals=n)
    _mc_check(mb.render_mitsuba(scene, 512, seed=5), mb.render_mitsuba(scene, 512, seed=6), out.image[0],
              out.mask[0], slack=1.5e-2)


@needs_mitsuba
def test_box_pixel_filter_and_passes(mi):
    v, f, n = _sphere(3)
    cam = face_camera(24, distance=400.0, field_of_view_mm=140.0)
    scene = mb.load_scene(mb.mitsuba_scene(v, f, torch.full_like(v, 0.5), cam, ambient_light(), normals=n))
    centre = mb.render_mitsuba(scene, 64, seed=0, max_lanes=24 * 24 * 5)  # 13 passes of <= 5 spp
    box = mb.render_mitsuba(scene, 64, seed=0, pixel_sampling="box")
    inner = render(v * 0.9, f, torch.full_like(v, 0.5), ambient_light(), cam).mask[0]  # away from the outline
    assert masked_rms(centre, torch.full_like(centre, 0.5), inner) < 0.03
    assert masked_rms(box, torch.full_like(box, 0.5), inner) < 0.03
    assert box.shape == centre.shape == (24, 24, 3)
    again = mb.render_mitsuba(scene, 64, seed=0, max_lanes=24 * 24 * 5)
    assert torch.equal(centre, again)  # same seed, same image


# --------------------------------------------------------------------------------------------- bad input
@needs_mitsuba
def test_bad_input(mi):
    v, f, _ = _sphere(1)
    cam = face_camera(16)
    alb = torch.full_like(v, 0.5)
    light = ambient_light()
    with pytest.raises(ShapeError, match=r"\(V, 3\)"):
        mb.mitsuba_scene(v[:, :2], f, alb, cam, light)
    with pytest.raises(ShapeError, match="albedo"):
        mb.mitsuba_scene(v, f, alb[:-1], cam, light)
    with pytest.raises(ShapeError, match="faces"):
        mb.mitsuba_scene(v, f + 1000, alb, cam, light)
    with pytest.raises(ShapeError, match="light"):
        mb.mitsuba_scene(v, f, alb, cam, light[:, :2])
    with pytest.raises(ValueError, match="finite"):
        mb.mitsuba_scene(v * float("nan"), f, alb, cam, light)
    with pytest.raises(ValueError, match="perspective"):
        mb.mitsuba_scene(v, f, alb, face_camera(16, orthographic=True), light)
    with pytest.raises(ValueError, match="square pixels"):
        mb.mitsuba_scene(v, f, alb, Camera.create(50.0, 60.0, width=16, height=16), light)
    with pytest.raises(TypeError, match="Camera"):
        mb.camera_to_sensor("camera")
    with pytest.raises(ValueError, match="negative"):
        mb.mitsuba_scene(v, f, alb, cam, light, negative="ignore")
    with pytest.raises(ValueError, match="envmap_size"):
        mb.mitsuba_scene(v, f, alb, cam, light, envmap_size=(2, 4))
    with pytest.raises(ValueError, match="bsdf_samples"):
        mb.mitsuba_scene(v, f, alb, cam, light, emitter_samples=0, bsdf_samples=0)
    scene = mb.load_scene(mb.mitsuba_scene(v, f, alb, cam, light))
    with pytest.raises(ValueError, match="spp"):
        mb.render_mitsuba(scene, 0)
    with pytest.raises(ValueError, match="pixel_sampling"):
        mb.render_mitsuba(scene, 1, pixel_sampling="gauss")
    with pytest.raises(TypeError, match="scene"):
        mb.render_mitsuba(object(), 1)


# --------------------------------------------------------------------------------------------- script
@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """A real (if minimal) MoMo-PRT checkpoint for the synthetic head: the 16-ray bake of the mean face as a
    constant regression, so the script test does not spend its time training."""
    from momoprt_torch import load_model
    from momoprt_torch.prt import bake_transfer
    from momoprt_torch.transfer import TransferRegression

    model = load_model("synthetic", resolution=48)  # small head: fast to build in the script's process too
    mask = model.region_mask(["face"])
    with torch.no_grad():
        v = model()[0]
    res = bake_transfer(v, model.faces, kind="vector", num_rays=16, vertex_mask=mask, progress=False)
    reg = TransferRegression.from_constant(res.transfer, vertex_index=res.vertex_index,
                                           model_hash=model.model_hash())
    path = tmp_path_factory.mktemp("ckpt") / "momoprt.safetensors"
    reg.save(path)
    return path


@needs_mitsuba
def test_script_runs_and_writes_outputs(tmp_path, tiny_checkpoint):
    out = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "scripts" / "mitsuba_compare.py"), "width=32", "mitsuba.spp=[1,4]",
           "mitsuba.reference_spp=16", "full_prt.ray_counts=[16]", "full_prt.kinds=[vector]",
           "timing.repeats=1",
           "timing.budget_s=0.05", "progress=false", "model=synthetic", "model.resolution=48",
           f"momo_prt.checkpoint={tiny_checkpoint}",
           f"paths.cache_dir={tmp_path / 'cache'}", f"hydra.run.dir={out}"]
    proc = subprocess.run(cmd, check=False, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("error_momo_prt", "error_local", "time_momo_prt_s", "error_mitsuba_1", "time_mitsuba_4_s",
                "error_full_prt_vector_16", "equal_error_mitsuba_spp", "mitsuba_first_frame_s",
                "mask_agreement", "reference_noise"):
        assert key in metrics, key
    assert all(not isinstance(v, (dict, list)) for v in metrics.values())  # flat, for a collector
    assert metrics["mask_agreement"] > 0.99
    assert metrics["error_mitsuba_1"] > metrics["error_mitsuba_4"]
    for name in ("pathtracer.csv", "pathtracer.md", "pathtracer.png", "pathtracer.json", "comparison.png",
                 "difference.png", "images/mitsuba_1.exr", "images/mitsuba_4.png", "images/momo_prt.png",
                 "images/full_prt.png", "images/ground_truth.exr"):
        assert (out / name).exists(), name
    rows = (out / "pathtracer.csv").read_text().splitlines()
    assert rows[0].startswith("method,samples,time_s") and len(rows) == 1 + 2 + 2 + 1


def test_presets_compose():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        base = compose("mitsuba_compare")
        syn = compose("mitsuba_compare", overrides=["experiment=mitsuba_synthetic"])
        ict = compose("mitsuba_compare", overrides=["experiment=mitsuba_ict", "mitsuba.threads=2"])
    assert base.threads == 1 and base.mitsuba.threads == 1 and base.light.name == "lobe"
    assert base.model.name_or_path == "ict" and syn.model.name_or_path == "synthetic"
    assert syn.mitsuba.reference_spp == 4096 and list(syn.mitsuba.spp) == [1, 4, 16, 64, 256, 1024]
    assert ict.model.name_or_path == "ict" and ict.face.num_shape == 3 and ict.mitsuba.threads == 2
    assert ict.momo_prt.train.params is None and ict.momo_prt.train.dataset.random_shape == 10
    assert ict.momo_prt.train.regions == ["face"]
