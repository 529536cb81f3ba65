"""Real spherical harmonics (any number of bands), Lambertian convolution, projection, rotation, presets.

Conventions (every module of the package relies on them):

* Index ``k = l (l + 1) + m`` for band ``l >= 0`` and ``-l <= m <= l``; ``bands`` bands hold
  ``K = bands**2`` coefficients.
* Real SH without the Condon-Shortley phase, polar axis ``z``. For bands 0..2 exactly::

      Y_0 = 0.282095
      Y_1 = 0.488603 y    Y_2 = 0.488603 z    Y_3 = 0.488603 x
      Y_4 = 1.092548 xy   Y_5 = 1.092548 yz   Y_6 = 0.315392 (3 z^2 - 1)
      Y_7 = 1.092548 xz   Y_8 = 0.546274 (x^2 - y^2)

* Light coefficients ``l`` have shape ``(..., K, 3)`` (RGB) and describe radiance
  ``L(w) = sum_k l_k Y_k(w)``.
* Unshadowed irradiance at normal ``n``: ``E(n) = sum_k A_l(k) Y_k(n) l_k`` with the clamped-cosine
  kernel ``A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4`` (general formula in :func:`lambert_band`).
* A Lambertian surface shows ``albedo / pi * E``. The ambient preset of radiance 1 therefore shows
  exactly the albedo.
* Model space: millimetres, ``y`` up, the face looks along ``+z``.

Everything here is differentiable where the math is and works for float32 and float64 on any device.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache, lru_cache

import numpy as np
import torch

from .checks import ShapeError, check_finite, check_shape
from .io import read_image

__all__ = [
    "ambient_light",
    "bands_from_coeffs",
    "directional_light",
    "envmap_directions",
    "envmap_solid_angles",
    "fibonacci_sphere",
    "irradiance",
    "lambert_band",
    "lambert_coefficients",
    "light_preset",
    "num_coeffs",
    "project_envmap",
    "project_envmap_file",
    "project_function",
    "project_samples",
    "random_light",
    "rotate_sh",
    "sh_basis",
    "sh_index",
    "sh_rotation_matrix",
    "sh_to_envmap",
    "side_light",
    "sphere_quadrature",
]


def num_coeffs(bands: int) -> int:
    """Number of SH coefficients ``K = bands**2`` for ``bands`` bands (band indices ``0..bands-1``)."""
    if not isinstance(bands, int) or bands < 1:
        raise ValueError(f"bands: expected a positive int, got {bands!r}")
    return bands * bands


def bands_from_coeffs(k: int) -> int:
    """Inverse of :func:`num_coeffs`; raises if ``k`` is not a perfect square."""
    b = int(round(math.sqrt(k)))
    if b * b != k or b < 1:
        raise ShapeError("expected a number of SH coefficients that is a perfect square (1, 4, 9, "
                         f"...), got {k}")
    return b


def sh_index(l: int, m: int) -> int:
    """Flat index ``k = l (l + 1) + m``."""
    if abs(m) > l:
        raise ValueError(f"expected |m| <= l, got l={l}, m={m}")
    return l * (l + 1) + m


@cache
def _normalisation(l: int, m: int) -> float:
    """``K_lm`` (with the sqrt(2) of the real basis folded in for m != 0)."""
    am = abs(m)
    k = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - am) / math.factorial(l + am))
    return k * (math.sqrt(2.0) if m != 0 else 1.0)


def sh_basis(directions: torch.Tensor, bands: int) -> torch.Tensor:
    """Evaluate the real SH basis at directions.

    The basis is written as polynomials in ``x, y, z`` (no ``atan2``/``acos``), so it is smooth and its
    gradients are finite everywhere, including the poles.

    Args:
        directions: unit vectors ``(..., 3)`` (not renormalised here).
        bands: number of bands.

    Returns:
        ``(..., K)`` with ``K = bands**2``, in the ``k = l(l+1)+m`` order.

    Example:
        >>> y = sh_basis(torch.tensor([[0.0, 0.0, 1.0]]), 3)
        >>> round(float(y[0, 2]), 6)
        0.488603
    """
    check_shape(directions, ("...", 3), "directions")
    num_coeffs(bands)
    x, y, z = directions.unbind(-1)
    out: list[torch.Tensor | None] = [None] * (bands * bands)
    # (x + i y)^m = sin^m(theta) (cos m phi + i sin m phi), built incrementally.
    re, im = torch.ones_like(x), torch.zeros_like(x)
    q_mm = torch.ones_like(z)  # Q_m^m = (2m - 1)!!, constant in z
    for m in range(bands):
        if m > 0:
            re, im = re * x - im * y, re * y + im * x
            q_mm = q_mm * (2 * m - 1)
        # Q_l^m(z): associated Legendre P_l^m divided by sin^m(theta), no Condon-Shortley phase.
        q_prev2, q_prev = None, q_mm
        for l in range(m, bands):
            if l == m:
                q = q_mm
            elif l == m + 1:
                q = z * (2 * m + 1) * q_mm
            else:
                q = ((2 * l - 1) * z * q_prev - (l + m - 1) * q_prev2) / (l - m)
            if l > m:
                q_prev2, q_prev = q_prev, q
            if m == 0:
                out[sh_index(l, 0)] = _normalisation(l, 0) * q
            else:
                n = _normalisation(l, m) * q
                out[sh_index(l, m)] = n * re
                out[sh_index(l, -m)] = n * im
    return torch.stack(out, dim=-1)  # type: ignore[arg-type]


def lambert_band(l: int) -> float:
    """Clamped-cosine convolution coefficient ``A_l`` (Ramamoorthi and Hanrahan 2001).

    ``A_0 = pi``, ``A_1 = 2 pi / 3``, ``A_l = 0`` for odd ``l > 1`` and for even ``l``:
    ``A_l = 2 pi (-1)^(l/2 - 1) / ((l + 2)(l - 1)) * l! / (2^l ((l/2)!)^2)``.
    """
    if l == 0:
        return math.pi
    if l == 1:
        return 2.0 * math.pi / 3.0
    if l % 2 == 1:
        return 0.0
    h = l // 2
    return (
        2.0 * math.pi * (-1.0) ** (h - 1) / ((l + 2) * (l - 1))
        * math.factorial(l) / (2.0**l * math.factorial(h) ** 2)
    )


def lambert_coefficients(
    bands: int, dtype: torch.dtype | None = None, device: torch.device | str | None = None
) -> torch.Tensor:
    """``A_l`` repeated per coefficient: ``(K,)``, entry ``k`` holds ``A_l`` of the band of ``k``."""
    num_coeffs(bands)
    vals = [lambert_band(l) for l in range(bands) for _ in range(2 * l + 1)]
    return torch.tensor(vals, dtype=dtype or torch.get_default_dtype(), device=device)


def irradiance(normals: torch.Tensor, light: torch.Tensor) -> torch.Tensor:
    """Unshadowed irradiance ``E(n) = sum_k A_l(k) Y_k(n) l_k`` (the local model).

    Args:
        normals: unit normals ``(..., N, 3)``.
        light: SH light ``(..., K, 3)``; leading dims broadcast against those of ``normals``.

    Returns:
        ``(..., N, 3)`` RGB irradiance (multiply by ``albedo / pi`` for outgoing radiance).
    """
    check_shape(normals, ("...", None, 3), "normals")
    check_shape(light, ("...", None, 3), "light")
    bands = bands_from_coeffs(light.shape[-2])
    # = momoprt_torch.radiance.cosine_lobe, written out: radiance builds on this module, and this is the
    # independent definition its transfer conventions are tested against
    y = sh_basis(normals, bands) * lambert_coefficients(bands, normals.dtype, normals.device)
    return y @ light


def fibonacci_sphere(
    n: int, dtype: torch.dtype | None = None, device: torch.device | str | None = None
) -> torch.Tensor:
    """``n`` near-uniform unit directions on the sphere (spherical Fibonacci lattice), ``(n, 3)``."""
    if n < 1:
        raise ValueError(f"n: expected a positive number of directions, got {n}")
    dtype = dtype or torch.get_default_dtype()
    i = torch.arange(n, dtype=torch.float64, device=device) + 0.5
    z = 1.0 - 2.0 * i / n
    r = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    phi = i * (math.pi * (3.0 - math.sqrt(5.0)))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1).to(dtype)


def sphere_quadrature(
    n_theta: int, dtype: torch.dtype | None = None, device: torch.device | str | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Legendre (in ``cos theta``) x uniform (in ``phi``) quadrature on the sphere.

    Exact for polynomials of degree below ``2 n_theta`` (so for products of SH up to band
    ``n_theta - 1``). Uses ``2 n_theta`` azimuth samples.

    Returns:
        directions ``(n_theta * 2 n_theta, 3)`` and weights summing to ``4 pi``.
    """
    dtype = dtype or torch.get_default_dtype()
    nodes, w = np.polynomial.legendre.leggauss(n_theta)
    n_phi = 2 * n_theta
    phi = (np.arange(n_phi) + 0.5) * (2 * np.pi / n_phi)
    z = nodes[:, None].repeat(n_phi, 1)
    r = np.sqrt(1.0 - z**2)
    dirs = np.stack([r * np.cos(phi)[None], r * np.sin(phi)[None], z], -1).reshape(-1, 3)
    weights = (w[:, None] * (2 * np.pi / n_phi)).repeat(n_phi, 1).reshape(-1)
    return (
        torch.as_tensor(dirs, dtype=dtype, device=device),
        torch.as_tensor(weights, dtype=dtype, device=device),
    )


def project_samples(
    directions: torch.Tensor, values: torch.Tensor, bands: int, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Project sampled values of a spherical function onto SH: ``c_k = sum_s w_s f(d_s) Y_k(d_s)``.

    Args:
        directions: ``(S, 3)`` unit directions.
        values: ``(S,)`` or ``(S, C)`` samples.
        bands: number of bands.
        weights: ``(S,)`` quadrature weights (solid angles); default ``4 pi / S`` (uniform samples).

    Returns:
        ``(K,)`` or ``(K, C)`` coefficients.
    """
    sizes = check_shape(directions, ("S", 3), "directions")
    if values.dim() not in (1, 2) or values.shape[0] != sizes["S"]:
        raise ShapeError(f"values: expected shape (S,) or (S, C) with S={sizes['S']}, got "
                         f"{tuple(values.shape)}")
    check_finite(values, "values")
    if weights is None:
        weights = torch.full((sizes["S"],), 4.0 * math.pi / sizes["S"], dtype=directions.dtype,
                             device=directions.device)
    check_shape(weights, ("S",), "weights", sizes)
    y = sh_basis(directions, bands) * weights[:, None]
    return y.transpose(0, 1) @ values


def project_function(
    fn: Callable[[torch.Tensor], torch.Tensor],
    bands: int,
    n_theta: int = 64,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Project ``fn(directions (S, 3)) -> (S,) or (S, C)`` onto SH by Gauss-Legendre quadrature."""
    dirs, w = sphere_quadrature(max(n_theta, bands), dtype, device)
    return project_samples(dirs, fn(dirs), bands, w)


def envmap_directions(
    height: int, width: int, dtype: torch.dtype | None = None, device: torch.device | str | None = None
) -> torch.Tensor:
    """Directions of the pixel centres of a lat-long (equirectangular) map, ``(H, W, 3)``.

    Row ``v`` has polar angle ``theta = pi (v + 0.5) / H`` from ``+y`` (up); column ``u`` has azimuth
    ``phi = 2 pi (u + 0.5) / W - pi`` around ``y``; the direction is
    ``(sin theta sin phi, cos theta, sin theta cos phi)``, so the image centre looks along ``+z``
    (toward the viewer of a face in model space) and the top row is the sky.
    """
    dtype = dtype or torch.get_default_dtype()
    theta = (torch.arange(height, dtype=torch.float64, device=device) + 0.5) * (math.pi / height)
    phi = (torch.arange(width, dtype=torch.float64, device=device) + 0.5) * (2 * math.pi / width) - math.pi
    st, ct = torch.sin(theta)[:, None], torch.cos(theta)[:, None]
    d = torch.stack(
        [st * torch.sin(phi)[None], ct.expand(height, width), st * torch.cos(phi)[None]], dim=-1
    )
    return d.to(dtype)


def envmap_solid_angles(
    height: int, width: int, dtype: torch.dtype | None = None, device: torch.device | str | None = None
) -> torch.Tensor:
    """Exact solid angle of every lat-long pixel, ``(H, W)``; sums to ``4 pi``."""
    dtype = dtype or torch.get_default_dtype()
    edges = torch.arange(height + 1, dtype=torch.float64, device=device) * (math.pi / height)
    band = torch.cos(edges[:-1]) - torch.cos(edges[1:])
    return (band[:, None] * (2 * math.pi / width)).expand(height, width).to(dtype).contiguous()


def project_envmap(image: torch.Tensor, bands: int) -> torch.Tensor:
    """Project a lat-long environment map (linear radiance) onto SH.

    Args:
        image: ``(H, W, C)`` in the layout of :func:`envmap_directions`.
        bands: number of bands.

    Returns:
        ``(K, C)`` coefficients (``(K, 3)`` is a light).
    """
    check_shape(image, ("H", "W", None), "image")
    h, w, c = image.shape
    dtype = image.dtype if image.is_floating_point() else torch.float64
    dirs = envmap_directions(h, w, torch.float64, image.device).reshape(-1, 3)
    omega = envmap_solid_angles(h, w, torch.float64, image.device).reshape(-1)
    coeffs = project_samples(dirs, image.reshape(-1, c).to(torch.float64), bands, omega)
    return coeffs.to(dtype)


def project_envmap_file(path: str, bands: int, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Read a lat-long environment map (EXR/HDR/PNG, via OpenImageIO) and project it: ``(K, 3)``.

    8-bit formats are decoded from sRGB to linear first; float formats are taken as linear radiance.
    """
    img = read_image(path, linear=True)[..., :3]
    return project_envmap(img.to(torch.float64), bands).to(dtype or torch.get_default_dtype())


def sh_to_envmap(light: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Radiance of an SH light on a lat-long grid: ``(K, C) -> (H, W, C)`` (inverse of projection)."""
    check_shape(light, (None, None), "light")
    bands = bands_from_coeffs(light.shape[0])
    dirs = envmap_directions(height, width, light.dtype, light.device)
    return sh_basis(dirs, bands) @ light


@lru_cache(maxsize=16)
def _rotation_fit_samples(bands: int) -> tuple[torch.Tensor, torch.Tensor]:
    dirs = fibonacci_sphere(max(4 * bands * bands, 32), torch.float64)
    y = sh_basis(dirs, bands)
    return dirs, torch.linalg.pinv(y)


def sh_rotation_matrix(rotation: torch.Tensor, bands: int) -> torch.Tensor:
    """Block-diagonal SH rotation matrix ``M`` such that rotating a spherical function by ``R``
    (``f'(w) = f(R^T w)``) maps its coefficients ``c -> M c``.

    Built per band by least squares on a fixed direction set (exact: rotated band-``l`` harmonics span
    band ``l``), which works for any number of bands and is differentiable in ``R``.

    Args:
        rotation: ``(..., 3, 3)`` rotation matrices.
        bands: number of bands.

    Returns:
        ``(..., K, K)``.
    """
    check_shape(rotation, ("...", 3, 3), "rotation")
    dirs, pinv = _rotation_fit_samples(bands)
    dirs = dirs.to(rotation.device, rotation.dtype)
    pinv = pinv.to(rotation.device, rotation.dtype)
    # R^T d for every sample direction: (..., S, 3)
    rotated = dirs @ rotation
    m = pinv @ sh_basis(rotated, bands)  # (..., K, K) in the (k, k') layout, c' = M c
    # Zero the numerically tiny cross-band entries so the block structure is exact.
    k = num_coeffs(bands)
    band_of = torch.tensor([l for l in range(bands) for _ in range(2 * l + 1)], device=rotation.device)
    mask = (band_of[:, None] == band_of[None, :]).to(m.dtype)
    return m * mask.expand(*m.shape[:-2], k, k)


def rotate_sh(light: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """Rotate SH coefficients ``(..., K, C)`` by rotation matrices ``(..., 3, 3)``.

    Used so that lighting follows head pose: the light seen in model space of a head rotated by ``R``
    is ``rotate_sh(light_world, R.transpose(-1, -2))``.
    """
    check_shape(light, ("...", None, None), "light")
    bands = bands_from_coeffs(light.shape[-2])
    return sh_rotation_matrix(rotation, bands) @ light


def _as_color(color, dtype, device) -> torch.Tensor:
    c = torch.as_tensor(color, dtype=dtype, device=device)
    if c.dim() == 0:
        c = c.expand(3)
    if c.shape != (3,):
        raise ShapeError(f"color: expected a scalar or shape (3,), got {tuple(c.shape)}")
    return c


def ambient_light(
    bands: int = 3,
    intensity: float = 1.0,
    color=(1.0, 1.0, 1.0),
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Constant radiance ``intensity * color`` from every direction: ``(K, 3)``.

    With intensity 1 an unshadowed Lambertian surface shows exactly its albedo.
    """
    dtype = dtype or torch.get_default_dtype()
    light = torch.zeros(num_coeffs(bands), 3, dtype=dtype, device=device)
    light[0] = intensity * _as_color(color, dtype, device) * (2.0 * math.sqrt(math.pi))
    return light


def directional_light(
    direction,
    bands: int = 3,
    intensity: float = 1.0,
    color=(1.0, 1.0, 1.0),
    ambient: float = 0.0,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """A distant light from ``direction`` (unit vector toward the light) plus optional ambient.

    The light is a delta lobe band-limited to ``bands`` bands: ``l_k = Y_k(d) * intensity * pi``, scaled
    so that a surface facing the light receives irradiance ``intensity * pi`` from it in the limit of
    many bands (and shows ``albedo * intensity``). Returns ``(K, 3)``.
    """
    dtype = dtype or torch.get_default_dtype()
    d = torch.as_tensor(direction, dtype=dtype, device=device)
    check_shape(d, (3,), "direction")
    norm = torch.linalg.norm(d)
    if float(norm) <= 0:
        raise ValueError("direction: expected a non-zero vector")
    d = d / norm
    c = _as_color(color, dtype, device)
    light = sh_basis(d, bands)[:, None] * (intensity * c)[None, :] * math.pi
    if ambient:
        light = light + ambient_light(bands, ambient, color, dtype, device)
    return light


def side_light(
    bands: int = 3, dtype: torch.dtype | None = None, device: torch.device | str | None = None
) -> torch.Tensor:
    """The strong side light of the paper's shadow scene: a light from the subject's left and a little
    above and in front, with weak ambient, so that the nose and eye sockets cast shadows."""
    return directional_light((0.85, 0.35, 0.4), bands, intensity=1.0, ambient=0.15, dtype=dtype,
                             device=device)


def random_light(
    generator: torch.Generator | None = None,
    batch: int | None = None,
    bands: int = 3,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Random plausible lighting: ambient plus one or two coloured directional lights mostly from the
    front hemisphere (``z > 0``) and above. Returns ``(K, 3)`` or ``(B, K, 3)`` if ``batch`` is given."""
    dtype = dtype or torch.get_default_dtype()
    n = 1 if batch is None else batch
    out = []
    for _ in range(n):
        u = torch.rand(8, generator=generator, dtype=torch.float64)
        amb = 0.2 + 0.5 * float(u[0])
        light = ambient_light(bands, amb, dtype=torch.float64)
        for j in range(1 + int(u[1] > 0.5)):
            g = torch.randn(3, generator=generator, dtype=torch.float64)
            d = g + torch.tensor([0.0, 0.5, 1.5], dtype=torch.float64)
            tint = 0.85 + 0.3 * torch.rand(3, generator=generator, dtype=torch.float64)
            light = light + directional_light(d, bands, intensity=0.4 + 0.6 * float(u[2 + j]),
                                              color=tint, dtype=torch.float64)
        out.append(light)
    res = torch.stack(out).to(dtype=dtype, device=device)
    return res[0] if batch is None else res


def light_preset(name: str, bands: int = 3, dtype: torch.dtype | None = None, device=None,
                 **kwargs) -> torch.Tensor:
    """Lighting by name: ``"ambient"``, ``"side"`` (shadow scene), ``"directional"``, ``"random"``."""
    presets = {
        "ambient": lambda: ambient_light(bands, dtype=dtype, device=device, **kwargs),
        "side": lambda: side_light(bands, dtype=dtype, device=device),
        "directional": lambda: directional_light(kwargs.pop("direction", (0.0, 0.0, 1.0)), bands,
                                                 dtype=dtype, device=device, **kwargs),
        "random": lambda: random_light(kwargs.pop("generator", None), None, bands, dtype, device),
    }
    if name not in presets:
        raise ValueError(f"light preset: expected one of {sorted(presets)}, got {name!r}")
    return presets[name]()
