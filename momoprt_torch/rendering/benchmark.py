"""Speed of rasterization and of a full fitting iteration, beside embree primary rays on the same camera.

Used by ``scripts/benchmark_render.py``. Every figure is the median over ``repeats`` runs (after two
warm-ups) of both wall time and process CPU time; CPU time is robust to other jobs on a shared machine
(with one thread it equals the work done). Embree (embreex, one thread) traces one primary ray per pixel
centre of the same camera; the ratio rasterizer / embree is the figure of merit.
"""

from __future__ import annotations

import logging
import platform
from collections.abc import Callable

import numpy as np
import torch
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from ..morphable import load_model
from ..sh import light_preset
from ..timing import time_call
from ..transfer import TransferRegression
from .camera import Camera, framing_camera
from .rasterizer import rasterize, rasterize_triangle_ids
from .renderer import render

__all__ = ["embree_primary_rays", "markdown_report", "median_ms", "run_benchmark"]

logger = logging.getLogger(__name__)


def median_ms(fn: Callable[[], object], repeats: int) -> dict[str, float]:
    """Median wall and CPU milliseconds of ``fn()`` over ``repeats`` runs after two warm-ups."""
    stats = time_call(fn, repeats, warmup=2)
    return {"wall_ms": stats["wall"].median * 1e3, "cpu_ms": stats["cpu"].median * 1e3}


def embree_primary_rays(vertices: torch.Tensor, faces: torch.Tensor, camera: Camera):
    """An embree scene of the mesh and a function tracing the camera's primary rays (returns ids)."""
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, vertices.detach().cpu().numpy().astype(np.float32),
                 faces.cpu().numpy().astype(np.int32))
    o, d = camera.pixel_rays()
    o = np.ascontiguousarray(o.reshape(-1, 3).detach().cpu().numpy().astype(np.float32))
    d = np.ascontiguousarray(d.reshape(-1, 3).detach().cpu().numpy().astype(np.float32))
    return lambda: scene.run(o, d)


def _load(name: str, ict_path: str | None):
    if name == "ict":
        # the whole mesh (26,719 vertices, 52,220 triangles), 20 identity + 10 expression components
        return load_model("ict", path=ict_path, regions=None, identities=20, expressions=10), None
    if name == "synthetic":
        return load_model("synthetic"), None
    return None, f"unknown mesh {name!r}"


def _transfer(model, kind: str, params: int, checkpoint: str | None):
    if checkpoint:
        return TransferRegression.load(checkpoint, model=model)
    coeffs = [("shape", i) for i in range(min(3, model.num_shape))] + [
        ("expression", i) for i in range(min(3, model.num_expression))
    ]
    coeffs = coeffs[:params]
    reg = TransferRegression(model.num_vertices, bands=3, kind=kind, coefficients=coeffs)
    with torch.no_grad():
        reg.basis.normal_(0.0, 0.01, generator=torch.Generator().manual_seed(0))
    return reg


class _FitStep:
    """One analysis-by-synthesis iteration: coefficients -> vertices -> normals -> transfer -> shading
    -> raster -> image -> loss -> backward (to shape, expression, colour, light and pose)."""

    def __init__(self, model, reg, light, camera, height, cull, shading="momo_prt"):
        dt = model.dtype
        self.model, self.reg, self.camera, self.cull, self.shading = model, reg, camera, cull, shading
        self.shape = torch.zeros(1, model.num_shape, dtype=dt, requires_grad=True)
        self.expr = torch.zeros(1, model.num_expression, dtype=dt, requires_grad=True)
        self.color = torch.zeros(1, model.num_color, dtype=dt, requires_grad=True)
        self.light = light.clone().requires_grad_(True)
        self.aa = torch.zeros(1, 3, dtype=dt, requires_grad=True)
        self.tr = torch.zeros(1, 3, dtype=dt, requires_grad=True)
        self.target = torch.rand(1, height, camera.width, 3, generator=torch.Generator().manual_seed(0),
                                 dtype=dt)

    def loss(self) -> torch.Tensor:
        v = self.model(self.shape, self.expr)
        cam = self.camera.with_pose(self.aa, self.tr)
        kw = {}
        if self.shading != "local":
            kw = {"transfer": self.reg, "theta": self.reg.theta_from_coefficients(self.shape, self.expr)}
        out = render(v, self.model.faces, self.model.albedo(self.color), self.light, cam,
                     shading=self.shading, cull_backfaces=self.cull, **kw)
        return ((out.image - self.target) ** 2).mean()

    def step(self) -> torch.Tensor:
        loss = self.loss()
        loss.backward()
        for p in (self.shape, self.expr, self.color, self.light, self.aa, self.tr):
            p.grad = None
        return loss

    def forward(self) -> torch.Tensor:
        with torch.no_grad():
            return self.loss()


def _fit_step(model, reg, light, camera, height, cull, shading="momo_prt"):
    """``(forward, step)`` of a :class:`_FitStep`: the loss without gradients, and one iteration."""
    fs = _FitStep(model, reg, light, camera, height, cull, shading)
    return fs.forward, fs.step


def run_benchmark(
    meshes=("ict", "synthetic"),
    ict_path: str | None = None,
    resolutions=(256, 512),
    threads=(1, 2),
    repeats: int = 15,
    transfer: dict | None = None,
    cull_backfaces=(False, True),
) -> dict:
    """Run every figure; returns a JSON-serialisable dict (see :func:`markdown_report`)."""
    transfer = dict(transfer or {})
    params = int(transfer.get("params", 6))
    kinds = list(transfer.get("kinds", ["vector", "matrix"]))
    checkpoint = transfer.get("checkpoint")
    results = {
        "machine": {"python": platform.python_version(), "torch": torch.__version__,
                    "cpu_count": __import__("os").cpu_count(),
                    "processor": platform.processor() or platform.machine()},
        "repeats": repeats, "rows": [], "skipped": {},
    }
    old_threads = torch.get_num_threads()
    try:
        for name in meshes:
            model, why = _load(name, ict_path)
            if model is None:
                logger.info("skipping %s: %s", name, why)
                results["skipped"][name] = why
                continue
            v = model.mean
            ext = float((v.amax(0) - v.amin(0))[:2].max())
            regs = {k: _transfer(model, k, params, checkpoint) for k in kinds}
            light = light_preset("side", dtype=model.dtype)
            for res in resolutions:
                cam = framing_camera(v, res, distance=700.0, field_of_view_mm=1.06 * ext)
                trace = embree_primary_rays(v, model.faces, cam)
                hits = trace().reshape(res, res)
                for nt in threads:
                    torch.set_num_threads(int(nt))
                    emb = median_ms(trace, repeats)
                    vc = cam.world_to_camera(v)
                    for cull in cull_backfaces:
                        row = {"mesh": name, "vertices": model.num_vertices, "faces": model.num_faces,
                               "resolution": res, "threads": int(nt), "cull_backfaces": bool(cull),
                               "coverage": float((hits >= 0).mean()), "embree": emb}
                        faces = model.faces
                        ids = rasterize_triangle_ids(vc, faces, cam, cull_backfaces=cull)[0].numpy()
                        row["agreement_with_embree"] = float((ids == hits).mean())
                        row["rasterize_ids"] = median_ms(
                            lambda vc=vc, f=faces, c=cam, k=cull: rasterize_triangle_ids(
                                vc, f, c, cull_backfaces=k
                            ),
                            repeats,
                        )
                        row["rasterize"] = median_ms(
                            lambda v=v, f=faces, c=cam, k=cull: rasterize(v, f, c, cull_backfaces=k), repeats)
                        for kind, reg in regs.items():
                            fwd, step = _fit_step(model, reg, light, cam, res, cull)
                            row[f"forward_momo_prt_{kind}"] = median_ms(fwd, repeats)
                            row[f"forward_backward_momo_prt_{kind}"] = median_ms(step, repeats)
                        fwd, step = _fit_step(model, None, light, cam, res, cull, shading="local")
                        row["forward_local"] = median_ms(fwd, repeats)
                        row["forward_backward_local"] = median_ms(step, repeats)
                        # one thread: CPU time (robust to other jobs); more threads: wall time (CPU time
                        # adds the threads up). Embree traces on one thread: wall = CPU.
                        clock = "cpu_ms" if nt == 1 else "wall_ms"
                        for key in list(row):
                            if isinstance(row[key], dict) and key != "embree":
                                row[key]["ratio_to_embree"] = row[key][clock] / max(emb["cpu_ms"], 1e-9)
                                row[key]["clock"] = clock
                        results["rows"].append(row)
                        logger.info("%s %dpx threads=%d cull=%s: raster %.1f ms (embree %.1f ms), "
                                    "fwd+bwd %.1f ms",
                                    name, res, nt, cull, row["rasterize_ids"]["cpu_ms"], emb["cpu_ms"],
                                    row.get("forward_backward_momo_prt_vector",
                                            row["forward_backward_local"])["cpu_ms"])
    finally:
        torch.set_num_threads(old_threads)
    results["goals"] = _goals(results["rows"])
    return results


def _goals(rows: list[dict]) -> dict:
    """The issue's goals on the ICT mesh at 256 x 256 (rasterize within 3x of embree; a MoMo-PRT
    forward+backward iteration under 60 ms), checked on each measured configuration."""
    out = []
    for r in rows:
        if r["mesh"] != "ict" or r["resolution"] != 256:
            continue
        ratio = r["rasterize_ids"]["ratio_to_embree"]
        fb = r.get("forward_backward_momo_prt_vector", r["forward_backward_local"])
        ms = fb[fb["clock"]]
        out.append({"threads": r["threads"], "cull_backfaces": r["cull_backfaces"],
                    "raster_ratio": ratio, "raster_within_3x": ratio <= 3.0,
                    "fit_iteration_ms": ms, "clock": fb["clock"], "fit_under_60ms": ms < 60.0})
    return {"ict_256": out}


def _timing_cell(row: dict, key: str) -> str:
    if key not in row:
        return "-"
    c = row[key]
    s = f"{c['cpu_ms']:.1f} ({c['wall_ms']:.1f})"
    return s + (f" {c['ratio_to_embree']:.2f}x" if "ratio_to_embree" in c else "")


def markdown_report(results: dict) -> str:
    """The results as markdown tables (CPU ms, medians; x = ratio to embree on the same camera)."""
    intro = (f"Machine: {results['machine']}; medians of {results['repeats']} runs; CPU time "
             "(process) in ms, "
             "wall time in parentheses; `x` = ratio to embree primary rays (one thread) on the same camera, "
             "by CPU time for 1 torch thread and by wall time for more.")
    lines = ["# Renderer benchmark", "", intro, ""]
    if results["skipped"]:
        lines += [f"Skipped: {results['skipped']}", ""]
    header = ("| mesh | px | threads | cull | coverage | ids = embree | embree | rasterize ids | "
              "rasterize (+bary) |"
              " fwd local | fwd+bwd local | fwd MoMo-PRT vec | fwd+bwd MoMo-PRT vec | fwd MoMo-PRT mat | "
              "fwd+bwd MoMo-PRT mat |")
    lines += [header,
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    cell = _timing_cell
    for r in results["rows"]:
        lines.append(
            f"| {r['mesh']} ({r['faces']} tris) | {r['resolution']} | {r['threads']} | "
            f"{'yes' if r['cull_backfaces'] else 'no'} "
            f"| {r['coverage']:.0%} | {r['agreement_with_embree']:.2%} | {cell(r, 'embree')} | "
            f"{cell(r, 'rasterize_ids')} "
            f"| {cell(r, 'rasterize')} | {cell(r, 'forward_local')} | {cell(r, 'forward_backward_local')} "
            f"| {cell(r, 'forward_momo_prt_vector')} | {cell(r, 'forward_backward_momo_prt_vector')} "
            f"| {cell(r, 'forward_momo_prt_matrix')} | {cell(r, 'forward_backward_momo_prt_matrix')} |")
    goals = results.get("goals", {}).get("ict_256", [])
    if goals:
        lines += ["", "Goals (ICT, 256 x 256): rasterize within 3x of embree; MoMo-PRT fit iteration < 60 ms",
                  "", "| threads | cull | raster / embree | within 3x | fwd+bwd ms | clock | < 60 ms |",
                  "|---|---|---|---|---|---|---|"]
        for g in goals:
            lines.append(f"| {g['threads']} | {'yes' if g['cull_backfaces'] else 'no'} | "
                         f"{g['raster_ratio']:.2f} | "
                         f"{'yes' if g['raster_within_3x'] else 'NO'} | {g['fit_iteration_ms']:.1f} | "
                         f"{g['clock']} | "
                         f"{'yes' if g['fit_under_60ms'] else 'NO'} |")
    return "\n".join(lines) + "\n"
