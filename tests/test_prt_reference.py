"""The fast embree bake against the slow, obvious reference (plain Monte Carlo, own ray-triangle test)."""

import numpy as np
import pytest
import torch
import trimesh

from momoprt_torch import load_model
from momoprt_torch.prt import bake_transfer, reference_bake, trace
from momoprt_torch.prt.reference import ray_triangle_any_hit


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # The reference is made of many small torch kernels; on a shared, busy 2-core machine OpenMP
    # barriers make them up to 20x slower with 2 threads than with 1.
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _z_scores(fast, ref):
    return (fast.double() - ref["transfer"]) / (ref["transfer_stderr"] + 1e-9)


def _assert_statistically_equal(fast, ref):
    """Every entry within 5 standard errors (plus the lattice error where the reference has no noise,
    e.g. a fully blocked direction set), and z-scores of the noisy entries distributed like N(0, 1)."""
    diff = (fast.double() - ref["transfer"]).abs()
    assert bool((diff <= 5 * ref["transfer_stderr"]
                 + 3e-3).all()), float((diff - 5 * ref["transfer_stderr"]).max())
    noisy = ref["transfer_stderr"] > 1e-3
    assert int(noisy.sum()) > 10
    z = _z_scores(fast, ref)[noisy]
    assert float(z.pow(2).mean().sqrt()) < 1.6


def test_moller_trumbore_agrees_with_embree():
    s = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=16, minor_sections=8)
    v, f = torch.tensor(s.vertices), torch.tensor(s.faces)
    g = torch.Generator().manual_seed(0)
    o = torch.rand(4000, 3, generator=g, dtype=torch.float64) * 3 - 1.5
    d = torch.nn.functional.normalize(torch.randn(4000, 3, generator=g, dtype=torch.float64), dim=-1)
    ref = ray_triangle_any_hit(o, d, v[f])
    scene = trace.build_scene(v.numpy().astype(np.float32), f.numpy().astype(np.int32))
    fast = trace.occluded(scene, o.numpy().astype(np.float32), d.numpy().astype(np.float32))
    assert 0.2 < float(ref.double().mean()) < 0.8
    assert float((torch.from_numpy(fast) == ref).double().mean()) > 0.999


@pytest.mark.parametrize("kind", ["vector", "matrix"])
def test_fast_bake_matches_reference_on_a_face(kind):
    model = load_model("synthetic", resolution=16)
    v = model(torch.zeros(1, 1), torch.full((1, 8), 2.0))[0].double()  # a strong expression: deep folds
    f = model.faces
    fast_all = bake_transfer(v, f, kind=kind, num_rays=2048, progress=False)
    worst = torch.argsort(fast_all.ao)[:8]  # the most shadowed vertices: where the integrals differ
    assert float(fast_all.ao[worst].max()) < 0.97, fast_all.ao[worst]
    ref = reference_bake(v, f, kind=kind, num_rays=2048, vertex_index=worst, seed=1)
    _assert_statistically_equal(fast_all.transfer[worst], ref)
    za = (fast_all.ao[worst].double() - ref["ao"]) / ref["ao_stderr"]
    assert float(za.abs().max()) < 4.5


def test_fast_bake_matches_reference_on_an_open_mesh_with_boundary():
    # a half-open box corner: floor and two walls, with boundary vertices on the open edges
    g = torch.linspace(0, 1, 5, dtype=torch.float64)
    yy, xx = torch.meshgrid(g, g, indexing="ij")
    zeros = torch.zeros_like(xx)
    floor = torch.stack([xx, yy, zeros], -1).reshape(-1, 3)
    wall_x = torch.stack([zeros, xx, yy], -1).reshape(-1, 3)
    wall_y = torch.stack([xx, zeros, yy], -1).reshape(-1, 3)
    v = torch.cat([floor, wall_x, wall_y])
    idx = torch.arange(25).reshape(5, 5)
    q = torch.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 4)
    tri = torch.cat([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    f = torch.cat([tri, tri + 25, tri + 50])
    n = torch.zeros_like(v)
    n[:25, 2] = 1
    n[25:50, 0] = 1
    n[50:, 1] = 1
    probe = torch.tensor([6, 12, 24, 14, 47, 37, 62])  # inner and boundary vertices (24, 14, 47)
    fast = bake_transfer(v, f, n, num_rays=4096, vertex_mask=probe, progress=False)
    ref = reference_bake(v, f, n, num_rays=4096, vertex_index=probe, seed=2)
    _assert_statistically_equal(fast.transfer, ref)
    assert bool((fast.ao < 1).all())
