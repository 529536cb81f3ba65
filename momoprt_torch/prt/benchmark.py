"""Bake benchmarks: tracing cost against bookkeeping, process scaling, irradiance error against ray count.

Timings on a shared machine are noisy, so every comparison is measured side by side in one run, repeated,
and reported as medians of ratios. Used by ``scripts/benchmark_bake.py``.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Sequence

import numpy as np
import torch

from ..metrics import relative_rms
from ..radiance import transfer_irradiance
from ..sh import light_preset
from ..timing import process_cpu_seconds
from . import trace
from .bake import MAX_RAYS_PER_BLOCK, BakePool, bake_transfer
from .sampling import local_directions, vertex_rotations_np

__all__ = ["convergence", "markdown_tables", "raw_trace_seconds", "scaling", "throughput"]


def raw_trace_seconds(vertices, faces, normals, index, kind, num_rays, seed, offset, chunk_size) -> float:
    """Seconds of the bare embree ``occluded`` query on exactly the rays a bake casts (ray generation
    untimed)."""
    verts = vertices.detach().double().numpy()
    nrm = normals.detach().double().numpy()
    scene = trace.build_scene(verts.astype(np.float32), faces.numpy().astype(np.int32))
    local = local_directions(num_rays, kind).astype(np.float32)
    idx = index.numpy()
    total = 0.0
    for s in range(0, idx.size, chunk_size):
        c = idx[s:s + chunk_size]
        rot = vertex_rotations_np(nrm[c], seed, c)
        rot_t = np.ascontiguousarray(rot.astype(np.float32).transpose(0, 2, 1))
        origins = (verts[c] + offset * rot[:, :, 2]).astype(np.float32)
        per = max(1, MAX_RAYS_PER_BLOCK // num_rays)
        for v0 in range(0, c.size, per):
            v1 = min(c.size, v0 + per)
            for s0, s1 in trace.chunk_rays(num_rays, MAX_RAYS_PER_BLOCK):
                dirs = np.matmul(local[None, s0:s1], rot_t[v0:v1]).reshape(-1, 3)
                orig = np.repeat(origins[v0:v1], s1 - s0, axis=0)
                t0 = time.perf_counter()
                trace.occluded(scene, orig, dirs)
                total += time.perf_counter() - t0
    return total


def throughput(vertices, faces, normals, index, *, bands: int, kind: str, num_rays: int, repeats: int = 3,
               seed: int = 0) -> dict:
    """Bake rays/s against the raw embree query on the same rays, interleaved, ``repeats`` times."""
    rows = []
    for _ in range(repeats):
        timing: dict = {}
        res = bake_transfer(vertices, faces, normals, bands=bands, kind=kind, num_rays=num_rays,
                            vertex_mask=index, seed=seed, progress=False, timing=timing)
        raw = raw_trace_seconds(vertices, faces, normals, index, kind, num_rays, seed,
                                res.settings.offset, res.settings.chunk_size)
        rays = res.num_rays_traced
        rows.append({
            "bake_s": timing["total"], "trace_in_bake_s": timing["trace"], "raw_trace_s": raw,
            "bake_mrays_s": rays / timing["total"] / 1e6, "raw_mrays_s": rays / raw / 1e6,
            "overhead_vs_raw": timing["total"] / raw - 1.0,
            "overhead_vs_in_bake_trace": timing["total"] / timing["trace"] - 1.0,
        })
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    return {"kind": kind, "bands": bands, "num_rays": num_rays, "vertices": int(index.numel()),
            "rays": int(index.numel()) * num_rays, "repeats": rows, "median": med}


def _cpu_ticks() -> tuple[int, int]:
    """Idle (idle + iowait) and total CPU ticks of the machine so far, from ``/proc/stat``."""
    with open("/proc/stat") as f:
        vals = [int(x) for x in f.readline().split()[1:]]
    return vals[3] + vals[4], sum(vals)


def idle_fraction(seconds: float = 1.0) -> float:
    """Fraction of CPU time the whole machine spent idle over ``seconds`` (Linux ``/proc/stat``)."""
    try:
        i0, t0 = _cpu_ticks()
        time.sleep(seconds)
        i1, t1 = _cpu_ticks()
    except OSError:
        return math.nan
    return (i1 - i0) / max(1, t1 - t0)


def scaling(vertices, faces, normals, index, *, bands: int, kind: str, num_rays: int, workers: int = 2,
            repeats: int = 3, seed: int = 0, wait_idle: float = 0.0) -> dict:
    """Wall time of a bake in 1 process against ``workers`` processes (pool started outside the timing),
    interleaved; also checks that both give the same bits.

    Wall-clock speedups need idle cores, which a shared machine rarely has, so the CPU time of every
    process is recorded too: ``cpu_ratio`` = (CPU of all processes of the parallel bake) / (CPU of the
    single-process bake) shows whether parallelism adds work, and ``cpu_predicted_speedup`` = single
    CPU time / busiest process of the parallel bake is the speedup on idle cores. With ``wait_idle > 0``
    each repeat first waits (up to that many seconds) for a moment when the machine is >= 90 % idle;
    ``median_speedup_idle`` is the median over the repeats that stayed idle (>= 85 % before and after).
    """
    rows = []
    with BakePool(workers) as pool:
        pids = pool.worker_pids()
        for _ in range(repeats):
            idle_before = idle_fraction(0.5)
            deadline = time.monotonic() + wait_idle
            while wait_idle > 0 and idle_before < 0.9 and time.monotonic() < deadline:
                idle_before = idle_fraction(1.0)
            c0, t0 = time.process_time(), time.perf_counter()
            one = bake_transfer(vertices, faces, normals, bands=bands, kind=kind, num_rays=num_rays,
                                vertex_mask=index, seed=seed, progress=False)
            c1, t1 = time.process_time(), time.perf_counter()
            w0 = [process_cpu_seconds(p) for p in pids]
            many = bake_transfer(vertices, faces, normals, bands=bands, kind=kind, num_rays=num_rays,
                                 vertex_mask=index, seed=seed, progress=False, pool=pool)
            c2, t2 = time.process_time(), time.perf_counter()
            w = [process_cpu_seconds(p) - c for p, c in zip(pids, w0)]
            single_cpu, parent_cpu = c1 - c0, c2 - c1
            rows.append({"one_s": t1 - t0, "many_s": t2 - t1, "speedup": (t1 - t0) / (t2 - t1),
                         "single_cpu_s": single_cpu, "parent_cpu_s": parent_cpu, "worker_cpu_s": w,
                         "cpu_ratio": (parent_cpu + sum(w)) / single_cpu,
                         "cpu_predicted_speedup": single_cpu / max([parent_cpu, *w]),
                         "load_average": os.getloadavg()[0], "idle_before": idle_before,
                         "idle_after": idle_fraction(0.5),
                         "identical": bool(torch.equal(one.transfer, many.transfer)
                                           and torch.equal(one.ao, many.ao))})
    idle = [r["speedup"] for r in rows if r["idle_before"] >= 0.85 and r["idle_after"] >= 0.85]
    return {"kind": kind, "workers": workers, "num_rays": num_rays, "repeats": rows,
            "median_speedup": statistics.median(r["speedup"] for r in rows),
            "median_speedup_idle": statistics.median(idle) if idle else math.nan, "idle_repeats": len(idle),
            "median_cpu_ratio": statistics.median(r["cpu_ratio"] for r in rows),
            "median_cpu_predicted_speedup": statistics.median(r["cpu_predicted_speedup"] for r in rows),
            "identical": all(r["identical"] for r in rows)}


def convergence(vertices, faces, normals, index, *, bands: int, kind: str, ray_counts: Sequence[int],
                reference_rays: int, lights: Sequence[str] = ("side", "ambient"), workers: int = 1,
                reference_seed: int = 1_000_003) -> dict:
    """Relative RMS shadowed irradiance error of bakes with ``ray_counts`` rays against one bake with
    ``reference_rays`` rays and an independent seed (an independent lattice rotation per vertex)."""
    light = {name: light_preset(name, bands, dtype=torch.float64) for name in lights}
    with BakePool(workers) if workers > 1 else _Null() as pool:
        ref = bake_transfer(vertices, faces, normals, bands=bands, kind=kind, num_rays=reference_rays,
                            vertex_mask=index, seed=reference_seed, progress=False, pool=pool)
        ref_e = {n: transfer_irradiance(ref.transfer.double(), l, kind,
                                        ref.normals.double()) for n, l in light.items()}
        # The control variate makes unoccluded vertices exact; the error on shadowed vertices is the
        # stricter number.
        shadowed_rows = ref.ao < 0.99
        rows = []
        for n_rays in ray_counts:
            t0 = time.perf_counter()
            res = bake_transfer(vertices, faces, normals, bands=bands, kind=kind, num_rays=int(n_rays),
                                vertex_mask=index, seed=0, progress=False, pool=pool)
            dt = time.perf_counter() - t0
            row = {"num_rays": int(n_rays), "seconds": dt, "mrays_s": res.num_rays_traced / dt / 1e6,
                   "ao_rel_rms": relative_rms(res.ao, ref.ao)}
            for n, l in light.items():
                e = transfer_irradiance(res.transfer.double(), l, kind, res.normals.double())
                row[f"{n}_rel_rms"] = relative_rms(e, ref_e[n])
                row[f"{n}_shadowed_rel_rms"] = relative_rms(e[shadowed_rows], ref_e[n][shadowed_rows])
            rows.append(row)
    shadowed = float((ref.ao < 0.99).float().mean())
    return {"kind": kind, "bands": bands, "reference_rays": reference_rays, "workers": workers,
            "vertices": int(index.numel()), "fraction_ao_below_0.99": shadowed,
            "mean_ao": float(ref.ao.double().mean()), "rows": rows}


class _Null:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return None


def markdown_tables(result: dict) -> str:
    """Markdown tables of a ``scripts/benchmark_bake.py`` result."""
    mesh = result["mesh"]
    loads = [[round(x, 2) for x in result.get(k, [])] for k in ("load_average_before", "load_average_after")]
    out = [f"# Bake benchmark: {mesh['name']} ({mesh['vertices']} vertices baked, {mesh['faces']} triangles)",
           "",
           (f"{result.get('cpu_count')} cores; load average before/after (1, 5, 15 min): {loads[0]} / "
            f"{loads[1]} "
            "(other processes distort timings)."), ""]
    out += ["## Throughput (1 process): bake vs raw embree occlusion query on the same rays", "",
            ("| kind | rays/vertex | bake Mrays/s | raw Mrays/s | overhead vs raw | overhead vs "
            "in-bake trace |"), "|---|---|---|---|---|---|"]
    for t in result["throughput"]:
        m = t["median"]
        out.append(f"| {t['kind']} | {t['num_rays']} | {m['bake_mrays_s']:.2f} | {m['raw_mrays_s']:.2f} | "
                   f"{100 * m['overhead_vs_raw']:.1f} % | {100 * m['overhead_vs_in_bake_trace']:.1f} % |")
    out += ["", "## Scaling 1 -> N processes", "",
            ("Wall-clock speedup needs idle cores; the CPU columns are load-independent: total CPU of "
             "the parallel "
             "bake / CPU of the single-process bake, and the speedup predicted on idle cores (single "
             "CPU time / "
             "busiest process)."), "",
            ("| kind | processes | median wall speedup | on an idle machine (repeats) | CPU ratio | "
             "predicted speedup (CPU) | identical bits |"),
            "|---|---|---|---|---|---|---|"]
    for s in result["scaling"]:
        out.append(f"| {s['kind']} | {s['workers']} | {s['median_speedup']:.2f}x | "
                   f"{s.get('median_speedup_idle', math.nan):.2f}x ({s.get('idle_repeats', 0)}) | "
                   f"{s.get('median_cpu_ratio', math.nan):.2f} | "
                   f"{s.get('median_cpu_predicted_speedup', math.nan):.2f}x | "
                   f"{s['identical']} |")
    keys = ("side_rel_rms", "ambient_rel_rms", "side_shadowed_rel_rms", "ambient_shadowed_rel_rms",
            "ao_rel_rms")
    for c in result["convergence"]:
        out += ["",
                (f"## Error against ray count: {c['kind']} (reference {c['reference_rays']} rays, "
                 "independent "
                     f"seed; mean AO {c['mean_ao']:.3f}, {100 * c['fraction_ao_below_0.99']:.1f} % "
                     "of vertices "
                     "with AO < 0.99 = 'shadowed')"), "",
                ("| rays | seconds | Mrays/s | side rel. RMS | ambient rel. RMS | side, shadowed vertices | "
                 "ambient, shadowed vertices | AO rel. RMS |"),
                "|---|---|---|---|---|---|---|---|"]
        for r in c["rows"]:
            cells = " | ".join(f"{100 * r.get(key, math.nan):.3f} %" for key in keys)
            out.append(f"| {r['num_rays']} | {r['seconds']:.2f} | {r['mrays_s']:.2f} | {cells} |")
    return "\n".join(out) + "\n"
