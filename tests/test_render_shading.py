"""Interpolation, antialiasing, shading modes and the renderer module."""

import math

import pytest
import torch
import trimesh

from momoprt_torch.checks import ShapeError
from momoprt_torch.io import linear_to_srgb
from momoprt_torch.mesh import vertex_normals
from momoprt_torch.rendering import (
    Renderer,
    antialias,
    edge_neighbours,
    face_camera,
    interpolate,
    rasterize,
    render,
    transfer_kind,
    unshadowed_transfer,
    vertex_irradiance,
)
from momoprt_torch.sh import ambient_light, irradiance, random_light, side_light

D = torch.float64


def head(subdiv=3, dtype=D):
    m = trimesh.creation.icosphere(subdiv, radius=60.0)
    v = torch.tensor(m.vertices, dtype=dtype) * torch.tensor([0.75, 1.0, 0.85], dtype=dtype)
    v[:, 2] += 25.0 * torch.exp(-(v[:, 0] ** 2 + v[:, 1] ** 2) / 300.0) * (v[:, 2] > 0)
    return v, torch.tensor(m.faces)


def test_interpolate_known_values_and_gradcheck():
    v, f = head(1)
    cam = face_camera(20, distance=300.0, field_of_view_mm=160.0, dtype=D)
    fr = rasterize(v, f, cam)
    # interpolating positions gives back the 3D point seen at each pixel: its camera depth matches
    pts = interpolate(v, fr)
    depth = cam.world_to_camera(pts.reshape(1, -1, 3))[0, :, 2].reshape(20, 20)
    assert torch.allclose(depth[fr.mask[0]], fr.depth[0][fr.mask[0]], atol=1e-9)
    attrs = torch.rand(2, v.shape[0], 4, dtype=D, requires_grad=True)
    fr2 = rasterize(v.expand(2, -1, -1), f, cam)
    assert torch.autograd.gradcheck(lambda a: interpolate(a, fr2, background=0.3), (attrs,))
    with pytest.raises(ShapeError):
        interpolate(torch.rand(3, v.shape[0], 2, dtype=D), fr2)


def test_interpolate_gradients_reach_vertices_and_camera():
    v, f = head(2)
    vv = v.clone().requires_grad_(True)
    cam = face_camera(24, distance=300.0, field_of_view_mm=160.0, dtype=D)
    trans = cam.translation.clone().requires_grad_(True)
    from momoprt_torch.rendering import Camera

    c = Camera(cam.focal, cam.principal, cam.rotation, trans, 24, 24)
    img = interpolate(vertex_normals(vv, f), rasterize(vv, f, c))
    img.square().sum().backward()
    assert vv.grad.abs().sum() > 0 and trans.grad.abs().sum() > 0


@pytest.mark.parametrize("per_pixel", [True, False])
def test_local_equals_prt_with_zero_shadowing(per_pixel):
    v, f = head(3)
    n = vertex_normals(v, f).unsqueeze(0)
    albedo = torch.rand(1, v.shape[0], 3, dtype=D, generator=torch.Generator().manual_seed(0))
    light = random_light(torch.Generator().manual_seed(3), dtype=D)
    cam = face_camera(48, distance=400.0, field_of_view_mm=200.0, dtype=D)
    local = render(v, f, albedo, light, cam, per_pixel=per_pixel)
    assert local.mask.any()
    for kind in ("vector", "matrix"):
        t = unshadowed_transfer(n, 3, kind)
        for mode in ("momo_prt", "full_prt"):
            prt = render(v, f, albedo, light, cam, shading=mode, transfer=t, per_pixel=per_pixel)
            if per_pixel and kind == "vector":
                # a vector transfer carries its vertex normal: per pixel it interpolates A Y(n_i), while
                # local shading evaluates A Y(interpolated n); they agree up to interpolation error
                err = (prt.image - local.image).abs()
                assert err.max() < 0.1 and err.mean() < 2e-3
            else:
                assert torch.allclose(prt.image, local.image, atol=1e-12)
    # vertex irradiance agrees with the foundation's sh.irradiance
    assert torch.allclose(vertex_irradiance(n, light), irradiance(n, light), atol=1e-12)


def test_ambient_white_light_shows_albedo_and_srgb_output():
    v, f = head(2)
    albedo = torch.rand(v.shape[0], 3, dtype=D, generator=torch.Generator().manual_seed(1))
    cam = face_camera(32, distance=400.0, field_of_view_mm=200.0, dtype=D)
    out = render(v, f, albedo, ambient_light(dtype=D), cam, background=torch.tensor([0.1, 0.2, 0.3], dtype=D))
    fr = out.fragments
    assert torch.allclose(out.image[fr.mask], interpolate(albedo, fr)[fr.mask], atol=1e-12)
    assert torch.allclose(out.image[~fr.mask],
                          torch.tensor([0.1, 0.2, 0.3], dtype=D).expand(int((~fr.mask).sum()), 3))
    srgb = render(v, f, albedo, ambient_light(dtype=D), cam, srgb=True).image
    assert torch.allclose(srgb, linear_to_srgb(out.image.clamp(0, 1).permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
                          * fr.mask.unsqueeze(-1), atol=1e-6)


def test_shadowed_transfer_darkens_and_callable_transfer():
    v, f = head(2)
    n = vertex_normals(v, f).unsqueeze(0)
    albedo = torch.full((v.shape[0], 3), 0.6, dtype=D)
    cam = face_camera(32, distance=400.0, field_of_view_mm=200.0, dtype=D)
    light = side_light(dtype=D)
    t = unshadowed_transfer(n, 3, "vector") * 0.5  # half visibility everywhere: half the radiance
    half = render(v, f, albedo, light, cam, shading="momo_prt", transfer=t, per_pixel=False)
    full = render(v, f, albedo, light, cam, per_pixel=False)
    assert torch.allclose(half.image, full.image * 0.5, atol=1e-12)
    theta = torch.tensor([[0.5]], dtype=D, requires_grad=True)
    out = render(v, f, albedo, light, cam, shading="momo_prt",
                 transfer=lambda th: unshadowed_transfer(n, 3, "vector") * th.view(-1, 1, 1), theta=theta,
                 per_pixel=False)
    assert torch.allclose(out.image, half.image)
    out.image.sum().backward()
    assert theta.grad.abs() > 0
    # a transfer over a vertex subset: the other vertices are shaded unshadowed
    idx = torch.arange(0, v.shape[0], 2)
    sub = render(v, f, albedo, light, cam, shading="full_prt",
                 transfer=unshadowed_transfer(n, 3, "matrix")[:, idx], transfer_vertices=idx)
    assert torch.allclose(sub.image, render(v, f, albedo, light, cam).image, atol=1e-12)


def test_matrix_transfer_contracts_with_light():
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(2, 10, 3, generator=g, dtype=D), dim=-1)
    t = torch.randn(2, 10, 9, 9, generator=g, dtype=D)
    light = torch.randn(9, 3, generator=g, dtype=D)
    from momoprt_torch.sh import lambert_coefficients, sh_basis

    u = sh_basis(n, 3) * lambert_coefficients(3, D)
    expected = torch.einsum("bvj,bvjk,kc->bvc", u, t, light)
    assert torch.allclose(vertex_irradiance(n, light, t), expected, atol=1e-10)
    assert transfer_kind(t, 10, 9) == "matrix" and transfer_kind(t[..., 0], 10, 9) == "vector"
    with pytest.raises(ShapeError, match="transfer"):
        transfer_kind(t[..., :4], 10, 9)


def test_missing_transfer_and_bad_mode_raise():
    v, f = head(1)
    cam = face_camera(8, dtype=D)
    with pytest.raises(ValueError, match="needs transfer"):
        render(v, f, torch.ones(v.shape[0], 3, dtype=D), ambient_light(dtype=D), cam, shading="momo_prt")
    with pytest.raises(ValueError, match="shading"):
        render(v, f, torch.ones(v.shape[0], 3, dtype=D), ambient_light(dtype=D), cam, shading="phong")
    with pytest.raises(ShapeError, match="albedo"):
        render(v, f, torch.ones(3, 3, dtype=D), ambient_light(dtype=D), cam)


def test_renderer_module_equals_function_and_state_dict():
    v, f = head(2)
    albedo = torch.rand(1, v.shape[0], 3, dtype=D, generator=torch.Generator().manual_seed(2))
    cam = face_camera(24, distance=400.0, field_of_view_mm=200.0, dtype=D)
    light = side_light(dtype=D)
    r = Renderer(f, antialias=True, background=(0.2, 0.2, 0.2), per_pixel=False)
    a = r(v, albedo, light, cam).image
    b = render(v, f, albedo, light, cam, antialias=True, background=torch.tensor([0.2, 0.2, 0.2]),
               per_pixel=False).image
    assert torch.allclose(a, b)
    assert set(r.state_dict()) == {"faces", "neighbours", "background"}
    r2 = Renderer(f, antialias=True)
    r2.load_state_dict(r.state_dict())
    assert torch.equal(r2.background, r.background)


def test_antialias_blends_only_silhouettes_and_gives_outline_gradients():
    v, f = head(3)
    vv = v.clone().requires_grad_(True)
    cam = face_camera(40, distance=400.0, field_of_view_mm=200.0, dtype=D)
    fr = rasterize(vv, f, cam)
    img = interpolate(torch.ones(v.shape[0], 3, dtype=D), fr)  # a white silhouette on black
    aa = antialias(img, fr, vv, f, cam)
    changed = (aa - img).abs().sum(-1)[0] > 0
    assert changed.any()
    # only pixels next to the outline change, and values stay in [0, 1]
    m = fr.mask[0]
    edge = torch.zeros_like(m)
    edge[:, 1:] |= m[:, 1:] != m[:, :-1]
    edge[:, :-1] |= m[:, 1:] != m[:, :-1]
    edge[1:] |= m[1:] != m[:-1]
    edge[:-1] |= m[1:] != m[:-1]
    assert not (changed & ~edge).any()
    assert aa.min() >= -1e-12 and aa.max() <= 1 + 1e-12
    # the plain image has no gradient w.r.t. the silhouette's position; the antialiased one has
    shift = torch.zeros_like(vv)
    shift[:, 0] = 1.0
    aa.sum().backward()
    assert float((vv.grad * shift).sum()) != 0.0
    # the analytic gradient of the covered area under a scaling agrees in sign with central differences,
    # but recovers only part of it on this smooth head: silhouette pixels whose covering triangle does not
    # own the silhouette edge (thin, grazing triangles) get no gradient, as in nvdiffrast (measured 0.22 of
    # the finite difference at 40 px, 0.46 at 160 px; 0.96 on a large-faceted octahedron, tested below)
    g, fd = _scaling_gradient_and_difference(v, f, cam)
    assert 0.1 < g / fd < 0.6, (g, fd)
    nb = edge_neighbours(f)
    assert (nb >= 0).all()  # closed mesh


def _coverage(vs, f, cam):
    frs = rasterize(vs, f, cam)
    return antialias(interpolate(torch.ones(vs.shape[0], 3, dtype=D), frs), frs, vs, f, cam).sum()


def _scaling_gradient_and_difference(v, f, cam, h=0.05):
    """d(antialiased coverage)/d(scale about the centroid): analytic, and by central differences."""
    c = v.mean(0)
    vv = v.detach().clone().requires_grad_(True)
    _coverage(vv, f, cam).backward()
    g = float((vv.grad * (v - c)).sum())
    fd = float(_coverage(c + (1 + h) * (v - c), f, cam) - _coverage(c + (1 - h) * (v - c), f, cam)) / (2 * h)
    return g, fd


def test_antialias_gradient_equals_finite_differences_on_large_facets():
    # a closed octahedron, rotated off the pixel grid: every silhouette pixel's triangle owns its edge, so
    # the analytic area gradient matches central differences (measured ratio 0.96; the area itself grows as
    # scale^2, so the difference is 2 x the area, 1200 px here)
    r, a = 50.0, 0.3
    v = torch.tensor([[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]], dtype=D)
    rot = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=D)
    v = v @ rot.T
    f = torch.tensor([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    cam = face_camera(40, distance=400.0, field_of_view_mm=200.0, dtype=D)
    g, fd = _scaling_gradient_and_difference(v, f, cam)
    assert fd == pytest.approx(2 * float(_coverage(v, f, cam)), rel=0.03)
    assert g == pytest.approx(fd, rel=0.1)


def test_per_pixel_matrix_shading_differs_from_gouraud_but_converges():
    # per-pixel and per-vertex (Gouraud) shading differ on a coarse mesh and converge as it is refined:
    # RMS over the face pixels measured 0.0077, 0.0041, 0.0015 for 162, 642, 2562 vertices
    rms = []
    for level in (2, 3, 4):
        v, f = head(level)
        n = vertex_normals(v, f).unsqueeze(0)
        albedo = torch.full((v.shape[0], 3), 0.5, dtype=D)
        cam = face_camera(48, distance=400.0, field_of_view_mm=200.0, dtype=D)
        t = unshadowed_transfer(n, 3, "matrix")
        pp = render(v, f, albedo, side_light(dtype=D), cam, shading="full_prt", transfer=t)
        pv = render(v, f, albedo, side_light(dtype=D), cam, shading="full_prt", transfer=t, per_pixel=False)
        d = (pp.image - pv.image)[0][pp.mask[0]]
        assert torch.isfinite(d).all()
        rms.append(float(d.pow(2).mean().sqrt()))
    assert rms[0] > 1.5 * rms[1] > 1.5 * 1.5 * rms[2] > 0, rms
    assert rms[0] < 0.02  # a small difference even on 162 vertices


def test_hdr_environment_map_read_with_openimageio_lights_a_render(tmp_path):
    from momoprt_torch.io import read_image, write_image
    from momoprt_torch.sh import project_envmap_file, sh_to_envmap

    light = side_light(dtype=torch.float32)
    env = sh_to_envmap(light, 32, 64).clamp_min(0.0)
    path = write_image(tmp_path / "env.hdr", env)
    back = read_image(path)
    assert back.shape == (32, 64, 3) and torch.allclose(back, env, rtol=2e-2, atol=2e-2)
    v, f = head(2, dtype=torch.float32)
    lit = project_envmap_file(str(path), 3)
    out = render(v, f, torch.full((v.shape[0], 3), 0.5), lit,
                 face_camera(24, distance=400.0, field_of_view_mm=200.0))
    assert torch.isfinite(out.image).all() and float(out.image.max()) > 0


def test_top_level_exports_and_render_is_the_function():
    import momoprt_torch
    from momoprt_torch import Camera, interpolate, rasterize
    from momoprt_torch import render as top_render
    from momoprt_torch.rendering import render as fn

    assert Camera is momoprt_torch.rendering.Camera and rasterize is momoprt_torch.rendering.rasterize
    assert interpolate is momoprt_torch.rendering.interpolate
    v, f = head(1)
    args = (v, f, torch.full((v.shape[0], 3), 0.5, dtype=D), ambient_light(dtype=D), face_camera(12, dtype=D))
    # the subpackage is momoprt_torch.rendering, so the top-level name is just the function
    assert top_render is fn and momoprt_torch.render is fn
    assert torch.equal(top_render(*args).image, fn(*args).image)

def test_expand_transfer_fills_unshadowed_rows():
    from momoprt_torch.rendering import expand_transfer, unshadowed_transfer

    n = torch.nn.functional.normalize(torch.randn(2, 6, 3, dtype=torch.float64), dim=-1)
    index = torch.tensor([1, 4])
    for kind, t in (("vector", torch.randn(2, 2, 9, dtype=torch.float64)),
                    ("matrix", torch.randn(2, 2, 9, 9, dtype=torch.float64))):
        full = expand_transfer(t, index, n)
        free = unshadowed_transfer(n, 3, kind)
        assert full.shape == free.shape
        torch.testing.assert_close(full[:, index], t)
        others = torch.tensor([0, 2, 3, 5])
        torch.testing.assert_close(full[:, others], free[:, others])
    with pytest.raises(ShapeError, match="rows for transfer_vertices"):
        expand_transfer(torch.zeros(3, 9), index, n)


def test_masked_rms_weights_mask_empty_and_bad_input():
    from momoprt_torch.metrics import masked_rms

    a, b = torch.zeros(2, 2, 3), torch.full((2, 2, 3), 0.2)
    weights = torch.tensor([[0.0, 0.5], [0.0, 0.0]])  # non-zero weights count as mask
    assert masked_rms(a, b, weights) == pytest.approx(0.2)
    assert masked_rms(a, b, weights, white=0.5) == pytest.approx(0.4)
    assert math.isnan(masked_rms(a, b, torch.zeros(2, 2, dtype=torch.bool)))
    with pytest.raises(ShapeError, match="reference"):
        masked_rms(a, b[:1], weights)
