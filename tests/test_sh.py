import math

import pytest
import torch

from momoprt_torch import sh
from momoprt_torch.checks import ShapeError


def _unit(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=dtype)
    return d / d.norm(dim=-1, keepdim=True)


def test_bands_0_to_2_match_the_stated_polynomials():
    d = _unit(50)
    x, y, z = d.unbind(-1)
    want = torch.stack([
        torch.full_like(x, 0.282095), 0.488603 * y, 0.488603 * z, 0.488603 * x,
        1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1), 1.092548 * x * z,
        0.546274 * (x * x - y * y),
    ], -1)
    torch.testing.assert_close(sh.sh_basis(d, 3), want, atol=2e-6, rtol=0)


@pytest.mark.parametrize("bands", [1, 3, 5, 7])
def test_orthonormal_by_quadrature(bands):
    dirs, w = sh.sphere_quadrature(bands + 1, torch.float64)
    y = sh.sh_basis(dirs, bands)
    gram = (y * w[:, None]).T @ y
    torch.testing.assert_close(gram, torch.eye(bands * bands, dtype=torch.float64), atol=1e-6, rtol=0)


def test_lambert_coefficients_against_numeric_integration():
    # A_l = 2 pi * integral_0^1 max(0, t) P_l(t) dt for the zonal clamped cosine.
    import numpy as np

    t, w = np.polynomial.legendre.leggauss(400)
    t, w = (t + 1) / 2, w / 2  # integrate over [0, 1] exactly for the polynomial part
    for l in range(8):
        p = np.polynomial.legendre.Legendre.basis(l)(t)
        numeric = 2 * math.pi * float((w * t * p).sum())
        assert sh.lambert_band(l) == pytest.approx(numeric, abs=1e-10)
    assert sh.lambert_band(0) == pytest.approx(math.pi)
    assert sh.lambert_band(1) == pytest.approx(2 * math.pi / 3)
    assert sh.lambert_band(2) == pytest.approx(math.pi / 4)
    assert sh.lambert_coefficients(3).shape == (9,)


def test_irradiance_of_a_directional_light_matches_band_limited_cosine():
    # With many bands the band-limited delta light converges to intensity * pi * max(0, n.d).
    d = torch.tensor([0.3, 0.5, 0.8], dtype=torch.float64)
    d = d / d.norm()
    light = sh.directional_light(d, bands=12, dtype=torch.float64)
    n = _unit(200, 1)
    e = sh.irradiance(n, light)[:, 0]
    want = math.pi * (n @ d).clamp_min(0)
    assert (e - want).abs().max() < 0.08 * math.pi


def test_ambient_light_shows_albedo():
    light = sh.ambient_light(3, dtype=torch.float64)
    e = sh.irradiance(_unit(10), light)
    torch.testing.assert_close(e / math.pi, torch.ones(10, 3, dtype=torch.float64))


@pytest.mark.parametrize("bands", [3, 5])
def test_rotation_preserves_band_energy_and_matches_rotated_function(bands):
    g = torch.Generator().manual_seed(3)
    q, _ = torch.linalg.qr(torch.randn(4, 3, 3, generator=g, dtype=torch.float64))
    q = q * torch.det(q)[:, None, None].sign()  # proper rotations
    c = torch.randn(bands * bands, 3, generator=g, dtype=torch.float64)
    rotated = sh.rotate_sh(c, q)
    for l in range(bands):
        s = slice(l * l, (l + 1) ** 2)
        torch.testing.assert_close(rotated[:, s].pow(2).sum(1), c[s].pow(2).sum(0).expand(4, 3))
    dirs = _unit(64, 5)
    for b in range(4):
        f_rot = sh.sh_basis(dirs, bands) @ rotated[b]
        f_ref = sh.sh_basis(dirs @ q[b], bands) @ c  # f(R^T w)
        torch.testing.assert_close(f_rot, f_ref, atol=1e-9, rtol=0)


def test_rotation_is_differentiable():
    r = torch.linalg.matrix_exp(torch.tensor([[0.0, -0.3, 0.2], [0.3, 0.0, -0.1], [-0.2, 0.1, 0.0]],
                                             dtype=torch.float64)).requires_grad_()
    c = torch.randn(9, 3, dtype=torch.float64)
    sh.rotate_sh(c, r).sum().backward()
    assert torch.isfinite(r.grad).all()


def test_envmap_projection_of_a_known_function():
    # f(w) = 1 + 2 y + 0.5 (x z): exactly representable in 3 bands.
    h, w = 64, 128
    d = sh.envmap_directions(h, w, torch.float64)
    f = 1 + 2 * d[..., 1] + 0.5 * d[..., 0] * d[..., 2]
    coeffs = sh.project_envmap(torch.stack([f, 2 * f, f], -1), 3)
    want = torch.zeros(9, dtype=torch.float64)
    want[0] = math.sqrt(4 * math.pi)
    want[1] = 2 / 0.4886025119029199
    want[7] = 0.5 / 1.0925484305920792
    torch.testing.assert_close(coeffs[:, 0], want, atol=5e-3, rtol=0)
    torch.testing.assert_close(coeffs[:, 1], 2 * want, atol=1e-2, rtol=0)
    assert float(sh.envmap_solid_angles(h, w, torch.float64).sum()) == pytest.approx(4 * math.pi)
    # and back to an env map
    back = sh.sh_to_envmap(coeffs, h, w)
    assert (back[..., 0] - f).abs().max() < 0.02


def test_envmap_file_roundtrip(tmp_path):
    from momoprt_torch.io import write_image

    light = sh.side_light(3, dtype=torch.float64)
    env = sh.sh_to_envmap(light, 64, 128).float()
    path = write_image(tmp_path / "env.exr", env)
    coeffs = sh.project_envmap_file(path, 3, dtype=torch.float64)
    torch.testing.assert_close(coeffs, light, atol=2e-2, rtol=0)  # half-float EXR + pixel quadrature


def test_project_samples_and_function_agree():
    fn = lambda d: torch.exp(d[:, 2])
    c1 = sh.project_function(fn, 4)
    dirs = sh.fibonacci_sphere(20000, torch.float64)
    c2 = sh.project_samples(dirs, fn(dirs), 4)
    torch.testing.assert_close(c1, c2, atol=2e-3, rtol=0)


def test_gradients_finite_at_poles():
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64,
                     requires_grad=True)
    sh.sh_basis(d, 5).sum().backward()
    assert torch.isfinite(d.grad).all()


def test_float32_and_batches():
    d = _unit(7, dtype=torch.float32).reshape(7, 1, 3).expand(7, 2, 3)
    y = sh.sh_basis(d, 4)
    assert y.shape == (7, 2, 16) and y.dtype == torch.float32
    light = sh.random_light(torch.Generator().manual_seed(0), batch=2)
    assert light.shape == (2, 9, 3)
    e = sh.irradiance(torch.nn.functional.normalize(torch.randn(2, 5, 3), dim=-1), light)
    assert e.shape == (2, 5, 3) and torch.isfinite(e).all()


def test_presets_and_bad_input():
    for name in ("ambient", "side", "directional", "random"):
        assert sh.light_preset(name, bands=3).shape == (9, 3)
    with pytest.raises(ValueError, match="expected one of"):
        sh.light_preset("sunset")
    with pytest.raises(ShapeError, match=r"\(\.\.\., 3\)"):
        sh.sh_basis(torch.zeros(4, 2), 3)
    with pytest.raises(ShapeError, match="perfect square"):
        sh.irradiance(torch.zeros(4, 3), torch.zeros(8, 3))
    with pytest.raises(ValueError, match="positive int"):
        sh.sh_basis(torch.zeros(4, 3), 0)
    with pytest.raises(ValueError, match="finite"):
        sh.project_samples(_unit(3), torch.tensor([1.0, float("nan"), 0.0], dtype=torch.float64), 2)
