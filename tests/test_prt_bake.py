"""The embree bake against closed-form scenes, plus robustness, determinism and input checks."""

import math
import tracemalloc

import numpy as np
import pytest
import torch
import trimesh

from momoprt_torch.checks import ShapeError
from momoprt_torch.prt import bake as bake_mod
from momoprt_torch.prt import bake_transfer, transfer_irradiance
from momoprt_torch.sh import irradiance, lambert_coefficients, light_preset, sh_basis


# ------------------------------------------------------------------------------------------ scenes
def _local_vector(normals, bands):
    return (lambert_coefficients(bands, torch.float64) * sh_basis(normals.double(), bands)).float()


def _plane_with_probe(alpha, half=1e5, height=1.0):
    """A huge square z = 0 and an isolated probe vertex at height 1 with a normal tilted by alpha from +z."""
    v = torch.tensor([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0], [0, 0, height]],
                     dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    n = torch.tensor([[0, 0, 1.0]] * 4 + [[math.sin(alpha), 0, math.cos(alpha)]], dtype=torch.float64)
    return v, f, n


def _lune(psi0, psi1, n=160):
    """Directions w = (sqrt(1-y^2) cos psi, y, sqrt(1-y^2) sin psi) for psi in (psi0, psi1): an exact
    equal-area parametrisation (dw = dy dpsi) of the lune between two great circles through the y axis."""
    y, wy = np.polynomial.legendre.leggauss(n)
    p, wp = np.polynomial.legendre.leggauss(n)
    psi = psi0 + (p + 1) * 0.5 * (psi1 - psi0)
    wp = wp * 0.5 * (psi1 - psi0)
    yy, pp = np.meshgrid(y, psi, indexing="ij")
    r = np.sqrt(1 - yy**2)
    d = np.stack([r * np.cos(pp), yy, r * np.sin(pp)], -1).reshape(-1, 3)
    return torch.from_numpy(d), torch.from_numpy((wy[:, None] * wp[None, :]).reshape(-1))


def _plane_analytic(alpha, bands):
    """Exact transfer of the probe above the plane (visible: w_z > 0)."""
    d, w = _lune(0.0, math.pi - alpha)  # visible and above the tangent plane
    n = torch.tensor([math.sin(alpha), 0, math.cos(alpha)], dtype=torch.float64)
    y = sh_basis(d, bands)
    vector = ((w * (d @ n))[:, None] * y).sum(0)
    d_occ, w_occ = _lune(-alpha, 0.0)  # above the tangent plane but below the plane z = 0
    y_occ = sh_basis(d_occ, bands)
    matrix = torch.eye(bands * bands, dtype=torch.float64) - (
        w_occ[:, None, None] * y_occ[:, :, None] * y_occ[:, None, :]
    ).sum(0)
    return vector, matrix, (1 + math.cos(alpha)) / 2


def _open_box(a=1.0, depth=1.0, probes=((0.0, 0.0),), h=0.01):
    """A square box without lid (floor z = 0, walls up to z = depth) and isolated probe vertices on the
    floor."""
    c = [[-a, -a, 0], [a, -a, 0], [a, a, 0], [-a, a, 0], [-a, -a, depth], [a, -a, depth], [a, a, depth],
         [-a, a, depth]]
    faces = [[0, 2, 1], [0, 3, 2], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6],
             [3, 0, 4], [3, 4, 7]]
    v = torch.tensor(c + [[px, py, h] for px, py in probes], dtype=torch.float64)
    n = torch.zeros_like(v)
    n[:, 2] = 1.0
    return v, torch.tensor(faces), n, torch.arange(8, 8 + len(probes))


def _corner_view_factor(x, y):
    """View factor from a point to a parallel rectangle (x, y in units of the distance) with one corner
    above the point."""
    return (x / math.sqrt(1 + x * x) * math.atan(y / math.sqrt(1 + x * x))
            + y / math.sqrt(1 + y * y) * math.atan(x / math.sqrt(1 + y * y))) / (2 * math.pi)


def _box_ao(a, d, px, py):
    return sum(_corner_view_factor(wx / d, wy / d) for wx in (a - px, a + px) for wy in (a - py, a + py))


def _box_vector(a, d, px, py, bands, n=120):
    """Exact transfer vector of a floor probe: the opening seen through gnomonic coordinates."""
    u, wu = np.polynomial.legendre.leggauss(n)
    uu = ((-a - px) + (u + 1) * a) / d
    vv = ((-a - py) + (u + 1) * a) / d
    w2 = (wu[:, None] * wu[None, :]) * (a / d) ** 2
    U, V = np.meshgrid(uu, vv, indexing="ij")
    r = np.sqrt(1 + U**2 + V**2)
    dirs = torch.from_numpy(np.stack([U / r, V / r, 1 / r], -1).reshape(-1, 3))
    weight = torch.from_numpy((w2 / r**3).reshape(-1))
    return ((weight * dirs[:, 2])[:, None] * sh_basis(dirs, bands)).sum(0), dirs, weight


# ------------------------------------------------------------------------------------------ analytic
@pytest.mark.parametrize("bands", [1, 2, 3, 4])
def test_unoccluded_convex_shape_gives_exactly_the_local_model(bands):
    s = trimesh.creation.icosphere(subdivisions=2)
    v, f = torch.tensor(s.vertices), torch.tensor(s.faces)
    vec = bake_transfer(v, f, bands=bands, kind="vector", num_rays=64, progress=False)
    assert vec.transfer.shape == (162, bands**2) and vec.transfer.dtype == torch.float32
    torch.testing.assert_close(vec.transfer, _local_vector(vec.normals, bands), atol=2e-7, rtol=0)
    assert bool((vec.ao == 1).all())
    mat = bake_transfer(v, f, bands=bands, kind="matrix", num_rays=64, progress=False)
    assert mat.transfer.shape == (162, bands**2, bands**2)
    assert torch.equal(mat.transfer, torch.eye(bands**2).expand_as(mat.transfer))
    assert bool((mat.ao == 1).all())
    # and therefore the shadowed irradiance equals the local model
    light = light_preset("side", bands)
    torch.testing.assert_close(vec.irradiance(light), irradiance(vec.normals, light), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mat.irradiance(light), irradiance(mat.normals, light), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("alpha_deg", [0.0, 30.0, 60.0, 89.0])
def test_point_above_a_plane_matches_closed_form_including_grazing_normals(alpha_deg):
    alpha = math.radians(alpha_deg)
    v, f, n = _plane_with_probe(alpha)
    want_t, want_m, want_ao = _plane_analytic(alpha, 3)
    vec = bake_transfer(v, f, n, kind="vector", num_rays=4096, vertex_mask=[4], offset=1e-6, progress=False)
    mat = bake_transfer(v, f, n, kind="matrix", num_rays=4096, vertex_mask=[4], offset=1e-6, progress=False)
    assert abs(float(vec.ao[0]) - want_ao) < 2e-3
    assert abs(float(mat.ao[0]) - want_ao) < 2e-3
    torch.testing.assert_close(vec.transfer[0].double(), want_t, atol=4e-3, rtol=0)
    torch.testing.assert_close(mat.transfer[0].double(), want_m, atol=4e-3, rtol=0)
    light = light_preset("side", 3, dtype=torch.float64)
    e_true = (want_t @ light)
    for res in (vec, mat):
        e = res.irradiance(light)[0].double()
        # matrices band-limit the visibility product: close to, not equal to, the exact vector result
        tol = 5e-3 if res is vec else 0.06
        assert float((e - e_true).abs().max() / e_true.abs().max()) < tol
    if alpha_deg == 0.0:  # the plane is exactly at the horizon: unoccluded
        assert float(vec.ao[0]) == 1.0 and torch.equal(mat.transfer[0], torch.eye(9))


def test_point_in_a_cavity_matches_the_view_factor_and_converges_with_ray_count():
    xy = (torch.rand(40, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 1.8 - 0.9)
    probes = [(0.0, 0.0)] + [tuple(p) for p in xy.tolist()]
    v, f, n, idx = _open_box(probes=probes)
    d = 1.0 - 0.01
    want = torch.tensor([_box_ao(1.0, d, px, py) for px, py in probes], dtype=torch.float64)
    errors, counts = [], (64, 256, 1024, 4096)
    for rays in counts:
        res = bake_transfer(v, f, n, num_rays=rays, vertex_mask=idx, offset=1e-6, progress=False, seed=3)
        errors.append(float((res.ao.double() - want).pow(2).mean().sqrt()))
    assert errors[-1] < 1.5e-3, errors
    slope = np.polyfit(np.log(counts), np.log(errors), 1)[0]
    assert slope < -0.5, (slope, errors)  # at least Monte Carlo's N^-1/2 (a lattice does better)
    # the transfer vector of the centre probe against the exact integral over the opening
    t_want, dirs, weight = _box_vector(1.0, d, 0.0, 0.0, 3)
    assert abs(float(weight @ dirs[:, 2]) / math.pi - float(want[0])) < 1e-9  # quadrature vs closed form
    torch.testing.assert_close(res.transfer[0].double(), t_want, atol=3e-3, rtol=0)
    mat = bake_transfer(v, f, n, kind="matrix", num_rays=4096, vertex_mask=idx[:1], offset=1e-6,
                        progress=False)
    y_h, w_h = _lune(0.0, math.pi)  # the whole upper hemisphere
    yy = sh_basis(y_h, 3)
    upper = (w_h[:, None, None] * yy[:, :, None] * yy[:, None, :]).sum(0)
    yo = sh_basis(dirs, 3)
    opening = (weight[:, None, None] * yo[:, :, None] * yo[:, None, :]).sum(0)
    torch.testing.assert_close(mat.transfer[0].double(), torch.eye(9, dtype=torch.float64) - upper + opening,
                               atol=4e-3, rtol=0)


def test_open_mesh_and_its_boundary_vertices_are_unoccluded():
    g = torch.linspace(-1, 1, 9, dtype=torch.float64)
    yy, xx = torch.meshgrid(g, g, indexing="ij")
    # open, gently convex-up
    v = torch.stack([xx.reshape(-1), yy.reshape(-1), 0.05 * (xx.reshape(-1) ** 2)], -1)
    v[:, 2] = -v[:, 2]
    idx = torch.arange(81).reshape(9, 9)
    quads = torch.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 4)
    f = torch.cat([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    res = bake_transfer(v, f, num_rays=1024, progress=False)
    boundary = (xx.abs() == 1) | (yy.abs() == 1)
    assert int(boundary.sum()) == 32
    assert bool((res.ao == 1).all())
    torch.testing.assert_close(res.transfer, _local_vector(res.normals, 3), atol=2e-7, rtol=0)


def _trough(segments=64, rings=41, half_length=30.0):
    """The lower half of a long unit cylinder along z (open at the top and at both ends), seen from
    inside; the exact inward normals."""
    theta = torch.linspace(math.pi, 2 * math.pi, segments + 1, dtype=torch.float64)
    z = torch.linspace(-half_length, half_length, rings, dtype=torch.float64)
    tt, zz = torch.meshgrid(theta, z, indexing="ij")
    v = torch.stack([torch.cos(tt), torch.sin(tt), zz], -1).reshape(-1, 3)
    n = -torch.stack([torch.cos(tt), torch.sin(tt), torch.zeros_like(tt)], -1).reshape(-1, 3)
    idx = torch.arange(v.shape[0]).reshape(segments + 1, rings)
    quads = torch.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    f = torch.cat([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return v, f, n, tt.reshape(-1), zz.reshape(-1)


def _trough_view_factor(theta):
    """Cosine-weighted view of the opening (the diameter between (+-1, 0)) from the arc point at
    angle theta, for an infinitely long trough: (sin phi_2 - sin phi_1) / 2 in the cross-section."""
    p = torch.stack([torch.cos(theta), torch.sin(theta)], -1)
    n = -p
    out = []
    for pi_, ni in zip(p, n):
        phis = []
        for end in (torch.tensor([1.0, 0.0], dtype=torch.float64),
                    torch.tensor([-1.0, 0.0], dtype=torch.float64)):
            d = end - pi_
            if float(d.norm()) < 1e-12:  # the vertex is this rim: the opening starts along its tangent
                d = torch.stack([-ni[1], ni[0]]) * (1 if end[0] < 0 else -1)
            d = d / d.norm()
            phis.append(math.atan2(float(ni[0] * d[1] - ni[1] * d[0]), float(ni @ d)))
        out.append(abs(math.sin(phis[0]) - math.sin(phis[1])) / 2)
    return torch.tensor(out, dtype=torch.float64)


def test_concave_open_trough_matches_the_2d_view_factor_at_inner_and_boundary_vertices():
    v, f, n, theta, z = _trough()
    middle = torch.nonzero(z.abs() < 1e-9).squeeze(1)  # far from the open ends
    res = bake_transfer(v, f, n, num_rays=4096, vertex_mask=middle, progress=False)
    want = _trough_view_factor(theta[middle])
    assert float(want[0]) == pytest.approx(0.5) and float(want[32]) == pytest.approx(math.sqrt(0.5))
    assert bool(torch.isfinite(res.transfer).all())
    # the polygon (64 segments) approximates the circle to ~1e-3
    torch.testing.assert_close(res.ao.double(), want, atol=4e-3, rtol=0)
    # the open ends leak light to the vertices at the ends of the trough
    ends = torch.nonzero(z.abs() > 29.99).squeeze(1)
    end_res = bake_transfer(v, f, n, num_rays=1024, vertex_mask=ends, progress=False)
    inner_rows = ~((theta[ends] - math.pi).abs() < 1e-9) & ~((theta[ends] - 2 * math.pi).abs() < 1e-9)
    assert bool((end_res.ao[inner_rows].double() > _trough_view_factor(theta[ends])[inner_rows] + 0.05).all())


def test_degenerate_triangles_change_nothing():
    s = trimesh.creation.icosphere(subdivisions=2)
    v = torch.tensor(s.vertices)
    f = torch.tensor(s.faces)
    # a bowl (the lower half of the sphere seen from inside) occludes its own vertices
    v_in = v.clone()
    f_in = f[:, [0, 2, 1]]
    base = bake_transfer(v_in, f_in, num_rays=512, progress=False)
    extra = torch.tensor([[0, 0, 1], [5, 5, 7], [3, 3, 3], [10, 11, 10]])  # repeated indices: zero area
    v_col = torch.cat([v_in, torch.tensor([[2.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]], dtype=torch.float64)])
    collinear = torch.tensor([[162, 163, 164]])
    res = bake_transfer(v_col, torch.cat([f_in, extra, collinear]), num_rays=512, progress=False,
                        vertex_mask=torch.arange(162), offset=base.settings.offset)
    assert bool(torch.isfinite(res.transfer).all())
    torch.testing.assert_close(res.transfer, base.transfer, atol=1e-6, rtol=0)
    torch.testing.assert_close(res.ao, base.ao, atol=1e-6, rtol=0)
    # vertices touched only by degenerate triangles get a fallback normal and a finite result
    lone = bake_transfer(v_col, torch.cat([f_in, collinear]), num_rays=64, progress=False, vertex_mask=[163])
    assert bool(torch.isfinite(lone.transfer).all())


def test_vertex_mask_bakes_the_same_rows_and_all_geometry_still_occludes():
    v, f, n, idx = _open_box(probes=[(0.0, 0.0), (0.4, 0.1), (-0.5, 0.5)])
    full = bake_transfer(v, f, n, num_rays=512, progress=False, offset=1e-6)
    assert full.vertex_index.tolist() == list(range(11))
    part = bake_transfer(v, f, n, num_rays=512, vertex_mask=idx[[2, 0]], progress=False, offset=1e-6)
    assert part.vertex_index.tolist() == [10, 8] and part.transfer.shape == (2, 9)
    assert torch.equal(part.transfer, full.transfer[[10, 8]]) and torch.equal(part.ao, full.ao[[10, 8]])
    mask = torch.zeros(11, dtype=torch.bool)
    mask[idx] = True
    by_bool = bake_transfer(v, f, n, num_rays=512, vertex_mask=mask, progress=False, offset=1e-6)
    assert torch.equal(by_bool.transfer, full.transfer[8:])
    assert float(by_bool.ao[0]) == pytest.approx(_box_ao(1.0, 0.99, 0, 0), abs=5e-3)  # walls occlude
    empty = bake_transfer(v, f, n, num_rays=16, vertex_mask=torch.zeros(11, dtype=torch.bool), progress=False)
    assert empty.transfer.shape == (0, 9) and empty.ao.shape == (0,)


@pytest.mark.parametrize("bands", [1, 2, 3, 4])
def test_bands_1_to_4_shapes_and_ambient_consistency(bands):
    v, f, n, idx = _open_box(probes=[(0.0, 0.0), (0.6, 0.2)])
    vec = bake_transfer(v, f, n, bands=bands, num_rays=256, vertex_mask=idx, progress=False, offset=1e-6)
    mat = bake_transfer(v, f, n, bands=bands, kind="matrix", num_rays=256, vertex_mask=idx, progress=False,
                        offset=1e-6)
    k = bands * bands
    assert vec.transfer.shape == (2, k) and mat.transfer.shape == (2, k, k)
    # t_0 = pi Y_0 ao (both are the same estimator)
    torch.testing.assert_close(vec.transfer[:, 0], vec.ao * (math.sqrt(math.pi) / 2), atol=1e-6, rtol=0)
    # ambient light: E = pi ao for vectors
    e = transfer_irradiance(vec.transfer, light_preset("ambient", bands))
    torch.testing.assert_close(e[:, 0], math.pi * vec.ao, atol=1e-5, rtol=0)
    assert torch.allclose(mat.transfer, mat.transfer.transpose(1, 2), atol=1e-6)  # symmetric
    assert float(mat.ao[0]) == pytest.approx(float(vec.ao[0]), abs=0.02)


# ------------------------------------------------------------------------------------------ determinism
def test_same_seed_same_bits_other_seed_other_rotations_chunking_irrelevant(monkeypatch):
    s = trimesh.creation.icosphere(subdivisions=2)
    v, f = torch.tensor(s.vertices), torch.tensor(s.faces)[:, [0, 2, 1]]  # inside of a sphere: all occluded
    a = bake_transfer(v, f, num_rays=300, progress=False, seed=1)
    b = bake_transfer(v, f, num_rays=300, progress=False, seed=1, chunk_size=7)
    assert torch.equal(a.transfer, b.transfer) and torch.equal(a.ao, b.ao)
    c = bake_transfer(v, f, num_rays=300, progress=False, seed=2)
    assert not torch.equal(a.transfer, c.transfer)
    torch.testing.assert_close(a.transfer, c.transfer, atol=0.05, rtol=0)
    # rays of one vertex split over several blocks (memory bound for huge ray counts)
    monkeypatch.setattr(bake_mod, "MAX_RAYS_PER_BLOCK", 128)
    d = bake_transfer(v, f, num_rays=300, progress=False, seed=1, chunk_size=a.settings.chunk_size)
    torch.testing.assert_close(d.transfer, a.transfer, atol=1e-6, rtol=0)


def test_two_processes_give_the_same_bits_as_one():
    s = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=24, minor_sections=12)
    v, f = torch.tensor(s.vertices), torch.tensor(s.faces)
    one = bake_transfer(v, f, kind="matrix", num_rays=256, progress=False, chunk_size=50)
    two = bake_transfer(v, f, kind="matrix", num_rays=256, progress=False, chunk_size=50, workers=2)
    assert float(one.ao.min()) < 0.9  # the hole of the torus shadows
    assert torch.equal(one.transfer, two.transfer) and torch.equal(one.ao, two.ao)


def test_memory_stays_bounded_for_many_rays():
    s = trimesh.creation.icosphere(subdivisions=1)
    v, f = torch.tensor(s.vertices), torch.tensor(s.faces)[:, [0, 2, 1]]
    tracemalloc.start()
    try:
        res = bake_transfer(v, f, num_rays=1 << 17, vertex_mask=torch.arange(24), progress=False)  # 3.1M rays
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert res.num_rays_traced == 24 << 17
    assert peak < 250e6, f"peak {peak / 1e6:.0f} MB"
    assert float(res.ao.max()) < 1e-3  # inside a closed sphere nothing escapes


# ------------------------------------------------------------------------------------------ inputs
def test_bad_input_raises_clear_errors():
    s = trimesh.creation.icosphere(subdivisions=1)
    v, f = torch.tensor(s.vertices), torch.tensor(s.faces)
    with pytest.raises(ShapeError, match=r"vertices: expected shape \(V, 3\)"):
        bake_transfer(v[:, :2], f)
    with pytest.raises(ShapeError, match="faces"):
        bake_transfer(v, f + 1000)
    with pytest.raises(ValueError, match="kind"):
        bake_transfer(v, f, kind="tensor")
    with pytest.raises(ValueError, match="num_rays"):
        bake_transfer(v, f, num_rays=0)
    with pytest.raises(ValueError, match="seed"):
        bake_transfer(v, f, seed=-1)
    with pytest.raises(ValueError, match="finite"):
        bad = v.clone()
        bad[0, 0] = float("nan")
        bake_transfer(bad, f)
    with pytest.raises(ValueError, match="zero normals"):
        bake_transfer(v, f, normals=torch.zeros_like(v))
    with pytest.raises(ShapeError, match="vertex_mask"):
        bake_transfer(v, f, vertex_mask=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ShapeError, match="vertex_mask"):
        bake_transfer(v, f, vertex_mask=torch.tensor([0, 999]))
    with pytest.raises(ValueError, match="unique"):
        bake_transfer(v, f, vertex_mask=torch.tensor([1, 1]))
    with pytest.raises(ValueError, match="offset"):
        bake_transfer(v, f, offset=-1.0)
    with pytest.raises(ValueError, match="bands"):
        bake_transfer(v, f, bands=0)


def test_mesh_without_triangles_warns_and_is_unoccluded():
    v = torch.randn(5, 3, dtype=torch.float64)
    n = torch.tensor([[0, 0, 1.0]] * 5, dtype=torch.float64)
    with pytest.warns(UserWarning, match="no triangles"):
        res = bake_transfer(v, torch.zeros(0, 3, dtype=torch.int64), n, num_rays=8, progress=False)
    assert bool((res.ao == 1).all())


def test_transfer_irradiance_shapes_and_errors():
    n = torch.nn.functional.normalize(torch.randn(6, 3, dtype=torch.float64), dim=-1)
    light = light_preset("side", 3, dtype=torch.float64)
    t = lambert_coefficients(3, torch.float64) * sh_basis(n, 3)
    torch.testing.assert_close(transfer_irradiance(t, light), irradiance(n, light))
    eye = torch.eye(9, dtype=torch.float64).expand(6, 9, 9)
    torch.testing.assert_close(transfer_irradiance(eye, light, normals=n), irradiance(n, light))
    batch = transfer_irradiance(eye.expand(2, 6, 9, 9), light, normals=n.expand(2, 6, 3))
    assert batch.shape == (2, 6, 3)
    with pytest.raises(ValueError, match="normals"):
        transfer_irradiance(eye, light, kind="matrix")
    with pytest.raises(ShapeError):
        transfer_irradiance(t[:, :4], light)


# ------------------------------------------------------------------------------------------ real face
def test_real_face_bake_is_finite_shadowed_and_converges():
    from momoprt_torch import load_model

    model = load_model("ict", identities=0, expressions=0)  # the shipped ICT-FaceKit, mean face
    v = model.mean.double()
    mask = model.region_mask(["face"])
    coarse = bake_transfer(v, model.faces, num_rays=256, vertex_mask=mask, progress=False, seed=0)
    fine = bake_transfer(v, model.faces, num_rays=1024, vertex_mask=mask, progress=False, seed=1)
    assert bool(torch.isfinite(fine.transfer).all()) and bool(((fine.ao >= 0) & (fine.ao <= 1)).all())
    light = light_preset("side", 3)
    e_c, e_f = coarse.irradiance(light), fine.irradiance(light)
    local = irradiance(fine.normals, light)
    # (a 3-band light has negative lobes, so a single vertex may brighten; on average shadows darken)
    assert float(e_f.mean()) < 0.97 * float(local.mean())
    ambient = fine.irradiance(light_preset("ambient", 3))
    assert bool((ambient <= math.pi + 1e-5).all())  # non-negative light: blocking only removes it
    shadowed = fine.ao < 0.99
    assert float(shadowed.float().mean()) > 0.3  # eye sockets, nostrils, mouth, under the nose ...
    rel = float((e_c - e_f).pow(2).mean().sqrt() / e_f.pow(2).mean().sqrt())
    assert rel < 0.012  # two independent bakes agree (the default ray count is measured in the benchmark)
