"""The fast rasterizer against the slow reference, embree primary rays and the hard cases."""

from pathlib import Path

import pytest
import torch
import trimesh

from momoprt_torch.checks import ShapeError
from momoprt_torch.rendering import (
    Camera,
    face_camera,
    interpolate,
    pixel_barycentrics,
    rasterize,
    rasterize_reference,
    rasterize_triangle_ids,
)

ICT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ict-facekit"
D = torch.float64


def soup(seed, nv=60, nf=80, scale=20.0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(nv, 3, generator=g, dtype=D) * scale, torch.randint(0, nv, (nf, 3), generator=g)


def sphere(subdiv=2, radius=30.0):
    m = trimesh.creation.icosphere(subdiv, radius=radius)
    return torch.tensor(m.vertices, dtype=D), torch.tensor(m.faces)


def pixel_camera(w, h, batch=1, orthographic=True):
    """World x, y in pixels: pixel (u, v) has its centre at world (u + 0.5, v + 0.5), looking along +z."""
    return Camera.create(1.0, 1.0, 0.0, 0.0, width=w, height=h, orthographic=orthographic, batch=batch,
                         dtype=D)


def assert_same(a, b, bary_atol=1e-9):
    assert torch.equal(a.triangle_id, b.triangle_id)
    assert torch.allclose(a.bary, b.bary, atol=bary_atol)
    assert torch.allclose(a.depth, b.depth, atol=1e-7, rtol=1e-9)


@pytest.mark.parametrize("orthographic", [False, True])
@pytest.mark.parametrize("cull", [False, True])
def test_matches_reference_on_random_meshes(orthographic, cull):
    cams = Camera.create(
        torch.tensor([60.0, 45.0]), cx=torch.tensor([20.0, 17.3]), cy=torch.tensor([16.0, 15.1]),
        rotation=face_camera(8, dtype=D).rotation.expand(2, 3, 3),
        translation=torch.tensor([[0.0, 0.0, 120.0], [5.0, -3.0, 140.0]], dtype=D),
        width=40, height=32, orthographic=orthographic, dtype=D,
    )
    if orthographic:
        cams = Camera(cams.focal / 100.0, cams.principal, cams.rotation, cams.translation, 40, 32, True, 0.0)
    for seed in range(3):
        v, f = soup(seed)
        a = rasterize(v, f, cams, cull_backfaces=cull)
        b = rasterize_reference(v, f, cams, cull_backfaces=cull)
        assert_same(a, b)
        assert a.mask.any()
    v, f = sphere()
    assert_same(rasterize(v, f, cams, cull_backfaces=cull),
                rasterize_reference(v, f, cams, cull_backfaces=cull))


def test_gradients_match_reference():
    v, f = sphere(1)
    cam = face_camera(24, 20, distance=120.0, field_of_view_mm=80.0, dtype=D)
    ids = rasterize_triangle_ids(cam.world_to_camera(v), f, cam)
    w1 = torch.randn(1, 20, 24, 3, dtype=D, generator=torch.Generator().manual_seed(1))
    w2 = torch.randn(1, 20, 24, dtype=D, generator=torch.Generator().manual_seed(2))
    grads = []
    for fn in (rasterize, rasterize_reference):
        vv = v.clone().requires_grad_(True)
        fr = fn(vv, f, cam)
        assert torch.equal(fr.triangle_id, ids)
        ((fr.bary * w1).sum() + (fr.depth * w2).sum()).backward()
        grads.append(vv.grad)
    assert grads[0].abs().sum() > 0
    assert torch.allclose(grads[0], grads[1], atol=1e-9)


def test_gradcheck_barycentrics_vertices_and_camera():
    v, f = soup(5, nv=12, nf=10, scale=10.0)
    v[:, 2] += 0.0
    cam = face_camera(12, 10, distance=60.0, field_of_view_mm=60.0, dtype=D)
    ids = rasterize_triangle_ids(cam.world_to_camera(v), f, cam)
    assert (ids >= 0).sum() > 10

    def fn(verts, focal, principal, trans):
        c = Camera(focal, principal, cam.rotation, trans, cam.width, cam.height)
        fr = pixel_barycentrics(c.world_to_camera(verts), f, ids, c)
        return fr.pixel_bary, fr.pixel_depth

    args = (v.clone().requires_grad_(True), cam.focal.clone().requires_grad_(True),
            cam.principal.clone().requires_grad_(True), cam.translation.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(fn, args)
    ortho = face_camera(12, 10, distance=60.0, field_of_view_mm=60.0, dtype=D, orthographic=True)
    ids_o = rasterize_triangle_ids(ortho.world_to_camera(v), f, ortho)
    assert torch.autograd.gradcheck(
        lambda verts: pixel_barycentrics(ortho.world_to_camera(verts), f, ids_o, ortho).pixel_bary,
        (v.clone().requires_grad_(True),))


def test_edges_through_pixel_centres_no_cracks_no_double_coverage():
    # A grid whose vertices sit exactly on pixel centres: every edge runs through pixel centres.
    n = 6
    ys, xs = torch.meshgrid(torch.arange(n, dtype=D), torch.arange(n, dtype=D), indexing="ij")
    grid = torch.stack([xs * 2 + 1.5, ys * 2 + 1.5, torch.full_like(xs, 10.0)], -1).reshape(-1, 3)
    i = torch.arange(n - 1)
    a = (i.view(-1, 1) * n + i.view(1, -1)).reshape(-1)
    quads = torch.stack([a, a + 1, a + n + 1, a + n], 1)
    # alternate diagonals, and both windings
    alt = (torch.arange(quads.shape[0]) % 2 == 0).view(-1, 1)
    faces = torch.cat([torch.where(alt, quads[:, [0, 1, 2]], quads[:, [0, 1, 3]]),
                       torch.where(alt, quads[:, [0, 2, 3]], quads[:, [1, 2, 3]])])
    faces[::3] = faces[::3].flip(1)
    w = h = 2 * n + 2
    cam = pixel_camera(w, h)
    fr = rasterize(grid, faces, cam)
    assert_same(fr, rasterize_reference(grid, faces, cam))
    # coverage count per pixel over single-triangle renders: one triangle per batch element
    nf = faces.shape[0]
    tri_v = grid[faces].reshape(1, -1, 3).repeat(nf, 1, 1)
    own = torch.arange(nf).repeat_interleave(3)
    tri_v[..., 2] = torch.where(own.view(1, -1) == torch.arange(nf).view(-1, 1), 10.0, -10.0)
    single = rasterize(tri_v, torch.arange(3 * nf).view(-1, 3), pixel_camera(w, h, batch=nf))
    count = single.mask.sum(0)
    inside = torch.zeros(h, w, dtype=torch.bool)
    # centres 1.5 .. 2n - 0.5; the outer left/top boundary is owned, the right/bottom one is not
    inside[1 : 2 * n - 1, 1 : 2 * n - 1] = True
    assert count[inside].eq(1).all(), "a pixel centre on a shared edge is covered exactly once"
    assert count[~inside].eq(0).all()


def test_top_left_rule_owner_and_vertex_fan():
    cam = pixel_camera(8, 8)
    # two triangles sharing the vertical edge x = 4.5 through pixel centres (4, *)
    v = torch.tensor([[2.5, 1.5, 5.0], [4.5, 1.5, 5.0], [4.5, 6.5, 5.0], [6.5, 1.5, 5.0]], dtype=D)
    f = torch.tensor([[0, 1, 2], [1, 3, 2]])
    ids = rasterize(v, f, cam).triangle_id[0]
    # the shared edge belongs to the triangle whose interior lies at larger u: face 1
    assert ids[3, 4] == 1 and ids[1, 4] == 1
    # horizontal edge y = 1.5: owned by the triangle below it (larger v)
    assert ids[1, 3] == 0
    # a fan of 6 triangles around a vertex exactly on the pixel centre (3.5, 3.5)
    ang = torch.arange(6, dtype=D) * (torch.pi / 3) + 0.1
    ring = torch.stack([3.5 + 2.2 * torch.cos(ang), 3.5 + 2.2 * torch.sin(ang), torch.full_like(ang, 5.0)], 1)
    fv = torch.cat([torch.tensor([[3.5, 3.5, 5.0]], dtype=D), ring])
    ff = torch.tensor([[0, 1 + k, 1 + (k + 1) % 6] for k in range(6)])
    nf = 6
    tri_v = fv[ff].reshape(1, -1, 3).repeat(nf, 1, 1)
    own = torch.arange(nf).repeat_interleave(3)
    tri_v[..., 2] = torch.where(own.view(1, -1) == torch.arange(nf).view(-1, 1), 5.0, -5.0)
    single = rasterize(tri_v, torch.arange(18).view(-1, 3), pixel_camera(8, 8, batch=nf))
    assert int(single.mask[:, 3, 3].sum()) == 1


def test_degenerate_and_subpixel_triangles():
    cam = pixel_camera(8, 8)
    v = torch.tensor(
        [
            [1.5, 1.5, 5.0], [5.5, 5.5, 5.0], [3.5, 3.5, 5.0],  # collinear through pixel centres
            [2.5, 6.5, 5.0], [2.5, 6.5, 5.0], [6.5, 2.5, 5.0],  # repeated vertex
            [4.45, 1.45, 5.0], [4.56, 1.47, 5.0], [4.5, 1.56, 5.0],  # tiny, contains centre (4.5, 1.5)
            [6.1, 6.1, 5.0], [6.3, 6.1, 5.0], [6.2, 6.3, 5.0],  # tiny, contains no centre
        ], dtype=D)
    f = torch.arange(12).view(4, 3)
    fr = rasterize(v, f, cam)
    ids = fr.triangle_id[0]
    assert set(ids.unique().tolist()) == {-1, 2}
    assert ids[1, 4] == 2 and int(fr.mask.sum()) == 1
    assert torch.allclose(fr.bary[0, 1, 4].sum(), torch.tensor(1.0, dtype=D))
    assert_same(fr, rasterize_reference(v, f, cam))


def test_triangle_covering_whole_image_and_huge_coordinates():
    cam = face_camera(48, 40, distance=100.0, field_of_view_mm=50.0, dtype=D)
    for size in (2e3, 5e6):  # the second projects beyond the exact range and takes the float64 ray path
        v = torch.tensor([[-size, -size, 0.0], [size, -size, 0.0], [0.0, size, 0.0]], dtype=D)
        f = torch.tensor([[0, 1, 2]])
        fr = rasterize(v, f, cam)
        assert fr.mask.all()
        assert torch.allclose(fr.bary.sum(-1), torch.ones(1, 40, 48, dtype=D))
        assert torch.allclose(fr.depth, torch.full_like(fr.depth, 100.0))
        ref = rasterize_reference(v, f, cam)
        assert torch.equal(fr.triangle_id, ref.triangle_id)
        assert torch.allclose(fr.bary, ref.bary, atol=1e-6)


def test_mesh_partly_behind_the_camera():
    # a floor that extends from far in front of the camera to behind it, seen at a grazing angle
    n = 8
    ys, xs = torch.meshgrid(torch.linspace(-200, 200, n, dtype=D), torch.linspace(-200, 200, n, dtype=D),
                            indexing="ij")
    floor = torch.stack([xs, torch.full_like(xs, -20.0), ys], -1).reshape(-1, 3)
    i = torch.arange(n - 1)
    a = (i.view(-1, 1) * n + i.view(1, -1)).reshape(-1)
    faces = torch.cat([torch.stack([a, a + n, a + 1], 1), torch.stack([a + 1, a + n, a + n + 1], 1)])
    rot, t = torch.eye(3, dtype=D).unsqueeze(0), torch.zeros(1, 3, dtype=D)
    rot = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=D)).unsqueeze(0)  # look along -z, y up
    for near in (1.0, 5.0):
        cam = Camera.create(30.0, rotation=rot, translation=t, width=40, height=30, near=near, dtype=D)
        vc = cam.world_to_camera(floor)
        assert (vc[..., 2] < 0).any() and (vc[..., 2] > near).any()
        fr = rasterize(floor, faces, cam)
        ref = rasterize_reference(floor, faces, cam)
        assert torch.isfinite(fr.bary).all() and torch.isfinite(fr.depth).all()
        assert fr.mask.float().mean() > 0.3
        agree = (fr.triangle_id == ref.triangle_id).double().mean()
        assert agree >= 0.99
        same = fr.triangle_id == ref.triangle_id
        assert torch.allclose(fr.bary[same], ref.bary[same], atol=1e-6)
        assert (fr.depth[fr.mask] >= near - 1e-9).all()


def test_empty_view_is_clean():
    v, f = sphere(1)
    cam = face_camera(16, distance=200.0, dtype=D)
    behind = v + torch.tensor([0.0, 0.0, 400.0], dtype=D)  # entirely behind the camera
    aside = v + torch.tensor([1000.0, 0.0, 0.0], dtype=D)  # outside the view
    for verts in (behind, aside):
        vv = verts.clone().requires_grad_(True)
        fr = rasterize(vv, f, cam)
        assert fr.is_empty and not fr.mask.any()
        assert (fr.triangle_id == -1).all()
        assert torch.equal(fr.bary, torch.zeros_like(fr.bary)) and torch.equal(fr.depth,
                                                                               torch.zeros_like(fr.depth))
        img = interpolate(torch.ones(v.shape[0], 3, dtype=D), fr, background=0.25)
        assert torch.equal(img, torch.full_like(img, 0.25))
        (img.sum() + fr.bary.sum() + fr.depth.sum()).backward()
        assert torch.isfinite(vv.grad).all() and vv.grad.abs().sum() == 0
    empty = rasterize(torch.zeros(0, 3, dtype=D), torch.zeros(0, 3, dtype=torch.int64), cam)
    assert empty.is_empty


def test_batch_of_differently_posed_heads_equals_single_renders():
    v, f = sphere(3, radius=60.0)
    v = v * torch.tensor([0.75, 1.0, 0.85], dtype=D)
    v[:, 2] += 25.0 * torch.exp(-(v[:, 0] ** 2 + v[:, 1] ** 2) / 300.0) * (v[:, 2] > 0)  # a "nose"
    aa = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.6, 0.0], [0.3, -0.4, 0.2]], dtype=D)
    tr = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 5.0], [-8.0, 6.0, -20.0]], dtype=D)
    cams = face_camera(48, distance=400.0, field_of_view_mm=200.0, dtype=D).with_pose(aa, tr)
    batch = rasterize(v, f, cams, cull_backfaces=True)
    for b in range(3):
        single = rasterize(v, f,
                           Camera(cams.focal[b : b + 1], cams.principal[b : b + 1], cams.rotation[b : b + 1],
                                        cams.translation[b : b + 1], 48, 48), cull_backfaces=True)
        assert torch.equal(batch.triangle_id[b], single.triangle_id[0])
        assert torch.allclose(batch.bary[b], single.bary[0])
    assert not torch.equal(batch.triangle_id[0], batch.triangle_id[1])


def test_chunked_equals_unchunked_and_bad_input():
    v, f = sphere(3)
    cam = face_camera(64, distance=100.0, field_of_view_mm=70.0, dtype=D)
    a = rasterize(v, f, cam)
    b = rasterize(v, f, cam, chunk_size=64)
    assert torch.equal(a.triangle_id, b.triangle_id)
    with pytest.raises(ShapeError):
        rasterize(v[:, :2], f, cam)
    with pytest.raises(ShapeError):
        rasterize(v, f + 10_000, cam)
    with pytest.raises(TypeError, match="Camera"):
        rasterize(v, f, "camera")


def _embree_agreement(vertices, faces, cam):
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    o, d = cam.pixel_rays()
    mesh = trimesh.Trimesh(vertices.numpy(), faces.numpy(), process=False)
    hit = RayMeshIntersector(mesh).intersects_first(o.reshape(-1, 3).numpy(), d.reshape(-1, 3).numpy())
    ids = rasterize(vertices, faces, cam).triangle_id[0].reshape(-1).numpy()
    return float((ids == hit).mean()), float((hit >= 0).mean())


def test_ids_agree_with_embree_on_ict_face():
    if not (ICT / "FaceXModel" / "generic_neutral_mesh.obj").exists():
        pytest.skip(f"ICT-FaceKit data not found at {ICT}")
    from momoprt_torch import load_model

    m = load_model("ict", path=ICT, identities=0, expressions=0, regions=None)
    v = m.mean
    c = ((v.amin(0) + v.amax(0)) / 2).tolist()
    for cam in (face_camera(256, distance=700.0, field_of_view_mm=360.0, target=c),
                face_camera(200, 160, distance=500.0, field_of_view_mm=250.0, target=c, yaw_degrees=50.0)):
        agree, coverage = _embree_agreement(v, m.faces, cam)
        assert coverage > 0.2
        assert agree >= 0.995


def test_ids_agree_with_embree_on_a_sphere():
    v, f = sphere(4, radius=50.0)
    v = v.float()
    agree, coverage = _embree_agreement(v, f, face_camera(128, distance=200.0, field_of_view_mm=120.0))
    assert coverage > 0.3 and agree >= 0.995


def test_random_scenes_of_every_size_match_reference():
    # tiny to mid images, perspective and orthographic, random near planes, big and small triangles,
    # some crossing the near plane
    for seed in range(24):
        g = torch.Generator().manual_seed(100 + seed)
        w, h = (int(x) for x in torch.randint(1, 48, (2,), generator=g))
        v = torch.randn(24, 3, generator=g, dtype=D) * float(torch.rand(1, generator=g) * 60 + 1)
        f = torch.unique(torch.sort(torch.randint(0, 24, (40, 3), generator=g), 1).values, dim=0)
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2])]  # no duplicated faces: no exact z-fights
        ortho = seed % 4 == 3
        cam = face_camera(w, h, distance=float(torch.rand(1, generator=g) * 150 + 5),
                          field_of_view_mm=float(torch.rand(1, generator=g) * 100 + 5), dtype=D,
                          orthographic=ortho, yaw_degrees=float(torch.rand(1, generator=g) * 90),
                          near=0.0 if ortho else 0.5)
        a = rasterize(v, f, cam, cull_backfaces=seed % 2 == 0)
        b = rasterize_reference(v, f, cam, cull_backfaces=seed % 2 == 0)
        # where two triangles intersect, depths within the 1/256 px snap of each other may resolve
        # either way (the reference interpolates depth over snapped vertices)
        diff = a.triangle_id != b.triangle_id
        assert int(diff.sum()) <= 2, seed
        assert torch.allclose(a.depth[diff], b.depth[diff], rtol=1e-3), seed
        assert torch.allclose(a.bary[~diff], b.bary[~diff], atol=1e-6), seed


def _two_heads_rasterized(seed: int):
    """``(model, generator, vertices, fragments)``: two random synthetic heads (float64, vertices needing
    gradients) rasterized at 24 px, for the interpolation tests."""
    from momoprt_torch import load_model
    from momoprt_torch.rendering import face_camera

    model = load_model("synthetic", resolution=16, dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    verts = model(0.5 * torch.randn(2, model.num_shape, generator=gen, dtype=torch.float64),
                  torch.zeros(2, model.num_expression, dtype=torch.float64)).requires_grad_(True)
    frags = rasterize(verts, model.faces,
                      face_camera(24, distance=600.0, field_of_view_mm=260.0, dtype=torch.float64))
    return model, gen, verts, frags


@pytest.mark.parametrize("channels", [5, 81])
@pytest.mark.parametrize("path", ["embedding_bag", "one chunk", "many chunks"])
def test_interpolate_pixels_matches_explicit_gather_with_gradients(channels, path, monkeypatch):
    """Both backward paths of the fused embedding_bag (its own, and the scatter-add one for narrow
    attributes, in one pixel chunk or in many) against the obvious per-corner gather, batched and shared,
    float64, gradients to the attributes and (through the barycentrics) to the vertices."""
    from momoprt_torch.rendering import interpolate_pixels, interpolation

    monkeypatch.setattr(interpolation, "NARROW_CHANNELS", 0 if path == "embedding_bag" else 1000)
    if path == "many chunks":  # 7 pixels per chunk: chunk boundaries everywhere, a ragged last one
        monkeypatch.setattr(interpolation, "_CHUNK_ELEMENTS", 7 * 3 * channels)
    _, gen, verts, frags = _two_heads_rasterized(0)
    for attrs in (torch.randn(2, verts.shape[1], channels, generator=gen, dtype=torch.float64),
                  torch.randn(verts.shape[1], channels, generator=gen, dtype=torch.float64)):
        attrs.requires_grad_(True)
        out = interpolate_pixels(attrs, frags)
        if attrs.dim() == 3:
            flat = attrs.reshape(-1, channels)
            pv = frags.pixel_vertices + (frags.pixel_batch * verts.shape[1])[:, None]
        else:
            flat, pv = attrs, frags.pixel_vertices
        ref = sum(flat[pv[:, i]] * frags.pixel_bary[:, i : i + 1] for i in range(3))
        assert out.shape == (frags.pixel_index.numel(), channels)
        torch.testing.assert_close(out, ref)
        w = torch.randn_like(out)
        g = torch.autograd.grad((out * w).sum(), (attrs, verts), retain_graph=True)
        g_ref = torch.autograd.grad((ref * w).sum(), (attrs, verts), retain_graph=True)
        for a, b in zip(g, g_ref):
            torch.testing.assert_close(a, b)


@pytest.mark.parametrize("channels", [3, 81])
def test_interpolate_rows_equals_a_zero_filled_full_attribute(channels):
    """Rows of a vertex subset read through the vertex -> row map give the same pixels and gradients as
    the same rows scattered into a zero (B, V, C) tensor; batched and shared rows, float64."""
    from momoprt_torch.checks import ShapeError
    from momoprt_torch.rendering import interpolate_pixels, interpolate_rows

    model, gen, verts, frags = _two_heads_rasterized(1)
    nv = verts.shape[1]
    index = torch.nonzero(model.region_mask(["face"])).squeeze(1)
    # a subset that leaves some covered pixels with no row, some with all three, some mixed
    touched = torch.isin(frags.pixel_vertices, index).sum(1)
    assert {0, 1, 3} <= set(touched.tolist()) or {0, 2, 3} <= set(touched.tolist())
    for shape in ((2, index.numel(), channels), (index.numel(), channels)):
        rows = torch.randn(*shape, generator=gen, dtype=torch.float64, requires_grad=True)
        out = interpolate_rows(rows, index, nv, frags)
        full = rows.new_zeros(*shape[:-2], nv, channels).index_copy(-2, index, rows)
        ref = interpolate_pixels(full, frags)
        torch.testing.assert_close(out, ref)
        w = torch.randn_like(out)
        g = torch.autograd.grad((out * w).sum(), (rows, verts), retain_graph=True)
        g_ref = torch.autograd.grad((ref * w).sum(), (rows, verts), retain_graph=True)
        for a, b in zip(g, g_ref):
            torch.testing.assert_close(a, b)
    with pytest.raises(ShapeError, match="S = index.numel"):
        interpolate_rows(torch.zeros(3, 2), index, nv, frags)
    with pytest.raises(ShapeError, match=r"vertex ids in \[0, 5\)"):
        interpolate_rows(torch.zeros(index.numel(), 2), index, 5, frags)


def test_barycentrics_of_a_sliver_stay_on_the_triangle(monkeypatch):
    """An edge-on sliver thinner than the 1/256 px snap: its snapped copy covers pixel centres that the exact
    triangle misses by a large fraction of its height, where the unclamped barycentrics reach -1 and beyond
    (a fit's silhouette pixel rendered at -2900 x its albedo). They are clamped to the triangle; an ordinary
    triangle's slightly negative edge coordinates are left alone."""
    from momoprt_torch.rendering import interpolate_pixels
    from momoprt_torch.rendering import rasterizer as rz

    cam = Camera(torch.ones(1, 2), torch.zeros(1, 2), torch.eye(3)[None], torch.zeros(1, 3), 32, 16, True,
                 0.0)
    # screen = world x, y (orthographic, unit focal); the sliver lies 0.0015-0.003 px below the row of centres
    verts = torch.tensor([[[10.0, 5.5015, 5.0], [20.0, 5.5015, 5.0], [15.0, 5.503, 5.0]]])
    covered = []
    for faces in (torch.tensor([[0, 1, 2]]), torch.tensor([[0, 2, 1]])):
        frags = rasterize(verts, faces, cam)
        if frags.num_covered:
            covered.append(frags)
            b = frags.pixel_bary
            assert bool(((b >= 0) & (b <= 1)).all()) and torch.allclose(b.sum(1), torch.ones(len(b)))
            colour = interpolate_pixels(torch.tensor([[0.5], [0.5], [0.5]]), frags)
            assert torch.allclose(colour, torch.full_like(colour, 0.5))
            monkeypatch.setattr(rz, "BARY_SLACK", float("inf"))  # without the bound: the explosion
            raw = rasterize(verts, faces, cam).pixel_bary
            monkeypatch.undo()
            assert float(raw.min()) < -0.5
    assert covered, "the snapped sliver covers no pixel centre in either winding: the test lost its case"
    # an ordinary triangle keeps its unclamped values (some centres just outside get small negatives)
    big = torch.tensor([[[2.3, 1.2, 5.0], [29.7, 3.1, 5.0], [14.1, 14.9, 5.0]]])
    frags = rasterize(big, torch.tensor([[0, 1, 2]]), cam)
    assert frags.num_covered > 100 and float(frags.pixel_bary.min()) > -rz.BARY_SLACK
