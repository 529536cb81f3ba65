"""How much shadow the de-lit albedo keeps: local vs MoMo-PRT vs full PRT on synthetic targets.

Targets: model samples with a known, smoothly varying albedo (:func:`smooth_albedo`: a skin colour
modulated by a few long-wavelength sinusoids of the vertex position), rendered with full PRT (a
ray-traced bake of the exact shape; its ambient occlusion is the "shadow" reference) under the side
light. Each target is de-lit (:func:`~momoprt_torch.fitting.albedo.delit_albedo`) with each shading
model, in two modes:

* ``oracle``: the true shape, pose and light; only the transfer differs (none for local, the
  regression at the true coefficients for MoMo-PRT, the target's own bake for full PRT). This isolates
  what the shading model leaves in the albedo.
* ``fit``: the whole pipeline: fit shape, expression and light with that shading
  (:func:`~momoprt_torch.fitting.fit`, known pose, exact landmarks as a weak anchor), then de-light
  with the fit's geometry, light and transfer.

Scores (:func:`albedo_scores`, on face vertices seen by every run of the target):

* ``albedo_rms``: RMS of recovered - true albedo (linear); ``albedo_rms_scaled`` after the per-channel
  least-squares scale (a fit's light and albedo share a global scale);
* ``shadow_corr``: Pearson correlation of the luminance ratio recovered / true with the true ambient
  occlusion (0: no shadow left; local shading bakes it in, so it is strongly positive);
* ``shadow_slope``: slope of the normalised ratio against the AO (1: the albedo carries the whole AO
  darkening, 0: none).
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from ..checks import check_tensor
from ..fitting import default_camera, fit
from ..fitting.albedo import delit_albedo, mirror_vertices
from ..fitting.layers import fit_transfer
from ..plotting import save_figure
from ..prt import bake_transfer
from ..rendering import render
from ..sh import light_preset
from .photo import SHADING_SHORT, albedo_view, srgb_array
from .training import ensure_transfer

__all__ = ["MODES", "albedo_scores", "albedo_target", "run_albedo_study", "smooth_albedo", "study_table"]

log = logging.getLogger(__name__)

MODES = ("oracle", "fit")
SKIN_LINEAR = (0.60, 0.36, 0.27)


def smooth_albedo(vertices: torch.Tensor, seed: int = 0, amplitude: float = 0.3, base=SKIN_LINEAR,
                  wavelengths_mm: tuple[float, float] = (60.0, 140.0), waves: int = 3) -> torch.Tensor:
    """``(V, 3)`` linear albedo ``base * (1 + amplitude * f)``, ``f`` in [-1, 1] a sum of ``waves``
    sinusoids of the position (random directions, wavelengths and phases per channel), smooth on a face."""
    check_tensor(vertices, (None, 3), "vertices")
    g = torch.Generator().manual_seed(int(seed))
    x = (vertices - vertices.mean(0)).double()
    d = torch.nn.functional.normalize(torch.randn(3, waves, 3, generator=g, dtype=torch.float64), dim=-1)
    lo, hi = wavelengths_mm
    k = 2 * math.pi / (lo + (hi - lo) * torch.rand(3, waves, generator=g, dtype=torch.float64))
    ph = 2 * math.pi * torch.rand(3, waves, generator=g, dtype=torch.float64)
    f = torch.sin(torch.einsum("vi,cwi->vcw", x, d) * k + ph).mean(-1)     # (V, 3)
    f = f / f.abs().amax(0).clamp_min(1e-9)
    alb = torch.tensor(base, dtype=torch.float64) * (1 + float(amplitude) * f)
    return alb.clamp(0.02, 1.0).to(vertices.dtype)


def albedo_target(model, camera, *, seed: int = 0, sigma: float = 1.0, light: str = "side",
                  num_rays: int = 1024, kind: str = "matrix", amplitude: float = 0.3) -> dict:
    """A model sample with :func:`smooth_albedo`, rendered with full PRT (all vertices baked).

    Returns:
        ``image (H, W, 3)``, ``landmarks (68, 2)``, ``visible (68,)``, ``truth``: ``shape``,
        ``expression``, ``vertices``, ``albedo``, ``light``, ``transfer (V, K[, K])``, ``ao (V,)``.
    """
    dt = model.dtype
    c = model.sample(torch.Generator().manual_seed(int(seed)), batch=1, sigma=float(sigma))
    verts = model(c["shape"], c["expression"])[0].detach()
    alb = smooth_albedo(verts, seed, amplitude)
    lt = light_preset(light, dtype=dt)
    bake = bake_transfer(verts, model.faces, bands=math.isqrt(lt.shape[0]), kind=kind, num_rays=int(num_rays),
                         seed=int(seed), progress=False, return_ao=True)
    out = render(verts, model.faces, alb, lt, camera, shading="full_prt", transfer=bake.transfer.to(dt))
    lm = camera.project_points(verts[model.landmarks.clamp_min(0)].unsqueeze(0))[0]
    exists = model.landmarks >= 0
    lm = torch.where(exists[:, None], lm, torch.full_like(lm, float("nan")))
    truth = {"shape": c["shape"], "expression": c["expression"], "vertices": verts, "albedo": alb,
             "light": lt, "transfer": bake.transfer.to(dt), "ao": bake.ao.to(dt)}
    return {"image": out.image[0].detach().clamp_min(0), "landmarks": lm, "visible": exists, "truth": truth}


def albedo_scores(recovered: torch.Tensor, truth: torch.Tensor, ao: torch.Tensor, mask: torch.Tensor) -> dict:
    """Albedo error and shadow left (module docstring) over ``mask (V,)`` vertices."""
    check_tensor(recovered, (None, 3), "recovered")
    a, t, o = recovered[mask].double(), truth[mask].double(), ao[mask].double()
    scale = (a * t).sum(0) / (a * a).sum(0).clamp_min(1e-12)
    ratio = a.mean(1) / t.mean(1)
    ratio = ratio / ratio.mean()
    oc = o - o.mean()
    corr = float(
        (oc * (ratio - ratio.mean())).sum() / (oc.norm() * (ratio - ratio.mean()).norm()).clamp_min(1e-12)
    )
    slope = float((oc * (ratio - ratio.mean())).sum() / oc.square().sum().clamp_min(1e-12))
    return {"albedo_rms": float((a - t).square().mean().sqrt()),
            "albedo_rms_scaled": float((a * scale - t).square().mean().sqrt()),
            "shadow_corr": corr, "shadow_slope": slope, "vertices": int(mask.sum())}


def study_table(rows: Sequence[Mapping[str, Any]], shadings: Sequence[str], modes: Sequence[str]) -> str:
    """A markdown table: per mode and shading, the mean (and min..max) of every score over the targets."""
    keys = ("albedo_rms", "albedo_rms_scaled", "shadow_corr", "shadow_slope")
    lines = ["| mode | shading | " + " | ".join(keys) + " |", "|" + " --- |" * (len(keys) + 2)]
    for mode in modes:
        for s in shadings:
            sel = [r for r in rows if r["mode"] == mode and r["shading"] == s]
            if not sel:
                continue
            cells = []
            for k in keys:
                v = [r[k] for r in sel]
                cells.append(f"{sum(v) / len(v):.4f} ({min(v):.3f}..{max(v):.3f})")
            lines.append(f"| {mode} | {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _figure(model, target: dict, recovered: Mapping[str, torch.Tensor], path: Path, size: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = target["truth"]
    panels = [("target (full PRT)", srgb_array(target["image"])),
              ("true albedo", srgb_array(albedo_view(model, t["albedo"], size))),
              ("true AO", albedo_view(model, t["ao"][:, None].expand(-1, 3), size)[..., 0].numpy())]
    panels += [(f"de-lit, {k.replace('_', ' ')}",
                srgb_array(albedo_view(model, v, size))) for k, v in recovered.items()]
    fig, axes = plt.subplots(1, len(panels), figsize=(2.4 * len(panels), 2.8), squeeze=False)
    for ax, (title, img) in zip(axes[0], panels):
        ax.imshow(img, cmap="gray", vmin=0, vmax=1) if img.ndim == 2 else ax.imshow(img)
        ax.set_title(title.replace("momo prt", SHADING_SHORT["momo_prt"]).replace("full prt", "full PRT"),
                     fontsize=8)
        ax.axis("off")
    return save_figure(fig, path)


def run_albedo_study(
    model,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    num_targets: int = 3,
    seed: int = 0,
    sigma: float = 1.0,
    width: int = 128,
    light: str = "side",
    amplitude: float = 0.3,
    target_rays: int = 1024,
    shadings: Sequence[str] = ("local", "momo_prt", "full_prt"),
    modes: Sequence[str] = MODES,
    momo_prt: Mapping[str, Any] | None = None,
    fit_options: Mapping[str, Any] | None = None,
    albedo: Mapping[str, Any] | None = None,
    regions: Sequence[str] = ("face",),
    progress: bool = True,
    figure: str | Path | None = None,
) -> dict:
    """The study of the module docstring; writes ``albedo_study.md``, ``metrics.json``,
    ``albedo_study.png`` (target 0: true albedo, AO and each de-lit albedo on the mean shape).

    Args:
        fit_options: :func:`~momoprt_torch.fitting.fit` arguments of the ``fit`` mode (``schedule``,
            ``loss``, Fitter options such as ``full_prt``, ``illumination``).
        albedo: :func:`~momoprt_torch.fitting.albedo.delit_albedo` options (``smoothness``,
            ``prior_weight``, ``mirror``, ``mirror_weight``).
        figure: also copy ``albedo_study.png`` there.
    """
    t0 = time.perf_counter()
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    bad = set(modes) - set(MODES)
    if bad:
        raise ValueError(f"modes: expected names from {MODES}, got {sorted(bad)}")
    transfer = None
    if "momo_prt" in shadings:
        mp = dict(momo_prt or {})
        transfer, _ = ensure_transfer(model, mp.get("checkpoint"), out, cache_dir, mp.get("train"), progress)
    cam = default_camera(model, int(width))
    weight = model.region_mask(list(regions)).to(model.dtype)
    mirror = mirror_vertices(model.mean)
    aopt = {"smoothness": 0.3, "prior_weight": 0.01, "mirror_weight": 1.0, **dict(albedo or {})}
    use_mirror = bool(aopt.pop("mirror", True))
    fopt = dict(fit_options or {})
    rows: list[dict] = []
    first: dict[str, torch.Tensor] = {}
    bar = tqdm(total=int(num_targets) * len(shadings) * len(modes), desc="albedo study", disable=not progress)
    target0 = None
    for i in range(int(num_targets)):
        tg = albedo_target(model, cam, seed=int(seed) + i, sigma=sigma, light=light, num_rays=target_rays,
                           amplitude=amplitude)
        target0 = target0 or tg
        tr = tg["truth"]
        runs: list[tuple[str, str, dict]] = []
        for mode in modes:
            for s in shadings:
                ts = time.perf_counter()
                if mode == "oracle":
                    verts, lt, camera = tr["vertices"], tr["light"], cam
                    t = tr["transfer"] if s == "full_prt" else fit_transfer(
                        model, tr["shape"], tr["expression"], s, transfer, verts.unsqueeze(0))
                else:
                    res = fit(tg["image"], model, cam, tg["landmarks"], tg["visible"], shading=s,
                              transfer=transfer if s == "momo_prt" else None, init_pose="none",
                              progress=False, **fopt)
                    verts, lt, camera = res.vertices[0], res.light[0], res.camera
                    t = fit_transfer(model, res.shape, res.expression, s, transfer, res.vertices,
                                     fopt.get("full_prt"))
                r = delit_albedo(tg["image"], verts, model.faces, camera, lt, t, vertex_weight=weight,
                                 mirror=mirror if use_mirror else None, **aopt)
                runs.append((mode, s, {**r, "seconds": time.perf_counter() - ts}))
                if i == 0:
                    first[f"{mode} {s}"] = r["albedo"]
                bar.update(1)
        seen = (weight > 0).clone()
        for _, _, r in runs:
            seen &= r["confidence"] > 0.5
        for mode, s, r in runs:
            sc = albedo_scores(r["albedo"], tr["albedo"], tr["ao"], seen)
            rows.append({"target": i, "mode": mode, "shading": s, **sc, "seconds": r["seconds"]})
            log.info("target %d %s %s: %s", i, mode, s, {k: round(v, 4) for k, v in sc.items()})
    bar.close()
    table = study_table(rows, shadings, modes)
    head = (f"# De-lit albedo: shadow left by local vs MoMo-PRT vs full PRT\n\n{model.name}, "
            f"{num_targets} targets "
            f"(sigma {sigma}, smooth albedo amplitude {amplitude}), full-PRT targets ({target_rays} rays), "
            f"light {light}, {width} x {width}; mean (min..max) over the targets.\n\n")
    (out / "albedo_study.md").write_text(head + table)
    if target0 is not None:
        fig = _figure(model, target0, first, out / "albedo_study.png", int(width))
        if figure:
            Path(figure).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(fig, figure)
    summary: dict[str, Any] = {}
    for mode in modes:
        for s in shadings:
            sel = [r for r in rows if r["mode"] == mode and r["shading"] == s]
            if sel:
                summary[f"{mode}/{s}"] = {
                    k: sum(r[k] for r in sel) / len(sel)
                    for k in ("albedo_rms", "albedo_rms_scaled", "shadow_corr", "shadow_slope")
                }
    metrics = {"summary": summary, "rows": rows, "seconds": time.perf_counter() - t0,
               "model": model.summary()}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    print(table)
    return metrics
