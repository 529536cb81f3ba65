import pytest
import torch

from momoprt_torch.checks import ShapeError
from momoprt_torch.mesh import triangle_areas, vertex_normals


def _tetra(dtype=torch.float64):
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=dtype)
    f = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


def test_outward_unit_normals_and_known_value():
    v, f = _tetra()
    n = vertex_normals(v, f)
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(4, dtype=torch.float64))
    c = v.mean(0)
    assert ((n * (v - c)).sum(-1) > 0).all()
    # known values, worked by hand: the origin sums the three axis faces (-x, -y, -z, area 1/2 each) to
    # -(1, 1, 1)/sqrt(3); vertex (1, 0, 0) sums -z/2 - y/2 and the slanted face's (1, 1, 1)/2 (area
    # sqrt(3)/2 times its unit normal) to (1/2, 0, 0), i.e. +x, which only area weighting gives (angle or
    # uniform weighting would tilt it toward the slanted face)
    s = 3 ** -0.5
    expected = torch.tensor([[-s, -s, -s], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(n, expected)
    torch.testing.assert_close(triangle_areas(v, f)[3], torch.tensor(3 ** 0.5 / 2, dtype=torch.float64))


def test_degenerate_triangles_and_isolated_vertices_stay_finite():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 2, 2], [5, 5, 5]], dtype=torch.float64,
                     requires_grad=True)
    # triangle 1 is zero-area (repeated vertex), triangle 2 is collinear; vertex 4 is isolated
    f = torch.tensor([[0, 1, 2], [3, 3, 1], [0, 1, 1]])
    n = vertex_normals(v, f)
    assert torch.isfinite(n).all()
    torch.testing.assert_close(n[4], torch.tensor([0.0, 0, 1], dtype=torch.float64))
    n.sum().backward()
    assert torch.isfinite(v.grad).all()
    a = triangle_areas(v, f)
    a.sum().backward()
    assert torch.isfinite(v.grad).all()


def test_gradcheck_and_batches():
    v, f = _tetra()
    v = (v + 0.1 * torch.randn(2, 4, 3, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: vertex_normals(x, f), (v,))
    n = vertex_normals(v.detach().float(), f)
    assert n.shape == (2, 4, 3) and n.dtype == torch.float32
    torch.testing.assert_close(n[1], vertex_normals(v.detach()[1].float(), f))


def test_bad_input():
    v, f = _tetra()
    with pytest.raises(ShapeError, match=r"\(\*, 3\)"):
        vertex_normals(v, f[:, :2])
    with pytest.raises(ShapeError, match="indices in"):
        vertex_normals(v, f + 10)
    with pytest.raises(TypeError, match="int64"):
        vertex_normals(v, f.float())
