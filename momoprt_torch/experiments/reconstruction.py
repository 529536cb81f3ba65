"""The reconstruction experiment of the paper's Table 2 (Sec. 3.3): does self-shadowing help fitting?

``N`` random faces (shape, expression and albedo drawn from the model) are rendered with **full PRT**
(an embree bake of each exact target shape) under the shadowing side light at a known pose. Each is then
fitted twice from the same initialisation (mean coefficients, the true pose): with the **local**
(unshadowed) model and with **MoMo-PRT**. Reported per method (RMS, as in the paper):

* ``shape``: per-vertex 3D distance to the true shape in model space (mm), on the face region;
* ``texture``: per-vertex linear albedo difference on the face region (RGB, white = 1);
* ``illumination``: a unit-albedo sphere rendered under the true and under the estimated light
  (frontal hemisphere, local shading; the comparison of Barron & Malik that the paper uses);
* ``image``: the fitted rendering against the target on the target's face pixels (linear RGB).

A Wilcoxon signed-rank test (:func:`scipy.stats.wilcoxon`) compares MoMo-PRT with local per metric
(two-sided, and one-sided for "MoMo-PRT lower"). ``scripts/reconstruction.py`` is the Hydra entry point;
:func:`run_reconstruction` returns the metrics and writes ``table2.md``, ``per_face.json``,
``metrics.json`` and ``paired_errors.png``.

MoMo-PRT needs a trained checkpoint; without one, :func:`ensure_transfer` trains one in-process with
:func:`~momoprt_torch.experiments.training.run_training` (the baked training set is cached).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from ..checks import check_tensor
from ..plotting import save_figure
from ..render.compare import masked_rms
from ..sh import irradiance, light_preset

__all__ = [
    "METRICS",
    "albedo_error",
    "ensure_transfer",
    "image_error",
    "paired_plot",
    "run_reconstruction",
    "shape_error",
    "sphere_image",
    "sphere_light_error",
    "table_markdown",
    "wilcoxon_tests",
]

log = logging.getLogger(__name__)

METRICS = ("shape", "texture", "illumination", "image")


# --------------------------------------------------------------------------------------------- metrics
def shape_error(vertices: torch.Tensor, reference: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """RMS per-vertex distance ``sqrt(mean_i |v_i - r_i|^2)`` over ``mask`` (mm for model vertices).

    Args:
        vertices, reference: ``(V, 3)``.
        mask: ``(V,)`` bool (default all).
    """
    sizes = check_tensor(vertices, ("V", 3), "vertices")
    check_tensor(reference, ("V", 3), "reference", sizes)
    d = (vertices.double() - reference.double()).square().sum(-1)
    if mask is not None:
        d = d[mask.to(d.device).bool()]
    return float(d.mean().sqrt()) if d.numel() else float("nan")


def albedo_error(albedo: torch.Tensor, reference: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """RMS per-channel albedo difference over the masked vertices (linear RGB, white = 1)."""
    sizes = check_tensor(albedo, ("V", 3), "albedo")
    check_tensor(reference, ("V", 3), "reference", sizes)
    d = (albedo.double() - reference.double()).square()
    if mask is not None:
        d = d[mask.to(d.device).bool()]
    return float(d.mean().sqrt()) if d.numel() else float("nan")


def sphere_image(light: torch.Tensor, size: int = 64, albedo: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """An orthographic frontal view of a unit-albedo Lambertian sphere under an SH light (local shading).

    The view looks along ``-z`` (model convention: the face looks along ``+z``), image ``y`` down.

    Args:
        light: ``(K, 3)``.
        size: image side.
        albedo: the sphere's grey albedo.

    Returns:
        ``image (size, size, 3)`` linear radiance (zero outside the disc), ``mask (size, size)`` bool.
    """
    check_tensor(light, (None, 3), "light")
    dt = torch.float64
    c = (torch.arange(size, dtype=dt) + 0.5) / size * 2 - 1
    y, x = torch.meshgrid(-c, c, indexing="ij")
    r2 = x * x + y * y
    mask = r2 < 1.0
    n = torch.stack([x, y, torch.sqrt((1 - r2).clamp_min(0))], -1)
    e = irradiance(n[mask], light.to(dt))
    img = torch.zeros(size, size, 3, dtype=dt)
    img[mask] = albedo * e / math.pi
    return img, mask


def sphere_light_error(light: torch.Tensor, reference: torch.Tensor, size: int = 64) -> float:
    """RMS difference of :func:`sphere_image` under two lights (per channel, over the disc)."""
    a, mask = sphere_image(light, size)
    b, _ = sphere_image(reference, size)
    return float((a - b)[mask].square().mean().sqrt())


def image_error(image: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float:
    """RMS per-channel difference of ``(H, W, 3)`` images over the ``(H, W)`` mask."""
    check_tensor(image, ("H", "W", 3), "image")
    return masked_rms(image, target, mask)


# --------------------------------------------------------------------------------------------- statistics
def wilcoxon_tests(local: Sequence[float], momo: Sequence[float]) -> dict[str, float]:
    """Wilcoxon signed-rank test of paired errors (MoMo-PRT vs local).

    Returns ``p_two_sided``, ``p_less`` (alternative: MoMo-PRT errors are lower), ``statistic``, the
    mean and median relative change ``(momo - local) / local`` and ``wins`` (faces where MoMo-PRT is
    lower). With fewer than 2 pairs, or all differences zero, the p-values are NaN.
    """
    from scipy.stats import wilcoxon

    a = torch.tensor(list(local), dtype=torch.float64)
    b = torch.tensor(list(momo), dtype=torch.float64)
    ok = torch.isfinite(a) & torch.isfinite(b)
    a, b = a[ok], b[ok]
    out = {"n": int(a.numel()), "wins": int((b < a).sum()),
           "mean_local": float(a.mean()) if a.numel() else float("nan"),
           "mean_momo_prt": float(b.mean()) if b.numel() else float("nan"),
           "relative_change_of_means": float((b.mean() - a.mean()) / a.mean())
           if a.numel() and float(a.mean()) != 0 else float("nan"),
           "median_relative_change": float(((b - a) / a).median()) if a.numel() and bool((a != 0).all())
           else float("nan"),
           "p_two_sided": float("nan"), "p_less": float("nan"), "statistic": float("nan")}
    if a.numel() >= 2 and bool((a != b).any()):
        res = wilcoxon(b.numpy(), a.numpy())
        out["p_two_sided"], out["statistic"] = float(res.pvalue), float(res.statistic)
        out["p_less"] = float(wilcoxon(b.numpy(), a.numpy(), alternative="less").pvalue)
    return out


def table_markdown(rows: list[dict], tests: dict[str, dict], alpha: float = 0.05,
                   paper: Mapping[str, tuple[float, float]] | None = None) -> str:
    """A markdown table like the paper's Table 2 (means over faces, ``*`` = one-sided p < alpha)."""
    paper = dict(paper or {"shape": (2.51, 2.12), "texture": (0.11, 0.11), "illumination": (0.14, 0.14),
                           "image": (0.14, 0.12)})
    units = {"shape": "shape [mm]", "texture": "texture", "illumination": "illumination", "image": "image"}
    lines = [("| metric | local | global (MoMo-PRT) | change | MoMo-PRT lower | p (one-sided) | p (two-sided) "
              "| paper local | paper global |"),
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m in METRICS:
        t = tests.get(m)
        if t is None:
            continue
        star = "*" if math.isfinite(t["p_less"]) and t["p_less"] < alpha else ""
        fmt = "{:.3f}" if m == "shape" else "{:.4f}"
        pl, pg = paper.get(m, (float("nan"), float("nan")))
        change = t["relative_change_of_means"]
        change = f"{100 * change:+.1f} %" if math.isfinite(change) else "n/a"
        lines.append(f"| {units[m]} | {fmt.format(t['mean_local'])} | {fmt.format(t['mean_momo_prt'])}{star} | "
                     f"{change} | {t['wins']}/{t['n']} | {t['p_less']:.3g} | "
                     f"{t['p_two_sided']:.3g} | {pl} | {pg}{'*' if m in ('shape', 'image') else ''} |")
    return "\n".join(lines) + "\n"


def paired_plot(rows: list[dict], path: str | Path, tests: dict[str, dict] | None = None) -> Path:
    """One panel per metric: each face's local and MoMo-PRT errors joined by a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(3.4 * len(METRICS), 3.6), squeeze=False)
    for ax, m in zip(axes[0], METRICS):
        a = [r["local"][m] for r in rows]
        b = [r["momo_prt"][m] for r in rows]
        for x, y in zip(a, b):
            ax.plot([0, 1], [x, y], color="tab:green" if y < x else "tab:red", alpha=0.6, marker="o", ms=3)
        ax.set_xticks([0, 1], ["local", "MoMo-PRT"])
        ax.set_xlim(-0.3, 1.3)
        title = m + (" [mm]" if m == "shape" else "")
        if tests and m in tests and math.isfinite(tests[m]["p_less"]):
            title += f"\np = {tests[m]['p_less']:.2g} (one-sided)"
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle("Per-face reconstruction errors (green: MoMo-PRT lower)", fontsize=10)
    return save_figure(fig, path)


# --------------------------------------------------------------------------------------------- MoMo-PRT
def ensure_transfer(
    model,
    checkpoint: str | Path | None,
    output_dir: str | Path,
    cache_dir: str | Path,
    train: Mapping[str, Any] | None = None,
    progress: bool = True,
):
    """A :class:`~momoprt_torch.TransferRegression` for ``model``: loaded from ``checkpoint``, or trained
    in-process (cached training set) into ``output_dir / "momo_prt_training"``.

    Args:
        train: ``bake`` (bake_transfer options), ``dataset`` (training shapes), ``params`` (driving
            coefficients: a list like ``["shape:0", ...]`` or ``"all"`` for every shape and expression
            component), ``regions``, ``evaluation`` (of :func:`run_training`), ``workers``.

    Returns:
        ``(regression, info)`` with ``info`` the checkpoint path and, when trained, its report.
    """
    from ..transfer import TransferRegression

    if checkpoint:
        path = Path(str(checkpoint))
        if not path.exists():
            raise FileNotFoundError(f"momo_prt checkpoint {path} does not exist (train one with python scripts/train.py)")
        return TransferRegression.load(path, model=model), {"checkpoint": str(path), "trained": False}
    from functools import partial

    from ..regression import fit_from_training_set
    from .training import run_training

    train = dict(train or {})
    params = train.get("params")
    if params == "all":
        params = {"shape": "all", "expression": "all"}
    out = Path(output_dir) / "momo_prt_training"
    log.info("no MoMo-PRT checkpoint given: training one in-process into %s (training set cached in %s)", out, cache_dir)
    t0 = time.perf_counter()
    metrics = run_training(
        model, out, cache_dir,
        fit=partial(fit_from_training_set, params=params, progress=progress),
        bake=dict(train.get("bake") or {}), dataset=dict(train.get("dataset") or {}),
        regions=list(train.get("regions") or ["face"]), evaluation=dict(train.get("evaluation") or {}),
        compare_adam=False, workers=int(train.get("workers", 1)), progress=progress,
    )
    reg = TransferRegression.load(metrics["checkpoint"], model=model)
    return reg, {"checkpoint": metrics["checkpoint"], "trained": True, "seconds": time.perf_counter() - t0,
                 "error_within_2sigma": metrics.get("error_within_2sigma")}


# --------------------------------------------------------------------------------------------- experiment
def _face_rows(i: int, truth: dict, fits: dict, face_mask_v: torch.Tensor, target_mask: torch.Tensor,
               target: torch.Tensor) -> dict:
    row = {"face": i, "seconds": {}}
    for name, res in fits.items():
        row[name] = {
            "shape": shape_error(res.vertices[0], truth["vertices"], face_mask_v),
            "texture": albedo_error(res.albedo[0], truth["albedo"], face_mask_v),
            "illumination": sphere_light_error(res.light[0], truth["light"]),
            "image": image_error(res.image[0], target, target_mask),
        }
        row["seconds"][name] = res.timings["total_s"]
    return row


def run_reconstruction(
    model,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    num_faces: int = 20,
    seed: int = 0,
    sigma: float = 1.0,
    width: int = 128,
    light: str | torch.Tensor = "side",
    target_bake: Mapping[str, Any] | None = None,
    transfer=None,
    checkpoint: str | None = None,
    train: Mapping[str, Any] | None = None,
    schedule=None,
    loss=None,
    fitter: Mapping[str, Any] | None = None,
    use_landmarks: bool = True,
    camera: Mapping[str, Any] | None = None,
    face_regions: Sequence[str] = ("face",),
    alpha: float = 0.05,
    save_images: bool = True,
    progress: bool = True,
) -> dict:
    """Run the Table 2 experiment; write the table, per-face errors, plots; return the metrics.

    Args:
        model: the morphable model.
        output_dir: artefacts (Hydra's run dir).
        cache_dir: cache of baked training sets (for in-process MoMo-PRT training).
        num_faces: random faces (the paper: 20).
        seed: seeds the faces (face ``i`` uses ``seed + i``).
        sigma: standard deviation of the sampled coefficients.
        width: image size (square).
        light: SH light of the targets (a preset name or ``(K, 3)``); default the shadowing side light.
        target_bake: :func:`~momoprt_torch.prt.bake_transfer` options of the target bakes (``kind``,
            ``num_rays``, ``regions``: baked vertices, ``null`` = all).
        transfer: a :class:`~momoprt_torch.TransferRegression` (else ``checkpoint``, else trained).
        checkpoint: path of a MoMo-PRT checkpoint.
        train: in-process training options (see :func:`ensure_transfer`).
        schedule: the fitting schedule (default ``configs/fit/reconstruction``: pose fixed at the truth).
        loss: a :class:`~momoprt_torch.fitting.FitLoss`.
        fitter: further :class:`~momoprt_torch.fitting.Fitter` options (``image_regions``, ``per_pixel``, ...).
        use_landmarks: give the fits the exact projected landmarks (a weak anchor in the schedule).
        camera: :func:`~momoprt_torch.fitting.fitter.default_camera` options.
        face_regions: model regions of the shape and texture errors (and of the target's image mask).
        alpha: significance level of the table's stars.
        save_images: write target / fit images of every face.
        progress: progress bars.

    Returns:
        The metrics dict (``tests`` per metric, ``means``, ``goals``, ``per_face``, timings).
    """
    from ..fitting import Schedule, fit
    from ..fitting.fitter import default_camera
    from ..io import write_image
    from ..prt import bake_transfer
    from ..render import interpolate, render

    t_start = time.perf_counter()
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    dt = model.dtype
    light_t = light_preset(light, dtype=dt) if isinstance(light, str) else light.to(dt)
    bands = math.isqrt(light_t.shape[0])
    target_bake = {"kind": "matrix", "num_rays": 1024, "regions": None, "workers": 1, **dict(target_bake or {})}
    if transfer is None:
        transfer, transfer_info = ensure_transfer(model, checkpoint, output_dir, cache_dir, train, progress)
    else:
        transfer_info = {"checkpoint": None, "trained": False, "given": True}
    schedule = Schedule.coerce(schedule)
    fitter = {"image_regions": list(face_regions), **dict(fitter or {})}
    cam = default_camera(model, width, **dict(camera or {}))
    face_v = model.region_mask(list(face_regions))
    region_w = face_v.to(dt).reshape(-1, 1)
    rows: list[dict] = []
    pose = {"axis_angle": torch.zeros(3, dtype=dt), "translation": torch.zeros(3, dtype=dt)}
    from tqdm.auto import tqdm

    bake_s = []
    for i in tqdm(range(num_faces), desc="reconstruction: faces", disable=not progress):
        gen = torch.Generator().manual_seed(int(seed) + i)
        c = model.sample(gen, batch=1, sigma=float(sigma))
        verts = model(c["shape"], c["expression"])
        albedo = model.albedo(c["color"])
        regions = target_bake.get("regions")
        mask = model.region_mask(list(regions)).cpu() if regions else None
        t0 = time.perf_counter()
        baked = bake_transfer(verts[0].detach().cpu(), model.faces.cpu(), bands=bands, kind=target_bake["kind"],
                              num_rays=int(target_bake["num_rays"]), vertex_mask=mask,
                              workers=int(target_bake.get("workers", 1)), seed=1000 + i, progress=False,
                              return_ao=False)
        bake_s.append(time.perf_counter() - t0)
        out = render(verts, model.faces, albedo, light_t, cam, shading="full_prt",
                     transfer=baked.transfer.to(dt), transfer_vertices=baked.vertex_index,
                     per_pixel=bool(fitter.get("per_pixel", True)))
        target = out.image
        face_px = (interpolate(region_w, out.fragments)[0, ..., 0] > 0.5) & out.mask[0]
        lms = cam.project_points(verts[:, model.landmarks.clamp_min(0)])[0]
        lms = torch.where((model.landmarks >= 0)[:, None], lms, torch.full_like(lms, float("nan")))
        truth = {"vertices": verts[0].detach(), "albedo": albedo[0].detach(), "light": light_t}
        fits = {}
        for name in ("local", "momo_prt"):
            fits[name] = fit(target, model, cam, lms if use_landmarks else None, shading=name,
                             transfer=transfer if name == "momo_prt" else None, schedule=schedule, loss=loss,
                             init=pose, init_pose="none", progress=False, **fitter)
        row = _face_rows(i, truth, fits, face_v, face_px, target[0])
        row["coefficients"] = {k: v[0].tolist() for k, v in c.items()}
        row["iterations"] = {k: r.timings["iterations"] for k, r in fits.items()}
        rows.append(row)
        log.info("face %d: shape %.3f -> %.3f mm, image %.4f -> %.4f", i, row["local"]["shape"],
                 row["momo_prt"]["shape"], row["local"]["image"], row["momo_prt"]["image"])
        if save_images:
            folder = output_dir / "faces"
            write_image(folder / f"face{i:02d}_target.png", target[0])
            for name, r in fits.items():
                write_image(folder / f"face{i:02d}_{name}.png", r.image[0])

    tests = {m: wilcoxon_tests([r["local"][m] for r in rows], [r["momo_prt"][m] for r in rows]) for m in METRICS}
    shape_t, image_t = tests["shape"], tests["image"]
    goals = {
        "shape_significant": bool(math.isfinite(shape_t["p_less"]) and shape_t["p_less"] < alpha),
        "image_significant": bool(math.isfinite(image_t["p_less"]) and image_t["p_less"] < alpha),
        "shape_at_least_15_percent_lower": bool(shape_t["relative_change_of_means"] <= -0.15),
    }
    table = table_markdown(rows, tests, alpha)
    plot = paired_plot(rows, output_dir / "paired_errors.png", tests)
    metrics = {
        "model": model.summary(),
        "num_faces": num_faces,
        "width": width,
        "light": light if isinstance(light, str) else "custom",
        "target_bake": target_bake,
        "transfer": {**transfer_info, "coefficients": getattr(transfer, "coefficient_names", None),
                     "kind": getattr(transfer, "kind", None)},
        "schedule": [s.name for s in schedule.stages],
        "fitter": fitter,
        "use_landmarks": use_landmarks,
        "tests": tests,
        "means": {m: {"local": tests[m]["mean_local"], "momo_prt": tests[m]["mean_momo_prt"]} for m in METRICS},
        "goals": goals,
        "table": table,
        "plot": str(plot),
        "timings": {"total_s": time.perf_counter() - t_start,
                    "mean_target_bake_s": float(sum(bake_s) / max(len(bake_s), 1)),
                    "mean_fit_s": {n: float(sum(r["seconds"][n] for r in rows) / max(len(rows), 1))
                                   for n in ("local", "momo_prt")}},
    }
    (output_dir / "per_face.json").write_text(json.dumps(rows, indent=1))
    (output_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str))
    report = [f"# Table 2 reproduction: {model.name}, {num_faces} faces, {width} px, {metrics['light']} light", "",
              ("Means over faces of RMS errors; `*`: MoMo-PRT significantly lower (Wilcoxon signed-rank, "
               f"one-sided p < {alpha})."), "", table, "", f"Goals: {goals}", "",
              f"MoMo-PRT: {metrics['transfer']}", "", "![paired errors](paired_errors.png)", ""]
    (output_dir / "table2.md").write_text("\n".join(report))
    return metrics
