"""The built-in synthetic morphable head: procedural, deterministic from a seed, needs no files.

The head is a warped latitude-longitude sphere (denser in front, where the face is) shaped as a tapered
ellipsoid, with a frontal height field that carves the concavities that make real self-shadows: eye sockets
around eyeballs, a nose with alae, lips with a mouth line, nasolabial folds, a chin with the mentolabial
sulcus, brow ridges and cheekbones. Feature sizes follow adult proportions (millimetres).

* Shape PCA: a population of heads with randomly varied proportions and feature sizes, plus a smooth random
  field, reduced by PCA; bases scaled by their standard deviations.
* Expression PCA: PCA of random combinations of eight procedural expressions (smile, jaw open, brow raise,
  frown, pucker, cheek puff, eye close, nose wrinkle).
* Albedo PCA (linear RGB): skin tone, lips, cheeks, brows, eyes, stubble and smooth random fields.
* 68 iBUG landmarks, and regions (face, narrow_face, nose, mouth, eye sockets, scalp).

Everything is computed in float64 with vectorised torch code; the default (~12k vertices) builds in well
under a second.
"""

from __future__ import annotations

import math

import torch

from ..timing import torch_threads
from .model import MorphableModel

__all__ = ["SYNTHETIC_REGIONS", "synthetic_head_mesh", "synthetic_model"]

SYNTHETIC_REGIONS = ("face", "narrow_face", "nose", "mouth", "eye_socket_left", "eye_socket_right", "scalp")

# iBUG 68 landmark positions in frontal face coordinates (X right of the viewer = subject's left, Y up), mm.
_LANDMARKS_XY = (
    [(-68.0 * math.cos(b), -12.0 - 98.0 * math.sin(b)) for b in [i * math.pi / 16 for i in range(17)]]
    + [(-55, 21), (-46, 25), (-37, 26), (-27, 25), (-17, 22)]
    + [(17, 22), (27, 25), (37, 26), (46, 25), (55, 21)]
    + [(0, 8), (0, -8), (0, -22), (0, -37)]
    + [(-14, -45), (-7, -48), (0, -50), (7, -48), (14, -45)]
    + [(-45, 0), (-36, 4), (-27, 4), (-19, 0), (-27, -4), (-36, -4)]
    + [(19, 0), (27, 4), (36, 4), (45, 0), (36, -4), (27, -4)]
    + [(-25, -70), (-16, -64), (-7, -61), (0, -62), (7, -61), (16, -64), (25, -70),
       (16, -77), (7, -80), (0, -81), (-7, -80), (-16, -77)]
    + [(-21, -70), (-8, -68), (0, -68), (8, -68), (21, -70), (8, -72), (0, -72), (-8, -72)]
)

# Nominal head parameters; the shape population varies each one by a relative or absolute amount.
_NOMINAL = {
    "rx": 75.0, "ry": 115.0, "rz": 97.0, "taper": 0.22,
    "nose_height": 24.0, "nose_width": 8.0, "nose_tip": 6.0, "nose_len": 1.0, "alae": 8.0,
    "socket_depth": 14.0, "socket_size": 1.0, "eye_sep": 32.0, "eyeball": 8.0, "brow": 5.0,
    "cheekbone": 7.0, "cheek_y": -25.0, "fold_depth": 4.5, "fold_width": 3.0,
    "lip_upper": 7.0, "lip_lower": 7.0, "mouth_width": 1.0, "muzzle": 10.0,
    "chin": 10.0, "chin_width": 18.0, "sulcus": 3.0, "eye_y": 0.0, "mouth_y": -70.0,
}
# (name, std) of the variation of each parameter across the population
_SPREAD = {
    "rx": 4.0, "ry": 5.0, "rz": 5.0, "taper": 0.04,
    "nose_height": 4.0, "nose_width": 1.3, "nose_tip": 2.0, "nose_len": 0.08, "alae": 2.0,
    "socket_depth": 3.0, "socket_size": 0.1, "eye_sep": 2.0, "eyeball": 1.5, "brow": 2.0,
    "cheekbone": 2.5, "cheek_y": 4.0, "fold_depth": 1.8, "fold_width": 0.6,
    "lip_upper": 2.0, "lip_lower": 2.0, "mouth_width": 0.08, "muzzle": 3.0,
    "chin": 3.0, "chin_width": 3.0, "sulcus": 1.0, "eye_y": 2.5, "mouth_y": 3.0,
}
_NUM_FIELD = 12  # smooth random field coefficients per head


def _warp(t: torch.Tensor, centre: float, amount: float) -> torch.Tensor:
    """Monotone map of [0, 1] onto itself with derivative ``1 - amount`` at ``centre`` (denser there)."""
    two_pi = 2 * math.pi
    return t - amount * (torch.sin(two_pi * (t - centre)) - math.sin(-two_pi * centre)) / two_pi


def _grid(resolution: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Unit directions of the warped lat-long grid plus poles, and the triangle faces."""
    n_lat, n_lon = resolution, max(8, int(round(resolution * 4 / 3)))
    t = (torch.arange(n_lat, dtype=torch.float64) + 1.0) / (n_lat + 1.0)
    theta = math.pi * _warp(t, 0.56, 0.55)  # polar angle from +y; densest near the face centre
    s = torch.arange(n_lon, dtype=torch.float64) / n_lon
    phi = 2 * math.pi * (_warp(s, 0.5, 0.6) - 0.5)  # azimuth from +z; densest in front
    st, ct = torch.sin(theta)[:, None], torch.cos(theta)[:, None]
    dirs = torch.stack(
        [st * torch.sin(phi)[None], ct.expand(n_lat, n_lon), st * torch.cos(phi)[None]], -1
    ).reshape(-1, 3)
    dirs = torch.cat([torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64), dirs,
                      torch.tensor([[0.0, -1.0, 0.0]], dtype=torch.float64)])
    idx = torch.arange(n_lat * n_lon).reshape(n_lat, n_lon) + 1
    right = torch.roll(idx, -1, dims=1)
    a, b, c, d = idx[:-1], right[:-1], idx[1:], right[1:]
    # Winding chosen so that normals point outward (checked in tests).
    quads = torch.cat([torch.stack([a, c, b], -1).reshape(-1, 3), torch.stack([b, c, d], -1).reshape(-1, 3)])
    south = n_lat * n_lon + 1
    top = torch.stack([torch.zeros(n_lon, dtype=torch.long), idx[0], right[0]], -1)
    bottom = torch.stack([torch.full((n_lon,), south), right[-1], idx[-1]], -1)
    faces = torch.cat([top, quads, bottom])
    return dirs, faces, torch.tensor([n_lat, n_lon])


def _gauss(x, y, cx, cy, sx, sy):
    return torch.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def _smoothstep(e0, e1, x):
    t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0)
    return t * t * (3 - 2 * t)


def _segment_distance(x, y, x0, y0, x1, y1):
    dx, dy = x1 - x0, y1 - y0
    t = (((x - x0) * dx + (y - y0) * dy) / (dx * dx + dy * dy)).clamp(0.0, 1.0)
    return torch.sqrt((x - x0 - t * dx) ** 2 + (y - y0 - t * dy) ** 2)


def _heads(dirs: torch.Tensor, p: dict[str, torch.Tensor], field: torch.Tensor) -> torch.Tensor:
    """Vertices ``(N, V, 3)`` of N heads with parameters ``p[name] (N, 1)`` and field coefficients."""
    dx, dy, dz = dirs[:, 0][None], dirs[:, 1][None], dirs[:, 2][None]
    below = _smoothstep(0.0, -0.85, dy)  # 0 above the equator, 1 near the chin/neck
    taper = 1.0 - p["taper"] * below
    x = p["rx"] * taper * dx
    y = p["ry"] * dy
    z = p["rz"] * taper * dz
    # Frontal height field in face coordinates (X, Y) = (x, y); pushed along +z on the front only, so it
    # is evaluated on frontal vertices alone.
    sel = dirs[:, 2] > 0.25
    front = _smoothstep(0.25, 0.65, dz[:, sel])
    X, Y = x[:, sel], y[:, sel]
    h = torch.zeros_like(X)
    # nose: a ridge growing toward the tip, with tip and alae
    nl = p["nose_len"]
    ny = (Y - 8.0) / nl  # 0 at the bridge top, negative downward
    ridge_t = (-ny / 46.0).clamp(0.0, 1.0)
    width = p["nose_width"] * (0.7 + 0.5 * ridge_t)
    window = torch.sigmoid((ny + 47.0) / 1.8) * torch.sigmoid((4.0 - ny) / 4.0)
    h = h + p["nose_height"] * (0.25 + 0.75 * ridge_t) * torch.exp(-0.5 * (X / width) ** 2) * window
    tip_y = 8.0 - 45.0 * nl
    h = h + p["nose_tip"] * _gauss(X, Y, 0.0, tip_y, 7.0, 6.0)
    for side in (-1.0, 1.0):
        h = h + p["alae"] * _gauss(X, Y, side * 14.0, tip_y - 5.0, 6.0, 5.0)
    # eye sockets around eyeballs, brow ridge above
    ey = p["eye_y"]
    for side in (-1.0, 1.0):
        ex = side * p["eye_sep"]
        h = h - p["socket_depth"] * _gauss(X, Y, ex, ey, 14.0 * p["socket_size"], 10.0 * p["socket_size"])
        h = h + p["eyeball"] * _gauss(X, Y, ex, ey, 7.0, 6.0)
        h = h + p["brow"] * _gauss(X, Y, side * 33.0, ey + 19.0, 17.0, 5.5)
        h = h + p["cheekbone"] * _gauss(X, Y, side * 45.0, p["cheek_y"], 15.0, 13.0)
    # nasolabial folds: grooves from the alae to beside the mouth corners, cheek fat lateral to them
    my = p["mouth_y"]
    mw = p["mouth_width"]
    for side in (-1.0, 1.0):
        d = _segment_distance(X, Y, side * 18.0, tip_y - 8.0, side * 31.0 * mw, my - 6.0)
        h = h - p["fold_depth"] * torch.exp(-0.5 * (d / p["fold_width"]) ** 2)
        d_out = _segment_distance(X, Y, side * 25.0, tip_y - 8.0, side * 38.0 * mw, my - 6.0)
        h = h + 0.6 * p["fold_depth"] * torch.exp(-0.5 * (d_out / (2 * p["fold_width"])) ** 2)
    # mouth: protruding muzzle, lips, mouth line, philtrum
    h = h + p["muzzle"] * _gauss(X, Y, 0.0, my + 5.0, 32.0, 22.0)
    h = h + p["lip_upper"] * _gauss(X, Y, 0.0, my + 6.5, 17.0 * mw, 4.5)
    h = h + p["lip_lower"] * _gauss(X, Y, 0.0, my - 7.0, 15.0 * mw, 5.0)
    h = h - 4.5 * _gauss(X, Y, 0.0, my, 23.0 * mw, 1.6)
    h = h - 1.5 * _gauss(X, Y, 0.0, my + 15.0, 3.0, 4.0)
    # chin and mentolabial sulcus
    h = h + p["chin"] * _gauss(X, Y, 0.0, my - 31.0, p["chin_width"], 10.0)
    h = h - p["sulcus"] * _gauss(X, Y, 0.0, my - 17.0, 14.0, 3.0)
    # smooth random field: low-order products of cosines over the face
    u, v = X / 70.0, Y / 100.0
    basis = torch.stack([torch.cos(math.pi * (i * u + j * v) / 2) for i in range(3) for j in range(4)], -1)
    h = h + (basis * field[:, None, :]).sum(-1)
    z = z.clone()
    z[:, sel] = z[:, sel] + h * front
    return torch.stack([x, y, z], -1)


def _expression_fields(mean: torch.Tensor, dirs: torch.Tensor) -> tuple[list[str], torch.Tensor]:
    """Eight procedural expressions as displacement fields ``(8, V, 3)`` on the mean head."""
    X, Y = mean[:, 0], mean[:, 1]
    front = _smoothstep(0.25, 0.65, dirs[:, 2])
    my, zero = -70.0, torch.zeros_like(X)
    fields = {}
    # smile: corners up and out, cheeks raised, folds deepened
    corners = sum(_gauss(X, Y, s * 25.0, my, 10.0, 8.0) for s in (-1.0, 1.0))
    cheeks = sum(_gauss(X, Y, s * 40.0, -35.0, 14.0, 12.0) for s in (-1.0, 1.0))
    fold = sum(torch.exp(-0.5 * (_segment_distance(X, Y, s * 18, -45, s * 31,
                                                   -76) / 3.0) ** 2) for s in (-1.0, 1.0))
    fields["smile"] = torch.stack([4.0 * torch.sign(X) * corners, 6.0 * corners + 3.0 * cheeks,
                                   -3.0 * corners + 4.0 * cheeks - 3.0 * fold], -1)
    # jaw open: everything below the mouth line moves down and back, the mouth line deepens
    jaw = _smoothstep(my + 2.0, my - 12.0, Y) * _smoothstep(-0.1, 0.4, dirs[:, 2] + 0.3)
    gap = _gauss(X, Y, 0.0, my, 20.0, 3.0)
    fields["jaw_open"] = torch.stack([zero, -14.0 * jaw, -5.0 * jaw - 7.0 * gap], -1)
    # brow raise: brows and forehead up, forehead creases
    brows = _smoothstep(5.0, 15.0, Y) * _smoothstep(60.0, 35.0, Y)
    fields["brow_raise"] = torch.stack(
        [zero, 6.0 * brows,
         1.0 * torch.sin(Y / 4.0) * _smoothstep(25.0, 40.0, Y) * _smoothstep(70.0, 55.0, Y)], -1)
    # frown: inner brows down and together, glabella bulge
    inner = sum(_gauss(X, Y, s * 16.0, 20.0, 10.0, 7.0) for s in (-1.0, 1.0))
    fields["frown"] = torch.stack([-3.0 * torch.sign(X) * inner, -4.0 * inner,
                                   2.5 * _gauss(X, Y, 0.0, 15.0, 6.0, 6.0)], -1)
    # pucker: lips forward and narrower
    lips = _gauss(X, Y, 0.0, my, 25.0, 12.0)
    fields["pucker"] = torch.stack([-0.3 * X * lips, zero, 9.0 * lips], -1)
    # cheek puff
    puff = sum(_gauss(X, Y, s * 38.0, -62.0, 14.0, 14.0) for s in (-1.0, 1.0))
    fields["cheek_puff"] = torch.stack([5.0 * torch.sign(X) * puff, zero, 8.0 * puff], -1)
    # eye close: lids fill the sockets
    lids = sum(_gauss(X, Y, s * 32.0, 0.0, 11.0, 7.0) for s in (-1.0, 1.0))
    fields["eye_close"] = torch.stack([zero, -1.0 * lids, 6.0 * lids], -1)
    # nose wrinkle: alae and upper lip raised
    alae = sum(_gauss(X, Y, s * 14.0, -42.0, 8.0, 7.0) for s in (-1.0, 1.0))
    fields["nose_wrinkle"] = torch.stack([zero, 3.0 * alae, 2.0 * alae], -1)
    names = list(fields)
    return names, torch.stack([fields[n] for n in names]) * front[None, :, None]


def _pca(samples: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """PCA of ``(N, V, C)`` samples: mean ``(V, C)`` and basis ``(V, C, k)`` scaled by std devs."""
    n, v, c = samples.shape
    mean = samples.mean(0)
    centred = (samples - mean).reshape(n, v * c)
    # Eigen-decomposition of the small N x N Gram matrix instead of an SVD of the N x 3V data (much faster).
    evals, evecs = torch.linalg.eigh(centred @ centred.T)
    order = torch.argsort(evals, descending=True)[:k]
    s = evals[order].clamp_min(0).sqrt()
    comp = (evecs[:, order].T @ centred) / s.clamp_min(1e-12)[:, None]
    std = s / math.sqrt(max(n - 1, 1))
    # Fix the sign so the basis is deterministic: the largest-magnitude entry of each component is positive.
    sign = torch.sign(comp.gather(1, comp.abs().argmax(1, keepdim=True)))
    comp = comp * sign
    return mean, (comp * std[:, None]).T.reshape(v, c, k)


def _albedo_samples(mean: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    X, Y = mean[:, 0], mean[:, 1]
    base = torch.tensor([0.55, 0.31, 0.22], dtype=torch.float64)
    r = lambda *s: torch.randn(*s, generator=gen, dtype=torch.float64)
    tone = 1.0 + 0.25 * r(n, 1, 1) + 0.06 * r(n, 1, 3)
    out = base * tone.expand(n, mean.shape[0], 3)
    lips = sum(_gauss(X, Y, 0.0, c, 20.0, 6.0) for c in (-63.0, -77.0))
    cheeks = sum(_gauss(X, Y, s * 42.0, -40.0, 15.0, 13.0) for s in (-1.0, 1.0))
    brows = sum(_gauss(X, Y, s * 33.0, 21.0, 14.0, 3.5) for s in (-1.0, 1.0))
    eyes = sum(_gauss(X, Y, s * 32.0, 0.0, 6.5, 4.5) for s in (-1.0, 1.0))
    stubble = _smoothstep(-55.0, -85.0, Y) * (X.abs() < 60).double()
    red = torch.tensor([0.12, -0.06, -0.03], dtype=torch.float64)
    dark = torch.tensor([-0.25, -0.16, -0.11], dtype=torch.float64)
    white = torch.tensor([0.15, 0.3, 0.35], dtype=torch.float64)
    out = out + (0.8 + 0.4 * r(n, 1, 1)) * lips[None, :, None] * red
    out = out + (0.5 + 0.4 * r(n, 1, 1)) * cheeks[None, :, None] * red
    out = out + (0.6 + 0.4 * r(n, 1, 1)).clamp_min(0) * brows[None, :, None] * dark
    out = out + (0.8 + 0.2 * r(n, 1, 1)) * eyes[None, :, None] * white
    out = out + (0.3 * r(n, 1, 1)).clamp_min(0) * stubble[None, :, None] * dark
    u, v = X / 70.0, Y / 100.0
    waves = torch.stack([torch.cos(math.pi * (i * u + j * v) / 2 + 0.7 * j) for i in range(3)
                         for j in range(3)], -1)
    out = out + 0.02 * torch.einsum("vf,nfc->nvc", waves, r(n, waves.shape[-1], 3))
    return out.clamp(0.02, 0.95)


def synthetic_head_mesh(resolution: int = 96) -> tuple[torch.Tensor, torch.Tensor]:
    """The nominal synthetic head (no variation): vertices ``(V, 3)`` mm float64 and faces ``(F, 3)``."""
    dirs, faces, _ = _grid(resolution)
    p = {k: torch.tensor([[v]], dtype=torch.float64) for k, v in _NOMINAL.items()}
    return _heads(dirs, p, torch.zeros(1, _NUM_FIELD, dtype=torch.float64))[0], faces


def synthetic_model(
    seed: int = 0,
    resolution: int = 96,
    num_shape: int = 24,
    num_expression: int = 8,
    num_color: int = 12,
    population: int = 120,
) -> MorphableModel:
    """Build the synthetic morphable head.

    Args:
        seed: seeds the shape/expression/albedo populations (same seed, same model, bit for bit).
        resolution: latitude rows of the head grid (about ``4/3 * resolution**2`` vertices; 96 gives
            12,290 vertices and 24,576 triangles, 192 gives the paper's ~50k vertices / ~100k triangles).
        num_shape: shape components kept (at most ``min(population - 1, 39)``: the population varies 39
            parameters).
        num_expression: expression components (at most 8).
        num_color: albedo components.
        population: number of procedurally varied heads the PCA is built from.

    Returns:
        A float32 :class:`MorphableModel` in millimetres.
    """
    if resolution < 8:
        raise ValueError(f"resolution: expected at least 8 latitude rows, got {resolution}")
    # One thread: multi-threaded reductions change the last bits with the thread count, and the model
    # hash (which checkpoints and baked shards are checked against) must not depend on the machine.
    with torch_threads(1):
        return _build(seed, resolution, num_shape, num_expression, num_color, population)


def _build(seed: int, resolution: int, num_shape: int, num_expression: int, num_color: int,
           population: int) -> MorphableModel:
    max_shape = min(population - 1, len(_SPREAD) + _NUM_FIELD)
    if not 1 <= num_shape <= max_shape:
        raise ValueError(f"num_shape: expected 1..{max_shape} for population {population}, got {num_shape}")
    if not 1 <= num_expression <= 8:
        raise ValueError(f"num_expression: expected 1..8, got {num_expression}")
    if not 1 <= num_color <= population - 1:
        raise ValueError(f"num_color: expected 1..{population - 1}, got {num_color}")
    gen = torch.Generator().manual_seed(int(seed))
    dirs, faces, grid_size = _grid(resolution)

    params = {
        k: torch.full((population, 1), v, dtype=torch.float64)
        + _SPREAD[k] * torch.randn(population, 1, generator=gen, dtype=torch.float64)
        for k, v in _NOMINAL.items()
    }
    field = 1.5 * torch.randn(population, _NUM_FIELD, generator=gen, dtype=torch.float64)
    heads = _heads(dirs, params, field)
    mean, shape_basis = _pca(heads, num_shape)

    names, fields = _expression_fields(mean, dirs)
    weights = 0.5 * torch.randn(population, len(names), generator=gen, dtype=torch.float64)
    expr = torch.einsum("ne,evc->nvc", weights, fields)
    _, expression_basis = _pca(expr, num_expression)

    albedo = _albedo_samples(mean, population, gen)
    albedo_mean, albedo_basis = _pca(albedo, num_color)

    landmarks = _landmark_vertices(mean, dirs)
    regions = _regions(mean, dirs)
    return MorphableModel(
        mean=mean.float(),
        shape_basis=shape_basis.float(),
        expression_basis=expression_basis.float(),
        faces=faces,
        albedo_mean=albedo_mean.float(),
        albedo_basis=albedo_basis.float(),
        landmarks=landmarks,
        regions=regions,
        name="synthetic",
        expression_names=[f"expression_pca{i}" for i in range(num_expression)],
        metadata={
            "format": "synthetic",
            "seed": int(seed),
            "resolution": int(resolution),
            "grid": grid_size.tolist(),
            "population": int(population),
            "expression_sources": names,
            "units": "mm",
        },
    )


def _landmark_vertices(mean: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Nearest frontal vertex (in the XY plane) to each iBUG landmark position."""
    target = torch.tensor(_LANDMARKS_XY, dtype=torch.float64)
    frontal = dirs[:, 2] > 0.2
    d = torch.cdist(target, mean[:, :2])
    d[:, ~frontal] = float("inf")
    return d.argmin(1)


def _regions(mean: torch.Tensor, dirs: torch.Tensor) -> dict[str, torch.Tensor]:
    X, Y = mean[:, 0], mean[:, 1]
    frontal = dirs[:, 2] > 0.2
    face = frontal & (((X / 68.0) ** 2 + ((Y + 25.0) / 90.0) ** 2) < 1.0)
    narrow = frontal & (((X / 52.0) ** 2 + ((Y + 30.0) / 75.0) ** 2) < 1.0)
    return {
        "face": face,
        "narrow_face": narrow,
        "nose": frontal & (X.abs() < 22.0) & (Y > -54.0) & (Y < 10.0),
        "mouth": frontal & (X.abs() < 33.0) & (Y > -88.0) & (Y < -54.0),
        "eye_socket_left": frontal & ((((X - 32.0) / 20.0) ** 2 + (Y / 14.0) ** 2) < 1.0),
        "eye_socket_right": frontal & ((((X + 32.0) / 20.0) ** 2 + (Y / 14.0) ** 2) < 1.0),
        "scalp": ~face,
    }
