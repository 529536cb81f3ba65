import math

import numpy as np
import pytest
import torch

from momoprt_torch.checks import ShapeError
from momoprt_torch.prt import sampling
from momoprt_torch.prt.bake import sh_rotations_np
from momoprt_torch.sh import sh_basis, sh_rotation_matrix


def _unit(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return d / d.norm(dim=-1, keepdim=True)


def test_hash_uniform_is_deterministic_in_range_and_index_based():
    u = sampling.hash_uniform(3, np.arange(10000))
    assert u.dtype == np.float64 and u.min() >= 0 and u.max() < 1
    assert abs(u.mean() - 0.5) < 0.01 and abs(u.var() - 1 / 12) < 0.005
    # the value of an index does not depend on which other indices are asked for
    np.testing.assert_array_equal(sampling.hash_uniform(3, np.array([17, 5])), u[[17, 5]])
    assert not np.array_equal(sampling.hash_uniform(4, np.arange(10)), u[:10])
    assert not np.array_equal(sampling.hash_uniform(3, np.arange(10), stream=1), u[:10])


def test_sample_seed_depends_on_seed_and_index_only():
    assert sampling.sample_seed(0, 5) == sampling.sample_seed(0, 5)
    seeds = {sampling.sample_seed(s, i) for s in range(3) for i in range(100)}
    assert len(seeds) == 300 and all(0 <= s < 2**62 for s in seeds)
    with pytest.raises(ValueError, match="seed"):
        sampling.sample_seed(-1, 0)


@pytest.mark.parametrize("n", [1, 7, 256, 1000])
def test_cosine_lattice_integrates_cosine_moments(n):
    d = sampling.cosine_hemisphere_lattice(n)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert (d[:, 2] > 0).all()
    if n >= 256:
        # pdf cos/pi: E[z] = 2/3, E[x] = E[y] = 0
        assert abs(d[:, 2].mean() - 2 / 3) < 2e-3
        assert abs(d[:, 0].mean()) < 5e-3 and abs(d[:, 1].mean()) < 5e-3


def test_uniform_lattice_is_area_uniform():
    d = sampling.uniform_hemisphere_lattice(4096)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert (d[:, 2] > 0).all()
    assert abs(d[:, 2].mean() - 0.5) < 1e-9  # midpoint rule in z is exact for linear functions
    assert abs((d[:, 2] ** 2).mean() - 1 / 3) < 1e-6


def test_bad_lattice_sizes_raise():
    with pytest.raises(ValueError, match="num_rays"):
        sampling.fibonacci_lattice(0)
    with pytest.raises(ValueError, match="kind"):
        sampling.local_directions(8, "tensor")


def test_tangent_frames_orthonormal_right_handed_including_poles_and_grazing():
    n = torch.cat([_unit(500), torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [1, 0, 0], [0, 1e-9, -1]])])
    n = n / n.norm(dim=-1, keepdim=True)
    f = sampling.tangent_frames(n)
    eye = torch.eye(3, dtype=torch.float64).expand(len(n), 3, 3)
    torch.testing.assert_close(f.transpose(1, 2) @ f, eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(f), torch.ones(len(n), dtype=torch.float64), atol=1e-12,
                               rtol=0)
    torch.testing.assert_close(f[:, :, 2], n)
    with pytest.raises(ShapeError):
        sampling.tangent_frames(torch.zeros(4, 2, dtype=torch.float64))


def test_vertex_rotations_follow_the_vertex_index_not_the_row():
    n = _unit(20)
    idx = torch.arange(100, 120)
    r = sampling.vertex_rotations(n, 7, idx)
    torch.testing.assert_close(r[:, :, 2], n)
    r_sub = sampling.vertex_rotations(n[5:9], 7, idx[5:9])
    torch.testing.assert_close(r_sub, r[5:9], atol=0, rtol=0)
    assert not torch.allclose(sampling.vertex_rotations(n, 8, idx), r)


@pytest.mark.parametrize("bands", [1, 2, 3, 4, 5])
def test_sh_rotations_match_the_shared_rotation_and_rotate_the_basis(bands):
    n = _unit(30, seed=1)
    r = sampling.vertex_rotations(n, 0, torch.arange(30))
    m = torch.from_numpy(sh_rotations_np(r.numpy(), bands))
    torch.testing.assert_close(m, sh_rotation_matrix(r, bands), atol=1e-12, rtol=0)
    w = _unit(9, seed=2)
    y_rw = sh_basis(torch.einsum("vij,sj->vsi", r, w), bands)
    torch.testing.assert_close(y_rw, torch.einsum("vkj,sj->vsk", m, sh_basis(w, bands)), atol=1e-12, rtol=0)
    assert math.isclose(float(torch.linalg.det(m[0])), 1.0, abs_tol=1e-9)


@pytest.mark.parametrize("bands", [1, 2, 3, 4, 6])
def test_numpy_sh_basis_equals_the_shared_torch_basis(bands):
    from momoprt_torch.prt.trace import sh_basis_np

    d = torch.cat([_unit(300, seed=3),
                   torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [1, 0, 0]], dtype=torch.float64)])
    np.testing.assert_allclose(sh_basis_np(d.numpy(), bands), sh_basis(d, bands).numpy(), atol=1e-14, rtol=0)
    assert sh_basis_np(d.numpy().reshape(3, 101, 3), bands).shape == (3, 101, bands * bands)


def test_numpy_vertex_normals_equal_the_shared_ones_including_degenerate_and_isolated():
    import trimesh

    from momoprt_torch.mesh import vertex_normals
    from momoprt_torch.prt.bake import vertex_normals_np

    s = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=20, minor_sections=10)
    v = torch.cat([torch.tensor(s.vertices) * 90,
                   torch.tensor([[500.0, 0, 0], [0, 500.0, 0]], dtype=torch.float64)])
    f = torch.cat([torch.tensor(s.faces), torch.tensor([[0, 0, 1], [3, 3, 3]])])  # degenerate triangles
    np.testing.assert_allclose(vertex_normals_np(v.numpy(), f.numpy()), vertex_normals(v, f).numpy(),
                               atol=1e-12, rtol=0)
    assert vertex_normals_np(v.numpy(), f.numpy())[-1].tolist() == [0.0, 0.0, 1.0]  # isolated vertex


def test_single_threaded_blas_limits_and_restores_openblas():
    from momoprt_torch.prt import trace

    controls = trace._openblas_controls()
    if not controls:
        pytest.skip("no OpenBLAS loaded by numpy here (another BLAS): nothing to limit")
    get = controls[0][0]
    before = int(get())
    with trace.single_threaded_blas():
        assert int(get()) == 1
        a = np.random.default_rng(0).standard_normal((300, 300))
        np.testing.assert_allclose(a @ np.eye(300), a)
    assert int(get()) == before
