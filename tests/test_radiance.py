import pytest
import torch

from momoprt_torch import sh
from momoprt_torch.checks import ShapeError
from momoprt_torch.radiance import (
    cosine_lobe,
    lambertian_radiance,
    transfer_dim,
    transfer_irradiance,
    unshadowed_transfer,
    vecmat,
)


def _normals(b, v, dtype=torch.float64):
    n = torch.randn(b, v, 3, dtype=dtype, generator=torch.Generator().manual_seed(0))
    return n / n.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("kind", ["vector", "matrix"])
@pytest.mark.parametrize("bands", [2, 3, 4])
def test_unshadowed_transfer_reproduces_local_model(kind, bands):
    n = _normals(2, 11)
    light = sh.random_light(torch.Generator().manual_seed(1), batch=2, bands=bands, dtype=torch.float64)
    t = unshadowed_transfer(n, bands, kind)
    e = transfer_irradiance(t, light, kind, normals=n)
    torch.testing.assert_close(e, sh.irradiance(n, light))
    assert transfer_dim(bands, kind) == (bands**2 if kind == "vector" else bands**4)


def test_matrix_equals_naive_contraction_and_gradcheck():
    n = _normals(1, 5)
    t = torch.randn(1, 5, 9, 9, dtype=torch.float64, requires_grad=True)
    light = torch.randn(9, 3, dtype=torch.float64, requires_grad=True)
    e = transfer_irradiance(t, light, "matrix", normals=n)
    lobe = sh.sh_basis(n, 3) * sh.lambert_coefficients(3, torch.float64)
    naive = torch.einsum("bvj,bvjk,kc->bvc", lobe, t, light)
    torch.testing.assert_close(e, naive)
    assert torch.autograd.gradcheck(lambda a, b: transfer_irradiance(a, b, "matrix", normals=n), (t, light))


def test_bad_input():
    n = _normals(1, 4)
    with pytest.raises(ValueError, match="kind"):
        transfer_irradiance(torch.zeros(1, 4, 9), torch.zeros(9, 3), "tensor")
    with pytest.raises(ValueError, match="kind"):  # the normals where the kind goes
        transfer_irradiance(torch.zeros(1, 4, 9, 9), torch.zeros(9, 3), n, "matrix")
    with pytest.raises(ValueError, match="normals"):
        transfer_irradiance(torch.zeros(1, 4, 9, 9), torch.zeros(9, 3), "matrix")
    with pytest.raises(ShapeError, match="transfer"):
        transfer_irradiance(torch.zeros(1, 4, 4), torch.zeros(9, 3), "vector")
    with pytest.raises(ShapeError, match="RGB"):
        lambertian_radiance(torch.zeros(4, 2), torch.zeros(4, 3))
    assert lambertian_radiance(torch.ones(4, 3), torch.full((4, 3), torch.pi)).allclose(torch.ones(4, 3))


def test_kind_is_inferred_and_the_lobe_is_the_unshadowed_transfer():
    n = _normals(2, 5)
    light = torch.randn(9, 3, dtype=torch.float64)
    lobe = cosine_lobe(n, 3)
    torch.testing.assert_close(lobe, unshadowed_transfer(n, 3, "vector"))
    eye = unshadowed_transfer(n, 3, "matrix")
    torch.testing.assert_close(transfer_irradiance(lobe, light), sh.irradiance(n, light))
    torch.testing.assert_close(transfer_irradiance(eye, light, normals=n), sh.irradiance(n, light))
    # light and normals follow the transfer's dtype
    torch.testing.assert_close(transfer_irradiance(lobe, light.float()), sh.irradiance(n, light))


def test_vecmat_matches_matmul_in_values_and_gradients_with_broadcasting():
    """The custom backward against autograd's own through matmul (float64 gradcheck and a comparison),
    a lobe shared across a batch of matrices, and a clear error on mismatched K."""
    g = torch.Generator().manual_seed(0)
    v = torch.randn(5, 9, dtype=torch.float64, generator=g, requires_grad=True)
    m = torch.randn(2, 5, 9, 3, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(vecmat, (v, m))
    out = vecmat(v, m)
    ref = (v.unsqueeze(-2) @ m).squeeze(-2)
    assert out.shape == (2, 5, 3)
    torch.testing.assert_close(out, ref)
    w = torch.randn_like(out)
    grads = torch.autograd.grad((out * w).sum(), (v, m))
    for a, b in zip(grads, torch.autograd.grad((ref * w).sum(), (v, m))):
        torch.testing.assert_close(a, b)
    # only one side needing a gradient works too (the lobe of fixed normals, a learnt transfer)
    (gm,) = torch.autograd.grad(vecmat(v.detach(), m).sum(), (m,))
    torch.testing.assert_close(gm, v.detach().unsqueeze(-1).expand(2, 5, 9, 3))
    with pytest.raises(ShapeError, match="same K"):
        vecmat(torch.zeros(5, 4), torch.zeros(5, 9, 3))
