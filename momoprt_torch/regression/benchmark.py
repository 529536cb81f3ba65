"""Speed of MoMo-PRT evaluation against a plain ``torch.matmul`` that moves the same bytes.

Evaluating ``T(theta) = T0 + W theta`` reads the packed ``(P + 1, V, D)`` basis once and writes the
``(B, V, D)`` transfer: on a CPU it is bound by memory traffic, so its physical limit is a plain GEMM
over the same bytes. Every configuration times, side by side and round-robin
(:func:`momoprt_torch.timing.time_round_robin`, so machine noise hits all alike), medians after warm-up:

* ``matmul``: ``[theta, 1] (B, P + 1) @ X (P + 1, V*D)`` on an unrelated tensor of the basis' size (the
  baseline: the same bytes read and written as the forward pass);
* ``matmul_p``: ``theta (B, P) @ X (P, V*D)`` (the weights without the offset row; the baseline of the
  first version of this benchmark, kept for comparison);
* ``forward``: ``TransferRegression(theta)`` (the packed ``(P + 1, V, D)`` layout, one GEMM);
* ``forward_vdp``: the alternative ``(V*D, P)`` layout (``addmm(T0, theta, W^T)``);
* ``forward_addmm``: the ``(P, V*D)`` layout with a separate offset (``addmm(T0, theta, W)``);
* ``theta_first`` / ``light_first`` / ``auto``: :meth:`TransferRegression.irradiance` with a shared
  light, and ``auto_batch_light`` with one light per batch element (only for ``B > 1``);
* ``auto_grad``: ``auto`` forward + backward to ``theta`` (the fitting-loop cost).

Each row also reports the effective bandwidth ``(P + 1 + B) V D * 4 bytes / time`` of the forward pass
and of the baseline, and the summary fits ``time = overhead + bytes / bandwidth`` per kind (how time
grows with ``V`` and ``P``).
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path

import torch
from tqdm.auto import tqdm

from ..plotting import save_figure
from ..timing import time_round_robin
from ..transfer import TransferRegression, choose_shading_order, transfer_dim

__all__ = ["GOAL_RATIO", "benchmark_regression", "benchmark_table", "bytes_moved", "plot_benchmark",
           "run_benchmark"]

#: The goal of the issue: the forward pass within this factor of the plain matmul over the same bytes.
GOAL_RATIO = 1.3
#: Configurations moving at least this many MiB are fitted for growth (streamed from memory).
LARGE_MB = 32.0


def _medians(fns: dict[str, Callable[[], object]], repeats: int, warmup: int,
             min_time: float = 0.0) -> dict[str, float]:
    """Median seconds per call, round robin (:func:`momoprt_torch.timing.time_round_robin`)."""
    return {k: v.median
            for k, v in time_round_robin(fns, repeats=repeats, warmup=warmup, min_time=min_time).items()}


def bytes_moved(v: int, p: int, b: int, d: int, itemsize: int = 4) -> int:
    """Bytes read and written by one forward pass: the ``(P + 1) V D`` basis and the ``B V D`` output."""
    return (p + 1 + b) * v * d * itemsize


def _gradient_step(reg, theta, light, normals) -> None:
    theta.grad = None
    reg.irradiance(theta, light, normals).sum().backward()


def _optional_format(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _bandwidth(rows, op: str):
    """Median GB/s of ``op`` over ``rows`` (``None`` without rows)."""
    return statistics.median(r["bytes"] / r["seconds"][op] / 1e9 for r in rows) if rows else None


def _benchmark_one(kind: str, v: int, p: int, b: int, bands: int, repeats: int, warmup: int, min_time: float,
                   gen: torch.Generator) -> dict:
    k = bands * bands
    d = transfer_dim(bands, kind)
    reg = TransferRegression(v, bands, kind, {"shape": p})
    with torch.no_grad():
        reg.basis.normal_(generator=gen)
    base = torch.randn(p + 1, v * d, generator=gen)
    base_p = base[:p]
    w_vdp = torch.randn(v * d, p, generator=gen)
    off = reg.offset.reshape(1, -1)
    w_pvd = reg.weight.reshape(p, v * d)
    theta = torch.randn(b, p, generator=gen)
    theta_aug = torch.cat([theta, torch.ones(b, 1)], dim=1)
    theta_g = theta.clone().requires_grad_(True)
    light = torch.randn(k, 3, generator=gen)
    lights = torch.randn(b, k, 3, generator=gen)
    normals = None
    if kind == "matrix":
        normals = torch.nn.functional.normalize(torch.randn(b, v, 3, generator=gen), dim=-1)

    grad_step = partial(_gradient_step, reg, theta_g, light, normals)

    fns = {
        "matmul": lambda: torch.matmul(theta_aug, base),
        "matmul_p": lambda: torch.matmul(theta, base_p),
        "forward": lambda: reg(theta),
        "forward_vdp": lambda: torch.addmm(off, theta, w_vdp.t()),
        "forward_addmm": lambda: torch.addmm(off, theta, w_pvd),
        "theta_first": lambda: reg.irradiance(theta, light, normals, order="theta_first"),
        "light_first": lambda: reg.irradiance(theta, light, normals, order="light_first"),
        "auto": lambda: reg.irradiance(theta, light, normals),
    }
    if b > 1:
        fns["auto_batch_light"] = lambda: reg.irradiance(theta, lights, normals)
    with torch.no_grad():
        timed = _medians(fns, repeats, warmup, min_time)
    # The gradient step runs with autograd on; timed with the baseline again for its own ratio.
    both = _medians({"matmul": fns["matmul"], "auto_grad": grad_step}, repeats, warmup, min_time)
    timed["auto_grad"] = both["auto_grad"] * timed["matmul"] / both["matmul"]
    auto = choose_shading_order(b, p, v, bands, kind, shared_light=True)
    fastest = min(("theta_first", "light_first"), key=lambda o: timed[o])
    return {
        "kind": kind, "V": v, "P": p, "B": b, "D": d, "weight_mb": round((p + 1) * v * d * 4 / 2**20, 2),
        "seconds": timed,
        "ratio": {name: t / timed["matmul"] for name, t in timed.items()},
        "bytes": bytes_moved(v, p, b, d),
        "matmul_gb_s": bytes_moved(v, p, b, d) / timed["matmul"] / 1e9,
        "forward_gb_s": bytes_moved(v, p, b, d) / timed["forward"] / 1e9,
        "forward_within_goal": timed["forward"] / timed["matmul"] <= GOAL_RATIO,
        "auto_order": auto,
        "fastest_order": fastest,
        "auto_vs_fastest": timed[auto] / timed[fastest],
    }


def benchmark_regression(
    vertices: Sequence[int] = (1000, 5000, 20000, 50000),
    params: Sequence[int] = (6, 20, 60),
    batch: Sequence[int] = (1, 8),
    kinds: Sequence[str] = ("vector", "matrix"),
    bands: int = 3,
    repeats: int = 15,
    warmup: int = 3,
    min_time: float = 0.2,
    max_weight_mb: float = 512.0,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """Run the grid; configurations whose weights exceed ``max_weight_mb`` are skipped (listed).

    Returns:
        ``{"settings": ..., "rows": [...], "skipped": [...]}``; each row holds the sizes, the median
        seconds per operation and ``ratio`` (median / matmul median) per operation, the order
        ``auto`` chose and which explicit order was fastest.
    """
    gen = torch.Generator().manual_seed(seed)
    rows, skipped = [], []
    grid = [(kind, v, p, b) for kind in kinds for v in vertices for p in params for b in batch]
    for kind, v, p, b in tqdm(grid, desc="benchmark", disable=not progress):
        mb = (p + 1) * v * transfer_dim(bands, kind) * 4 / 2**20
        if mb > max_weight_mb:
            skipped.append({"kind": kind, "V": v, "P": p, "B": b, "weight_mb": mb})
            continue
        rows.append(_benchmark_one(kind, v, p, b, bands, repeats, warmup, min_time, gen))
    return {
        "settings": {"vertices": list(vertices), "params": list(params), "batch": list(batch),
                     "kinds": list(kinds),
                     "bands": bands, "repeats": repeats, "warmup": warmup, "min_time": min_time,
                     "threads": torch.get_num_threads(),
                     "torch": torch.__version__, "max_weight_mb": max_weight_mb},
        "rows": rows,
        "skipped": skipped,
    }


def benchmark_table(result: dict) -> str:
    """A markdown table of :func:`benchmark_regression` (times as multiples of the plain matmul over the
    same bytes), the effective bandwidths, and the summary (goal, growth fit) when present."""
    cols = ["forward", "forward_vdp", "forward_addmm", "theta_first", "light_first", "auto",
            "auto_batch_light", "auto_grad"]
    lines = [
        "| kind | V | P | B | W MB | matmul ms | forward ms | " + " | ".join(cols)
        + " | matmul GB/s | forward GB/s | auto order | fastest |",
        "|" + "---|" * (13 + len(cols)),
    ]
    for r in result["rows"]:
        cells = [f"{r['ratio'][c]:.2f}" if c in r["ratio"] else "-" for c in cols]
        lines.append(
            f"| {r['kind']} | {r['V']} | {r['P']} | {r['B']} | {r['weight_mb']:.1f} | "
            f"{r['seconds']['matmul'] * 1e3:.3f} | {r['seconds']['forward'] * 1e3:.3f} | " + " | ".join(cells)
            + f" | {r['matmul_gb_s']:.2f} | {r['forward_gb_s']:.2f} | {r['auto_order']} | "
              f"{r['fastest_order']} |"
        )
    s = result["settings"]
    lines.append("")
    lines.append("Ratios = median time / median time of `torch.matmul([theta, 1], X)` with X of the "
                 "packed basis' "
                 "size `(P + 1, V*D)` (the same bytes read and written as the forward pass), measured "
                 "round-robin "
                 f"in the same run ({s['repeats']} repeats after {s['warmup']} warm-up, at least "
                 f"{s['min_time']} s per "
                 f"function, {s['threads']} threads, torch {s['torch']}). GB/s = `(P + 1 + B) V D` "
                 "float32 bytes / "
                 f"median time. `auto_grad` is forward+backward to theta. W MB = the packed basis.")
    if result["skipped"]:
        lines.append(f"Skipped (basis > {s['max_weight_mb']} MB): "
                     + ", ".join(f"{x['kind']} V={x['V']} P={x['P']} B={x['B']}" for x in result["skipped"]))
    summ = result.get("summary")
    if summ:
        lines += ["", f"## Forward pass against the plain matmul (goal: within {GOAL_RATIO}x)", "",
                  "| B | kind | configurations | within goal | median ratio | max ratio | worst (V, P) |",
                  "|---|---|---|---|---|---|---|"]
        for g in summ["goal_by_group"]:
            lines.append(f"| {g['B']} | {g['kind']} | {g['n']} | {g['within']} | {g['median_ratio']:.2f} | "
                         f"{g['max_ratio']:.2f} | {g['worst']} |")
        lines += ["",
                  (f"## Growth with V and P: log-log slope of time against bytes moved ((P + 1 + B) V D; 1 = "
                       "proportional), overall and for configurations moving >= "
                       f"{summ['growth_large_mb']:g} MiB; "
                       "median bandwidth below / above that size"), "",
                  ("| op | kind | B | configurations (large) | slope | slope, large | GB/s small | "
                  "GB/s large |"), "|---|---|---|---|---|---|---|---|"]
        fmt = _optional_format

        for g in summ["growth"]:
            lines.append(f"| {g['op']} | {g['kind']} | {g['B']} | {g['n']} ({g['n_large']}) | "
                         f"{fmt(g['loglog_slope'], '.2f')} | {fmt(g['loglog_slope_large'], '.2f')} | "
                         f"{fmt(g['median_gb_s_small'], '.1f')} | {fmt(g['median_gb_s_large'], '.1f')} |")
    return "\n".join(lines) + "\n"


def _loglog_slope(x: list[float], y: list[float]) -> float | None:
    """Least-squares slope of ``log y`` against ``log x`` (``None`` with fewer than two distinct x)."""
    if len(set(x)) < 2:
        return None
    lx = torch.tensor(x, dtype=torch.float64).log()
    ly = torch.tensor(y, dtype=torch.float64).log()
    lx0 = lx - lx.mean()
    return float((lx0 * (ly - ly.mean())).sum() / (lx0 * lx0).sum())


def _growth(rows: list[dict], op: str, large_mb: float = 32.0) -> dict | None:
    """How one operation's time grows with the bytes it moves (which grow as ``(P + 1 + B) V``).

    Returns ``None`` for no rows; otherwise the log-log slope of time against bytes over all rows and over
    those moving at least ``large_mb`` MiB (1 = time proportional to bytes), and the median effective
    bandwidth below and above that size (below it the basis is partly cache-resident).
    """
    if not rows:
        return None
    cut = large_mb * 2**20
    large = [r for r in rows if r["bytes"] >= cut]
    small = [r for r in rows if r["bytes"] < cut]

    bw = partial(_bandwidth, op=op)
    return {"op": op, "n": len(rows), "n_large": len(large),
            "loglog_slope": _loglog_slope([r["bytes"] for r in rows], [r["seconds"][op] for r in rows]),
            "loglog_slope_large": _loglog_slope([r["bytes"] for r in large],
                                                [r["seconds"][op] for r in large]),
            "median_gb_s_small": bw(small), "median_gb_s_large": bw(large)}


def summarise(result: dict, large_mb: float = LARGE_MB) -> dict:
    """Summary of a :func:`benchmark_regression` result: median ratios, the goal per kind and batch size,
    the growth fits, and the fraction of configurations where ``auto`` was within 10 % of the faster order.

    Growth (:func:`_growth`): the log-log slope of time against bytes moved, overall and for the
    configurations moving at least ``large_mb`` MiB (streamed from memory), and the median bandwidths below
    and above that size.
    """
    rows = result["rows"]
    summary: dict = {
        key: statistics.median(r["ratio"][key] for r in rows) if rows else None
        for key in ("forward", "forward_vdp", "forward_addmm", "matmul_p", "auto", "auto_grad")
    }
    summary["auto_within_10pct_of_fastest"] = (
        sum(r["auto_vs_fastest"] <= 1.1 for r in rows) / len(rows) if rows else None
    )
    summary["forward_within_goal"] = sum(r["forward_within_goal"] for r in rows) / len(rows) if rows else None
    summary["goal_ratio"] = GOAL_RATIO
    summary["growth_large_mb"] = large_mb
    groups, growth = [], []
    for kind in sorted({r["kind"] for r in rows}, reverse=True):
        for b in sorted({r["B"] for r in rows}):
            g = [r for r in rows if r["kind"] == kind and r["B"] == b]
            if not g:
                continue
            ratios = [r["ratio"]["forward"] for r in g]
            worst = max(g, key=lambda r: r["ratio"]["forward"])
            groups.append({"kind": kind, "B": b, "n": len(g),
                           "within": sum(r["forward_within_goal"] for r in g),
                           "median_ratio": statistics.median(ratios), "max_ratio": max(ratios),
                           "worst": f"({worst['V']}, {worst['P']})"})
            for op in ("forward", "matmul"):
                fit = _growth(g, op, large_mb)
                if fit is not None:
                    growth.append({"kind": kind, "B": b, **fit})
    summary["goal_by_group"] = groups
    summary["growth"] = growth
    return summary


def plot_benchmark(result: dict, path) -> Path:
    """Time against V (log-log) per P for the forward pass (solid) and the plain matmul over the same bytes
    (dashed); one column per kind, one row per batch size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    kinds = [k for k in ("vector", "matrix") if any(r["kind"] == k for r in rows)]
    batches = sorted({r["B"] for r in rows})
    params = sorted({r["P"] for r in rows})
    fig, axes = plt.subplots(max(len(batches), 1), max(len(kinds), 1), figsize=(5.2 * max(len(kinds), 1),
                             3.8 * max(len(batches), 1)), squeeze=False)
    colors = plt.get_cmap("viridis")
    for i, b in enumerate(batches):
        for j, kind in enumerate(kinds):
            ax = axes[i][j]
            for c, p in enumerate(params):
                g = sorted((r for r in rows if r["kind"] == kind and r["B"] == b and r["P"] == p),
                           key=lambda r: r["V"])
                if not g:
                    continue
                col = colors(c / max(len(params) - 1, 1))
                vs = [r["V"] for r in g]
                ax.plot(vs, [1e3 * r["seconds"]["forward"] for r in g], "o-", color=col,
                        label=f"forward, P={p}")
                ax.plot(vs, [1e3 * r["seconds"]["matmul"] for r in g], "x--", color=col, alpha=0.7,
                        label=f"matmul same bytes, P={p}")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("V (vertices)")
            ax.set_ylabel("ms (median)")
            ax.set_title(f"{kind} transfer, B={b}")
            ax.grid(True, which="both", alpha=0.3)
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    return save_figure(fig, path)


def run_benchmark(output_dir, threads: int | None = None, **kwargs) -> dict:
    """Run :func:`benchmark_regression`; write ``benchmark_regression.json``, ``.md``, ``.png`` and
    ``metrics.json`` (flat headline numbers) to ``output_dir``.

    Returns:
        A metrics dict: the result plus the paths written and the summary (:func:`summarise`: median ratio
        of every operation to the plain matmul, the goal per kind and batch size, the growth fits).
    """
    if threads:
        torch.set_num_threads(int(threads))
    result = benchmark_regression(**kwargs)
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    result["summary"] = summarise(result)
    (out / "benchmark_regression.json").write_text(json.dumps(result, indent=2))
    (out / "benchmark_regression.md").write_text(benchmark_table(result))
    files = [str(out / "benchmark_regression.json"), str(out / "benchmark_regression.md")]
    if result["rows"]:
        files.append(str(plot_benchmark(result, out / "benchmark_regression.png")))
    summ = result["summary"]
    flat = {f"ratio/{k}": summ[k]
            for k in ("forward", "forward_vdp", "forward_addmm", "matmul_p", "auto", "auto_grad")}
    flat["goal/forward_within_1.3x_fraction"] = summ["forward_within_goal"]
    for g in summ["goal_by_group"]:
        flat[f"ratio_median/forward_{g['kind']}_B{g['B']}"] = g["median_ratio"]
        flat[f"ratio_max/forward_{g['kind']}_B{g['B']}"] = g["max_ratio"]
    for g in summ["growth"]:
        flat[f"bandwidth_gb_s_large/{g['op']}_{g['kind']}_B{g['B']}"] = g["median_gb_s_large"]
        flat[f"loglog_slope/{g['op']}_{g['kind']}_B{g['B']}"] = g["loglog_slope"]
    (out / "metrics.json").write_text(json.dumps({**flat, "summary": summ, "settings": result["settings"]},
                                                 indent=2))
    files.append(str(out / "metrics.json"))
    result["files"] = files
    return result
