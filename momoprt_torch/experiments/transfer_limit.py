"""The transfer at its limit: time against error of a compressed, pruned MoMo-PRT regression.

An all-component regression (``P`` = every identity and expression mode) streams ``(P + 1) V D`` numbers per
evaluation. Two knobs make it cheap (:meth:`~momoprt_torch.TransferRegression.compress`: ``R`` shared transfer
modes instead of ``P`` weights; :meth:`~momoprt_torch.TransferRegression.prune`: drop rows that stay
unshadowed over the coefficient range, which the local model then shades), and the renderer pays for ``T l``
only on the remaining rows. For every setting this study measures, side by side and round robin (CPU time, one
thread):

* ``regression``: one evaluation ``T(theta)`` of the module (``B = 1``);
* ``frame``: a 256 px per-pixel frame with that transfer, and its ratio to the local model's frame;
* ``bake``: an embree bake of the same shape at the ray count of the 1 % goal (one process), and the ratio
  bake / regression;
* ``error``: RMS image difference (linear, % of white, face pixels) against the uncompressed regression on
  held-out faces where every component varies, under the side and the ambient light.

``python scripts/transfer_limit.py momo_prt.checkpoint=<all-component checkpoint>`` writes
``transfer_limit.{json,md,png}`` and ``metrics.json``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import torch

from ..metrics import masked_rms
from ..morphable import MorphableModel
from ..plotting import save_figure
from ..prt import bake_transfer
from ..rendering import face_camera, render
from ..sh import light_preset
from ..timing import machine_info, time_once, time_round_robin, torch_threads
from ..transfer import TransferRegression

log = logging.getLogger(__name__)

__all__ = [
    "TransferLimitSettings",
    "held_out_faces",
    "measure_variants",
    "run_transfer_limit",
    "variants",
    "write_outputs",
]


@dataclass
class TransferLimitSettings:
    """What the study varies and how it measures (``configs/transfer_limit.yaml``)."""

    ranks: Sequence[int] = (4, 8, 16, 32)
    tolerances: Sequence[float] = (0.005, 0.01, 0.02, 0.05)
    # faces (seeded apart from the evaluation faces) the pruning deviation is measured on
    prune_samples: int = 64
    faces: int = 4
    seed: int = 100
    reference_rays: int = 512
    width: int = 256
    lights: Sequence[str] = ("side", "ambient")
    bake_rays: int = 128
    shadow_modes: Sequence[str] = ("pixel", "vertex")  # render's shadow_per_pixel True / False
    repeats: int = 15
    goals: dict = field(default_factory=lambda: {"regression_ms": 2.0, "error_percent": 0.05,
                                                 "frame_ratio": 1.15, "bake_ratio": 500.0})


def held_out_faces(model: MorphableModel, count: int, seed: int) -> list[dict[str, torch.Tensor]]:
    """``count`` random faces with every shape and expression component varying (seeded)."""
    g = torch.Generator().manual_seed(int(seed))
    return [model.sample(g) for _ in range(int(count))]


def variants(reg: TransferRegression, ranks: Sequence[int], tolerances: Sequence[float],
             theta: torch.Tensor) -> dict[str, TransferRegression]:
    """The uncompressed module, every rank, every pruning tolerance (deviations measured on ``theta``), and
    each rank with each tolerance."""
    out = {"full": reg}
    for r in ranks:
        out[f"rank {r}"] = reg.compress(int(r))
    dev = {name: m.shadow_deviation(theta) for name, m in out.items()}
    for t in tolerances:
        for name in list(dev):
            keep = dev[name] > float(t)
            label = f"prune {t:g}" if name == "full" else f"{name}, prune {t:g}"
            out[label] = out[name].subset(keep if bool(keep.any()) else torch.arange(1))
    return out


def _frame(model, reg, coeffs, light, camera, shadow: str = "pixel"):
    v = model(coeffs["shape"], coeffs["expression"])
    if reg is None:
        return render(v, model.faces, model.albedo(), light, camera)
    theta = reg.theta_from_coefficients(coeffs["shape"], coeffs["expression"])
    return render(v, model.faces, model.albedo(), light, camera, shading="momo_prt", transfer=reg,
                  theta=theta, shadow_per_pixel=shadow == "pixel")


def _split(name: str) -> tuple[str, str]:
    """``"rank 8 | vertex shadow"`` -> ``("rank 8", "vertex")``."""
    base, _, mode = name.partition(" | ")
    return base, mode.removesuffix(" shadow") or "pixel"


def _named(mods: dict[str, TransferRegression], modes: Sequence[str]) -> dict[str, TransferRegression]:
    return {name if mode == "pixel" else f"{name} | {mode} shadow": m for mode in modes
            for name, m in mods.items()}


def _reference(model, reg, coeffs, rays: int):
    """Full PRT of one face: an embree bake of its exact shape on the regression's rows."""
    v = model(coeffs["shape"], coeffs["expression"])[0]
    mask = torch.zeros(model.num_vertices, dtype=torch.bool)
    mask[reg.vertex_index] = True
    return bake_transfer(v, model.faces, kind=reg.kind, bands=reg.bands, num_rays=int(rays), vertex_mask=mask,
                         workers=1, progress=False)


def _errors(model, mods: dict[str, TransferRegression], faces, lights: dict, camera, rays: int,
            modes: Sequence[str] = ("pixel",)) -> dict[str, dict[str, float]]:
    """RMS image differences (face pixels, linear, relative to white), averaged over the faces: of every
    module to the uncompressed regression (``<light>``: what compression and pruning cost) and of every module
    and the
    local model to full PRT (``<light>_truth``)."""
    named = _named(mods, modes)
    names = [*named, "local"]
    out = {name: {f"{lt}{x}": 0.0 for lt in lights for x in ("", "_truth")} for name in names}
    with torch.no_grad():
        for c in faces:
            baked = _reference(model, mods["full"], c, rays)
            v = model(c["shape"], c["expression"])
            for lt, light in lights.items():
                truth = render(v, model.faces, model.albedo(), light, camera, shading="full_prt",
                               transfer=baked.transfer, transfer_vertices=baked.vertex_index)
                ref = _frame(model, mods["full"], c, light, camera)
                for name in names:
                    img = _frame(model, named.get(name), c, light, camera, _split(name)[1]).image[0]
                    out[name][lt] += masked_rms(img, ref.image[0], ref.mask[0]) / len(faces)
                    out[name][f"{lt}_truth"] += masked_rms(img, truth.image[0], truth.mask[0]) / len(faces)
    return out


def measure_variants(model: MorphableModel, mods: dict[str, TransferRegression],
                     settings: TransferLimitSettings
                     ) -> list[dict]:
    """One row per module: sizes, regression / frame / bake times, image errors (see the module doc)."""
    faces = held_out_faces(model, settings.faces, settings.seed)
    camera = face_camera(settings.width, distance=600.0, field_of_view_mm=260.0)
    lights = {name: light_preset(name) for name in settings.lights}
    errors = _errors(model, mods, faces, lights, camera, settings.reference_rays, settings.shadow_modes)
    named = _named(mods, settings.shadow_modes)
    c = faces[0]
    side = lights.get("side", next(iter(lights.values())))
    fns = {"local": partial(_frame, model, None, c, side, camera)}
    for name, reg in mods.items():
        fns[f"regression/{name}"] = partial(reg, reg.theta_from_coefficients(c["shape"], c["expression"]))
    for name, reg in named.items():
        fns[f"frame/{name}"] = partial(_frame, model, reg, c, side, camera, _split(name)[1])
    with torch.no_grad():
        times = time_round_robin(fns, repeats=settings.repeats, warmup=2, clock="cpu")
        v = model(c["shape"], c["expression"])[0]
        full = mods["full"]
        mask = torch.zeros(model.num_vertices, dtype=torch.bool)
        mask[full.vertex_index] = True
        bake_s, _ = time_once(lambda: bake_transfer(v, model.faces, kind=full.kind, bands=full.bands,
                                                    num_rays=settings.bake_rays, vertex_mask=mask, workers=1,
                                                    progress=False), clock="cpu")
    local = times["local"].median
    rows = [{"variant": "local", "shadow": "", "rows": 0, "rank": 0, "params": 0, "basis_mb": 0.0,
             "regression_ms": 0.0,
             "frame_ms": 1e3 * local, "frame_ratio": 1.0, "bake_ms": 1e3 * bake_s, "bake_ratio": float("inf"),
             **{f"error_{k}": 100 * e for k, e in errors["local"].items()}}]
    for name, reg in named.items():
        t_reg = times[f"regression/{_split(name)[0]}"].median
        rows.append({
            "variant": name, "shadow": _split(name)[1], "rows": reg.num_vertices, "rank": reg.rank,
            "params": reg.num_params,
            "basis_mb": reg.basis.numel() * reg.basis.element_size() / 2**20,
            "regression_ms": 1e3 * t_reg, "frame_ms": 1e3 * times[f"frame/{name}"].median,
            "frame_ratio": times[f"frame/{name}"].median / local, "bake_ms": 1e3 * bake_s,
            "bake_ratio": bake_s / t_reg,
            **{f"error_{k}": 100 * e for k, e in errors[name].items()},
        })
    return rows


def _cost(row: dict, full: dict) -> float:
    """What compression / pruning costs, in % of white: the worst light's increase of the error against full
    PRT over the uncompressed regression's (a change that removes regression noise costs nothing)."""
    keys = [k for k in row if k.startswith("error_") and k.endswith("_truth")]
    return max(row[k] - full[k] for k in keys)


def _meets(row: dict, goals: dict) -> bool:
    return (row["variant"] != "local" and 0 < row["regression_ms"] <= goals["regression_ms"]
            and row["cost"] <= goals["error_percent"] and row["frame_ratio"] <= goals["frame_ratio"]
            and row["bake_ratio"] >= goals["bake_ratio"])


def write_outputs(rows: list[dict], settings: TransferLimitSettings, info: dict,
                  output_dir: str | Path) -> dict:
    """``transfer_limit.{json,md,png}`` and ``metrics.json``; returns the metrics."""
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    goals = settings.goals
    full = next(r for r in rows if r["variant"] == "full")
    for r in rows:
        r["cost"] = _cost(r, full)
    meeting = [r for r in rows if _meets(r, goals)]
    best = min(meeting, key=lambda r: r["regression_ms"]) if meeting else None
    metrics = {"settings": asdict(settings), "rows": rows, "info": info, "machine": machine_info(),
               "meets_all_goals": [r["variant"] for r in meeting], "pick": best}
    (out / "transfer_limit.json").write_text(json.dumps(metrics, indent=1, default=str))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=str))
    err_cols = [k for k in rows[0] if k.startswith("error_")]
    head = ["variant", "rows", "rank", "basis MB", "regression ms", "frame ms", "frame / local", "bake ms",
            "bake / regression", *[_error_label(c) for c in err_cols], "cost %", "all goals"]
    intro = (f"Goals: regression <= {goals['regression_ms']} ms, cost <= {goals['error_percent']} % (the "
             "increase of the worst light's image error against full PRT over the uncompressed "
             "regression's), "
             f"frame <= {goals['frame_ratio']}x local, bake / regression >= "
             f"{goals['bake_ratio']}x (bake: {settings.bake_rays} rays, one process). CPU time, 1 "
             "thread, medians "
             f"of {settings.repeats} round-robin repeats; {settings.faces} held-out faces, every "
             "component varying; "
             f"full PRT: {settings.reference_rays}-ray bakes; pruning measured on {settings.prune_samples} "
             "other faces.")
    lines = [f"# The transfer at its limit: {info.get('model')} ({info.get('checkpoint')})", "", intro,
             "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join([
            r["variant"], str(r["rows"]), str(r["rank"]), f"{r['basis_mb']:.1f}", f"{r['regression_ms']:.2f}",
            f"{r['frame_ms']:.1f}", f"{r['frame_ratio']:.2f}", f"{r['bake_ms']:.0f}",
            f"{r['bake_ratio']:.0f}",
            *[f"{r[c]:.4f}" for c in err_cols], f"{r['cost']:.4f}", "yes" if r in meeting else ""]) + " |")
    lines += ["", f"Pick (fastest regression meeting every goal): {best['variant'] if best else 'none'}", "",
              "![time against error](transfer_limit.png)", ""]
    (out / "transfer_limit.md").write_text("\n".join(lines))
    plot_time_against_error(rows, out / "transfer_limit.png", goals)
    return metrics


def _error_label(key: str) -> str:
    light = key[len("error_"):].removesuffix("_truth")
    return f"{light} vs full PRT %" if key.endswith("_truth") else f"{light} vs uncompressed %"


def plot_time_against_error(rows: list[dict], path: str | Path, goals: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in rows:
        if r["variant"] == "local":
            continue
        err = max(v for k, v in r.items() if k.startswith("error_") and k.endswith("_truth"))
        marker = "*" if r["variant"] == "full" else "o" if "prune" not in r["variant"] else "s"
        ax.scatter(r["frame_ratio"], err, marker=marker, c="C1" if r["shadow"] == "vertex" else "C0", s=18)
        ax.annotate(r["variant"].replace(" shadow", ""), (r["frame_ratio"], err), fontsize=5)
    ax.axvline(goals["frame_ratio"], color="grey", ls="--", lw=0.8)
    ax.set(xlabel="frame time / local frame (CPU, 1 thread; orange: shadow per vertex)",
           ylabel="image error vs full PRT (% of white, worst light)")
    ax.set_title("MoMo-PRT transfer: compression rank and pruning tolerance")
    return save_figure(fig, path)


def run_transfer_limit(model: MorphableModel, reg: TransferRegression, output_dir: str | Path,
                       settings: TransferLimitSettings | None = None, checkpoint: str = "") -> dict:
    """Build the variants, measure them (1 torch thread) and write the outputs; returns the metrics."""
    settings = settings or TransferLimitSettings()
    reg.check_model(model)
    if reg.kind != "matrix":
        raise ValueError("transfer_limit: prune needs matrix transfer; got a vector checkpoint")
    with torch_threads(1):
        samples = held_out_faces(model, settings.prune_samples, settings.seed + 10_000)
        theta = torch.cat([reg.theta_from_coefficients(c["shape"], c["expression"]) for c in samples])
        mods = variants(reg, settings.ranks, settings.tolerances, theta)
        rows = measure_variants(model, mods, settings)
    info = {"model": model.name, "model_hash": model.model_hash(), "checkpoint": str(checkpoint),
            "params": reg.num_params, "rows": reg.num_vertices}
    return write_outputs(rows, settings, info, output_dir)
