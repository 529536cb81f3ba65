"""The paper's Table 1: time to draw a model sample and render it with the local model, MoMo-PRT and full PRT.

Every method renders the whole sample, as the paper times it ("rendering and drawing a model sample in all
three models"), in five stages:

1. ``sample_mesh``: draw coefficients (``model.sample``), build the mesh (``model(shape, expression)``)
   and the albedo;
2. ``normals``: area-weighted vertex normals;
3. ``transfer``: nothing (local), ``TransferRegression(theta)`` (MoMo-PRT) or an embree bake of that exact
   new shape (full PRT, :func:`momoprt_torch.prt.bake_transfer`); vertices outside the baked / regressed
   region get the unshadowed transfer;
4. ``rasterize``: fragments of the sample at the configured resolution;
5. ``shading``: per-pixel (or per-vertex) SH shading and the image.

The full-PRT ray count is measured in the run (:func:`ray_count_errors`, :func:`select_ray_count`): the
first sample is baked at increasing ray counts against a high-ray reference with an independent seed, and
the smallest count within the tolerance (1 % relative RMS irradiance under the side light, over the baked
vertices) is timed, beside the library default of 1024 rays.

Local and MoMo-PRT are timed round-robin (:func:`momoprt_torch.timing.time_round_robin`): every round
renders the same new face with each method in turn, so a load change on the shared machine hits all alike
and their ratio holds up. Full PRT (seconds per sample) is timed the same way over fewer rounds.

Example:
    >>> from momoprt_torch import load_model
    >>> from momoprt_torch.experiments.table1 import select_ray_count
    >>> select_ray_count({64: 0.02, 128: 0.009, 256: 0.006})["num_rays"]
    128
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import statistics
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

import torch

from ..checks import coerce_settings
from ..io import linear_to_srgb, write_image
from ..mesh import vertex_normals
from ..metrics import masked_rms, relative_rms
from ..plotting import save_figure
from ..prt import BakePool, bake_training_set, bake_transfer, training_set_dir
from ..radiance import transfer_irradiance
from ..regression import fit_from_training_set
from ..rendering.antialias import antialias as antialias_image
from ..rendering.antialias import edge_neighbours
from ..rendering.camera import Camera, framing_camera
from ..rendering.compare import difference_norm, save_comparison_figure
from ..rendering.interpolation import scatter_pixels
from ..rendering.rasterizer import rasterize
from ..rendering.renderer import RenderOutput, expand_transfer, shade_fragments
from ..sh import light_preset
from ..timing import TimingStats, machine_info, process_cpu_seconds, time_round_robin
from ..transfer import TransferRegression

log = logging.getLogger(__name__)

__all__ = [
    "PAPER_SPEEDUP",
    "STAGES",
    "FullPRTSettings",
    "MomoPRTSettings",
    "RaySelectionSettings",
    "SampleRenderer",
    "SmallRegressionSettings",
    "plot_table1",
    "ray_count_errors",
    "run_table1",
    "select_ray_count",
    "table1_markdown",
    "train_small_regression",
]

#: The stages of one sample render, in order.
STAGES = ("sample_mesh", "normals", "transfer", "rasterize", "shading")
#: Table 1 of the paper: speed-up relative to full PRT (50k vertices, 100k triangles; full PRT on 6
#: threads with an octree tracer, the others on 1 thread).
PAPER_SPEEDUP = {"full_prt": 1.0, "momo_prt": 685.0, "local": 1410.0}
#: Goals of the issue: MoMo-PRT at least this much faster than full PRT, and at most this many times the
#: time of the local model.
GOAL_SPEEDUP = 1000.0
GOAL_LOCAL_RATIO = 1.25


# --------------------------------------------------------------------------------------- settings
# typing.Optional, not "X | None": OmegaConf's structured configs read these annotations at runtime.
@dataclass
class FullPRTSettings:
    """Full PRT in Table 1: an embree bake of every new sample."""

    kind: str = "matrix"          # the paper's 9x9 transfer matrices (vector bakes trace the same rays)
    workers: int = 2              # bake processes (the paper: 6 threads); 1 = in the main process
    repeats: int = 3
    warmup: int = 1
    seed: int = 0
    default_rays: int = 1024      # the library default, timed beside the selected count
    # None = the smallest count of the ray selection within its tolerance
    num_rays: Optional[int] = None  # noqa: UP045

    def __post_init__(self):
        _check_kind(self.kind, "full_prt.kind")
        if int(self.repeats) < 1:
            raise ValueError(f"full_prt.repeats: expected >= 1, got {self.repeats}")


@dataclass
class RaySelectionSettings:
    """The full-PRT ray count, measured on the first sample against a high-ray reference."""

    ray_counts: list[int] = field(default_factory=lambda: [64, 128, 256, 512, 1024])
    reference_rays: int = 8192
    reference_seed: int = 1_000_003
    tolerance: float = 0.01       # relative RMS shadowed irradiance over the baked vertices
    light: str = "side"


@dataclass
class SmallRegressionSettings:
    """A small real MoMo-PRT regression trained in the run (:func:`train_small_regression`): its weights do
    not change the timing, its images are real."""

    num_rays: int = 64
    n: int = 32
    k: int = 2
    seed: int = 0
    shard_size: int = 8
    params: Any = None            # driving coefficients; None = the paper's first 3 shape + 3 expression
    workers: int = 2


@dataclass
class MomoPRTSettings:
    """The MoMo-PRT methods of Table 1."""

    kinds: list[str] = field(default_factory=lambda: ["vector", "matrix"])
    # a TransferRegression (.safetensors) for its kind; kinds without one are trained in the run
    checkpoint: Optional[str] = None  # noqa: UP045
    train: SmallRegressionSettings = field(default_factory=SmallRegressionSettings)

    def __post_init__(self):
        for k in self.kinds:
            _check_kind(k, "momo_prt.kinds")
        self.train = coerce_settings(SmallRegressionSettings, self.train, "momo_prt.train")


def _check_kind(kind: str, name: str) -> None:
    if kind not in ("vector", "matrix"):
        raise ValueError(f"{name}: expected transfer kind 'vector' or 'matrix', got {kind!r}")


# --------------------------------------------------------------------------------------- the ray count
def select_ray_count(errors: Mapping[int, float], tolerance: float = 0.01) -> dict:
    """The smallest ray count whose error is within ``tolerance``.

    Args:
        errors: ray count -> relative RMS error against a converged reference.
        tolerance: the largest acceptable error (0.01 = 1 %).

    Returns:
        ``{"num_rays", "error", "met", "tolerance", "counts"}``. When no count meets the tolerance, the
        largest count is returned with ``met = False`` (and a warning), so that a run still times
        something, flagged.

    Raises:
        ValueError: on no counts, a count that is not a positive int, a non-finite or negative error, or
            a tolerance that is not positive.

    Example:
        >>> select_ray_count({64: 0.03, 128: 0.008, 256: 0.004}, 0.01)["num_rays"]
        128
        >>> import warnings
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("ignore")  # none meets 1 %: the largest, flagged (and a warning)
        ...     select_ray_count({64: 0.03, 128: 0.02}, 0.01)["met"]
        False
    """
    if not errors:
        raise ValueError("errors: expected at least one {ray count: error} entry, got none")
    if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance: expected a positive finite number, got {tolerance!r}")
    table: dict[int, float] = {}
    for n, e in errors.items():
        if isinstance(n, bool) or int(n) != n or int(n) < 1:
            raise ValueError(f"errors: expected positive int ray counts, got {n!r}")
        e = float(e)
        if not math.isfinite(e) or e < 0:
            raise ValueError(f"errors: expected finite non-negative errors, got {e!r} at {n} rays")
        table[int(n)] = e
    counts = sorted(table)
    within = [n for n in counts if table[n] <= tolerance]
    if within:
        n, met = within[0], True
    else:
        n, met = counts[-1], False
        warnings.warn(f"select_ray_count: no ray count in {counts} is within {tolerance:.3g} relative RMS "
                      f"(best {min(table.values()):.3g}); using the largest, {n}", stacklevel=2)
    return {"num_rays": n, "error": table[n], "met": met, "tolerance": float(tolerance), "counts": counts}


def ray_count_errors(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    normals: torch.Tensor | None = None,
    vertex_index: torch.Tensor | None = None,
    *,
    kind: str = "matrix",
    bands: int = 3,
    ray_counts: Sequence[int] = (64, 128, 256, 512, 1024),
    reference_rays: int = 8192,
    light: str | torch.Tensor = "side",
    seed: int = 0,
    reference_seed: int = 1_000_003,
    pool=None,
    progress: bool = True,
) -> dict:
    """Shadowed-irradiance error of bakes at ``ray_counts`` against one ``reference_rays`` bake.

    The reference uses an independent seed (another per-vertex lattice rotation), so its own noise does
    not correlate with the estimates'. Errors are relative RMS over the baked vertices, in float64.

    Args:
        vertices: ``(V, 3)`` one shape.
        faces: ``(F, 3)``; every triangle occludes.
        normals: ``(V, 3)`` the normals the renderer shades with (default: area-weighted).
        vertex_index: ``(M,)`` baked vertices (default all).
        kind, bands: bake settings.
        ray_counts: candidate ray counts.
        reference_rays: rays of the reference bake.
        light: SH light (a preset name or ``(K, 3)``).
        seed: seed of the candidate bakes (the timed bakes use the same).
        reference_seed: seed of the reference bake.
        pool: a :class:`momoprt_torch.prt.BakePool` (``None``: in this process).
        progress: a tqdm bar over the ray counts.

    Returns:
        ``{"kind", "reference_rays", "reference_seconds", "vertices", "shadowed_fraction", "rows",
        "errors"}``; ``rows`` hold ``num_rays``, ``seconds`` (bake wall time), ``rel_rms`` (all baked
        vertices) and ``shadowed_rel_rms`` (vertices with AO < 0.99); ``errors`` maps ray count to
        ``rel_rms``.
    """
    from tqdm.auto import tqdm

    lt = light_preset(light, bands, dtype=torch.float64) if isinstance(light, str) else light.double()
    t0 = time.perf_counter()
    ref = bake_transfer(vertices, faces, normals, bands=bands, kind=kind, num_rays=int(reference_rays),
                        vertex_mask=vertex_index, seed=int(reference_seed), progress=progress, pool=pool)
    ref_seconds = time.perf_counter() - t0
    ref_e = transfer_irradiance(ref.transfer.double(), lt, kind, ref.normals.double())
    shadowed = ref.ao < 0.99
    rows = []
    for n in tqdm(list(ray_counts), desc=f"full PRT ray count ({kind})", disable=not progress):
        t0 = time.perf_counter()
        res = bake_transfer(vertices, faces, normals, bands=bands, kind=kind, num_rays=int(n),
                            vertex_mask=vertex_index, seed=int(seed), progress=False, pool=pool)
        dt = time.perf_counter() - t0
        e = transfer_irradiance(res.transfer.double(), lt, kind, res.normals.double())
        rows.append({
            "num_rays": int(n), "seconds": dt, "rel_rms": relative_rms(e, ref_e),
            "shadowed_rel_rms": relative_rms(e[shadowed], ref_e[shadowed]) if bool(shadowed.any()) else 0.0,
        })
    return {
        "kind": kind, "reference_rays": int(reference_rays), "reference_seed": int(reference_seed),
        "reference_seconds": ref_seconds, "vertices": int(ref.vertex_index.numel()),
        "shadowed_fraction": float(shadowed.float().mean()), "rows": rows,
        "errors": {r["num_rays"]: r["rel_rms"] for r in rows},
    }


# --------------------------------------------------------------------------------------- one sample render
class SampleRenderer:
    """Draw a new model sample and render it with one method, timing each stage.

    Each call draws the next sample from its own generator, so renderers made with the same ``seed``
    render the same sequence of faces. Setup (camera, light, regression, bake pool) is done once, outside
    the per-sample time, as an interactive application would.

    Args:
        model: the :class:`~momoprt_torch.MorphableModel`.
        camera: the camera (one, fixed).
        light: ``(K, 3)`` SH light in model space.
        method: ``"local"``, ``"momo_prt"`` or ``"full_prt"``.
        regression: the :class:`~momoprt_torch.TransferRegression` (``momo_prt``).
        bake: :func:`~momoprt_torch.prt.bake_transfer` options for ``full_prt``: ``kind``, ``num_rays``,
            ``seed``, ``workers`` (ignored with ``pool``).
        pool: a started :class:`~momoprt_torch.prt.BakePool` for ``full_prt`` (reused across samples).
        vertex_index: ``(M,)`` vertices baked by ``full_prt`` (default all); the others are shaded
            unshadowed. ``momo_prt`` uses the regression's ``vertex_index``.
        sigma: standard deviation of the drawn coefficients.
        seed: seed of the sample sequence.
        per_pixel, antialias, cull_backfaces, background: renderer settings (see
            :func:`momoprt_torch.rendering.render`).

    Attributes:
        stage_seconds: stage name -> wall seconds of every call so far, in order.
        cpu_seconds: per call, this process's CPU seconds plus the busiest bake worker's (full PRT with a
            pool): the time the sample would take on idle cores, blind to other jobs on the machine.
        last: ``{"coefficients", "vertices", "normals", "transfer"}`` of the last call (for checks).

    Example:
        >>> from momoprt_torch import load_model
        >>> from momoprt_torch.rendering import face_camera
        >>> from momoprt_torch.sh import side_light
        >>> m = load_model("synthetic", resolution=16)
        >>> r = SampleRenderer(m, face_camera(32), side_light(3), "local")
        >>> r().image.shape, len(r.stage_seconds["shading"])
        (torch.Size([1, 32, 32, 3]), 1)
    """

    METHODS = ("local", "momo_prt", "full_prt")

    def __init__(
        self,
        model,
        camera: Camera,
        light: torch.Tensor,
        method: str,
        *,
        regression=None,
        bake: Mapping[str, Any] | None = None,
        pool=None,
        vertex_index: torch.Tensor | None = None,
        sigma: float = 1.0,
        seed: int = 0,
        per_pixel: bool = True,
        antialias: bool = False,
        cull_backfaces: bool = False,
        background: float | torch.Tensor = 0.0,
    ) -> None:
        if method not in self.METHODS:
            raise ValueError(f"method: expected one of {self.METHODS}, got {method!r}")
        if method == "momo_prt" and regression is None:
            raise ValueError("method='momo_prt' needs regression= (a TransferRegression)")
        self.model = model
        self.faces = model.faces
        self.camera = camera
        self.light = light.to(model.dtype)
        self.method = method
        self.regression = regression
        self.bake = dict(bake or {})
        if method == "full_prt":
            self.bake.setdefault("kind", "matrix")
            self.bake.setdefault("num_rays", 1024)
            self.bake.setdefault("seed", 0)
        self.pool = pool
        nv = model.num_vertices
        if method == "momo_prt":
            vertex_index = regression.vertex_index
        self.vertex_index = None if vertex_index is None else torch.as_tensor(vertex_index, dtype=torch.int64)
        covers_all = self.vertex_index is None or (
            self.vertex_index.numel() == nv and torch.equal(self.vertex_index, torch.arange(nv)))
        self._expand = not covers_all
        self.sigma = float(sigma)
        self.seed = int(seed)
        self.per_pixel = bool(per_pixel)
        self.antialias = bool(antialias)
        self.cull_backfaces = bool(cull_backfaces)
        self.background = background
        self.neighbours = edge_neighbours(self.faces) if antialias else None
        self.bands = math.isqrt(self.light.shape[-2])
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Restart the sample sequence (and clear the stage timings)."""
        if seed is not None:
            self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)
        self.stage_seconds: dict[str, list[float]] = {s: [] for s in STAGES}
        self.cpu_seconds: list[float] = []
        self.last: dict[str, Any] = {}

    def _worker_cpu(self) -> list[float]:
        if self.method != "full_prt" or self.pool is None:
            return []

        return [process_cpu_seconds(pid) for pid in self.pool.worker_pids()]

    def _transfer(self, coeffs: dict, vertices: torch.Tensor, normals: torch.Tensor) -> torch.Tensor | None:
        if self.method == "local":
            return None
        if self.method == "momo_prt":
            reg = self.regression
            t = reg(reg.theta_from_coefficients(coeffs["shape"], coeffs["expression"]))  # (1, M, K[, K])
        else:
            b = self.bake
            res = bake_transfer(vertices[0], self.faces, normals[0], bands=self.bands, kind=b["kind"],
                                num_rays=int(b["num_rays"]), vertex_mask=self.vertex_index,
                                seed=int(b["seed"]),
                                workers=int(b.get("workers", 1)), progress=False, return_ao=False,
                                pool=self.pool)
            t = res.transfer.to(vertices.dtype).unsqueeze(0)
        if self._expand:
            t = expand_transfer(t, self.vertex_index, normals)
        return t

    @torch.no_grad()
    def __call__(self) -> RenderOutput:
        """Draw the next sample and render it; returns the :class:`~momoprt_torch.rendering.RenderOutput`."""
        now = time.perf_counter
        w0 = self._worker_cpu()
        c0 = time.process_time()
        t0 = now()
        coeffs = self.model.sample(self.generator, batch=1, sigma=self.sigma)
        vertices = self.model(coeffs["shape"], coeffs["expression"])
        albedo = self.model.albedo(coeffs["color"], clamp=True)
        t1 = now()
        normals = vertex_normals(vertices, self.faces)
        t2 = now()
        transfer = self._transfer(coeffs, vertices, normals)
        t3 = now()
        frags = rasterize(vertices, self.faces, self.camera, cull_backfaces=self.cull_backfaces)
        t4 = now()
        radiance, e = shade_fragments(frags, normals, albedo, self.light, transfer, self.per_pixel)
        image = scatter_pixels(radiance, frags, self.background)
        if self.antialias:
            image = antialias_image(image, frags, vertices, self.faces, self.camera, self.neighbours)
        t5 = now()
        cpu = time.process_time() - c0
        w1 = self._worker_cpu()
        busiest = max((b - a for a, b in zip(w0, w1) if math.isfinite(a) and math.isfinite(b)), default=0.0)
        self.cpu_seconds.append(cpu + busiest)
        for name, dt in zip(STAGES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            self.stage_seconds[name].append(dt)
        self.last = {"coefficients": coeffs, "vertices": vertices, "albedo": albedo, "normals": normals,
                     "transfer": transfer}
        return RenderOutput(image=image, mask=frags.mask, fragments=frags, pixel_irradiance=e)

    def stage_coverage(self, totals: Sequence[float]) -> float:
        """Median over the last ``len(totals)`` calls of the stages' sum over each call's own total (wall
        seconds, timed outside, in call order): how much of a sample the stages account for. Paired per call,
        so a stall hits both sides; the sum of per-stage medians is no such check, because under load each
        stage's median stays clean while nearly every total catches a stall somewhere."""
        n = len(totals)
        if n == 0 or any(len(v) < n for v in self.stage_seconds.values()):
            raise ValueError(f"stage_coverage: expected 1..{min(map(len, self.stage_seconds.values()))} "
                             f"totals (one per recorded call), got {n}")
        sums = [sum(v) for v in zip(*(vals[-n:] for vals in self.stage_seconds.values()))]
        return statistics.median(s / t for s, t in zip(sums, totals) if t > 0)

    def stage_medians(self, last: int | None = None) -> dict[str, float]:
        """Median seconds per stage over the last ``last`` calls (all calls by default)."""
        out = {}
        for name, vals in self.stage_seconds.items():
            vals = vals[-last:] if last else vals
            out[name] = statistics.median(vals) if vals else float("nan")
        return out


# --------------------------------------------------------------------------------------- MoMo-PRT
def train_small_regression(
    model,
    cache_dir: str | Path,
    vertex_index: torch.Tensor,
    *,
    kind: str,
    bands: int = 3,
    settings: SmallRegressionSettings | Mapping[str, Any] | None = None,
    progress: bool = True,
    **options: Any,
):
    """A real, small MoMo-PRT regression trained in the run: a tiny training set baked with embree (cached
    in ``cache_dir``) and the closed-form ridge fit (:func:`momoprt_torch.regression.fit_from_training_set`).

    Its weights' values do not change the timing (one GEMM over the same bytes); its images are real.
    ``settings`` (:class:`SmallRegressionSettings`, default 32 shapes, ``k=2``, 2 bake processes, as
    ``configs/table1.yaml`` always had; Python callers got 16, 1 and 1 before these settings existed) with
    ``options`` (its fields) replacing some.

    Returns:
        ``(regression, info)`` with the training-set folder, sizes and seconds.
    """
    s = coerce_settings(SmallRegressionSettings, settings, "train")
    s = coerce_settings(SmallRegressionSettings, {**asdict(s), **options}, "train")
    mask = torch.zeros(model.num_vertices, dtype=torch.bool)
    mask[vertex_index] = True
    bake = {"bands": int(bands), "kind": kind, "num_rays": int(s.num_rays), "n": int(s.n), "k": int(s.k),
            "seed": int(s.seed), "shard_size": int(s.shard_size), "vertex_mask": mask}
    out = training_set_dir(cache_dir, model, bake)
    t0 = time.perf_counter()
    ts = bake_training_set(model, out, workers=int(s.workers), progress=progress, **bake)
    t_bake = time.perf_counter() - t0
    t0 = time.perf_counter()
    reg, report = fit_from_training_set(ts, params=s.params, model=model, progress=progress)
    info = {"trained": True, "training_set": str(out), "samples": int(s.n), "num_rays": int(s.num_rays),
            "bake_seconds": t_bake, "fit_seconds": time.perf_counter() - t0,
            "validation_relative": (report.get("validation") or {}).get("relative")}
    return reg, info


def _regressions(model, mp: MomoPRTSettings, cache_dir, vertex_index, bands, progress) -> tuple[dict, dict]:
    kinds, checkpoint = mp.kinds, mp.checkpoint
    regs, info = {}, {}
    if checkpoint:
        path = Path(str(checkpoint))
        if not path.exists():
            raise FileNotFoundError(f"momo_prt.checkpoint {path} does not exist (train one with "
                                    "scripts/train.py)")
        reg = TransferRegression.load(path, model=model)
        if reg.kind not in kinds:
            raise ValueError(f"momo_prt.checkpoint holds {reg.kind!r} transfer but momo_prt.kinds is "
                             f"{list(kinds)}")
        if reg.bands != bands:
            raise ValueError(f"momo_prt.checkpoint has {reg.bands} bands, the run renders {bands}")
        if reg.vertex_index.numel() != vertex_index.numel() or not torch.equal(reg.vertex_index.cpu(),
                                                                               vertex_index):
            log.warning("momo_prt.checkpoint covers %d vertices, full PRT bakes %d (regions): the "
                        "methods shadow "
                        "different vertex sets", reg.vertex_index.numel(), vertex_index.numel())
        regs[reg.kind] = reg
        info[reg.kind] = {"trained": False, "checkpoint": str(path)}
    for kind in kinds:
        if kind in regs:
            continue
        log.info("training a small MoMo-PRT regression (%s) in the run", kind)
        regs[kind], info[kind] = train_small_regression(model, cache_dir, vertex_index, kind=kind,
                                                        bands=bands, settings=mp.train, progress=progress)
    for kind, reg in regs.items():
        reg.requires_grad_(False)
        info[kind].update(vertices=int(reg.num_vertices), params=int(reg.num_params),
                          coefficients=reg.coefficient_names,
                          weight_mb=reg.basis.numel() * reg.basis.element_size() / 2**20)
    return regs, info


# --------------------------------------------------------------------------------------- the experiment
def _stats_ms(s: TimingStats) -> dict:
    return {"median": 1e3 * s.median, "q1": 1e3 * s.q1, "q3": 1e3 * s.q3, "min": 1e3 * s.min,
            "repeats": s.repeats, "clock": s.clock}


@dataclass
class _Sampling:
    """What every method of one run shares: the model, camera, light, sample sequence and render flags."""

    model: Any
    camera: Camera
    light: torch.Tensor
    vertex_index: torch.Tensor
    pool: Any
    options: dict  # sigma, seed, per_pixel, antialias, cull_backfaces, background

    def renderer(self, method: str, **kw) -> SampleRenderer:
        return SampleRenderer(self.model, self.camera, self.light, method, vertex_index=self.vertex_index,
                              pool=self.pool, **self.options, **kw)


def _full_prt_ray_count(sampling: _Sampling, fp: FullPRTSettings, rs: RaySelectionSettings, bands: int,
                        progress: bool) -> tuple[dict, dict | None]:
    """The given ray count, or the smallest within tolerance measured on the first sample (and the sweep)."""
    if fp.num_rays:
        return {"num_rays": int(fp.num_rays), "met": None, "error": None, "tolerance": rs.tolerance,
                "given": True}, None
    first = SampleRenderer(sampling.model, sampling.camera, sampling.light, "local", **sampling.options)
    first()
    sweep = ray_count_errors(first.last["vertices"][0], sampling.model.faces, first.last["normals"][0],
                             sampling.vertex_index, kind=fp.kind, bands=bands, ray_counts=rs.ray_counts,
                             reference_rays=rs.reference_rays, light=rs.light, seed=fp.seed,
                             reference_seed=rs.reference_seed, pool=sampling.pool, progress=progress)
    return {**select_ray_count(sweep["errors"], float(rs.tolerance)), "given": False}, sweep


def _first_sample_images(sampling: _Sampling, renderers: Mapping[str, SampleRenderer],
                         references: Mapping[str, SampleRenderer], kinds: Sequence[str]):
    """The first sample's image per method (and full PRT per transfer kind), the shadowed region's pixels,
    and each image's RMS against full PRT of the same kind (local: against both)."""
    images, outputs = {}, {}
    for name, r in [*renderers.items(), *((f"full_prt_{k}", r) for k, r in references.items())]:
        r.reset()
        outputs[name] = r()
        images[name] = outputs[name].image[0]
        r.reset()
    model = sampling.model
    baked = torch.zeros(model.num_vertices, dtype=torch.bool)
    baked[sampling.vertex_index] = True
    tri_baked = baked[model.faces].all(1)
    tid = outputs["local"].fragments.triangle_id[0]
    region_px = (tid >= 0) & tri_baked[tid.clamp_min(0)]
    rmse = {}
    for kind in kinds:
        full = images[f"full_prt_{kind}"]
        rmse[f"momo_prt_{kind}_vs_full_prt"] = masked_rms(images[f"momo_prt_{kind}"], full, region_px)
        rmse[f"local_vs_full_prt_{kind}"] = masked_rms(images["local"], full, region_px)
    return images, region_px, rmse


def _time_methods(renderers: Mapping[str, SampleRenderer], full: Mapping[str, SampleRenderer],
                  fp: FullPRTSettings, repeats: int, warmup: int, min_time: float, cpu_clock: bool) -> dict:
    """Local and MoMo-PRT round robin (wall, and again on the CPU clock), then full PRT over fewer rounds;
    the per-stage medians of each."""
    log.info("timing local and MoMo-PRT: %d rounds after %d warm-up", repeats, warmup)
    rounds = {"repeats": int(repeats), "warmup": int(warmup), "min_time": float(min_time)}
    for r in renderers.values():
        r.reset()
    fast = time_round_robin(renderers, **rounds, clock="wall")
    stages = {name: r.stage_medians(fast[name].repeats) for name, r in renderers.items()}
    coverage = {name: r.stage_coverage(fast[name].samples) for name, r in renderers.items()}
    fast_cpu = None
    if cpu_clock:
        for r in renderers.values():
            r.reset()
        fast_cpu = time_round_robin(renderers, **rounds, clock="cpu")
    log.info("timing full PRT (%s, %s rays, %d processes): %d rounds after %d warm-up", fp.kind,
             sorted({r.bake["num_rays"] for r in full.values()}), fp.workers, fp.repeats, fp.warmup)
    for r in full.values():
        r.reset()
    slow = time_round_robin(full, repeats=int(fp.repeats), warmup=int(fp.warmup), clock="wall")
    stages.update({name: r.stage_medians(slow[name].repeats) for name, r in full.items()})
    coverage.update({name: r.stage_coverage(slow[name].samples) for name, r in full.items()})
    full_cpu = {name: TimingStats.from_samples(r.cpu_seconds[-slow[name].repeats:], "cpu")
                for name, r in full.items()}
    return {"fast": fast, "fast_cpu": fast_cpu, "slow": slow, "full_cpu": full_cpu, "stages": stages,
            "stage_coverage": coverage}


def _headline_metrics(t: Mapping[str, Any], kinds: Sequence[str], n_def: int, n_sel: int,
                      image_rmse: Mapping[str, float]) -> dict:
    """Times, speed-ups against full PRT (selected and default rays, wall and CPU), MoMo-PRT against local,
    image errors and the goals, as flat keys."""
    fast, fast_cpu, full_cpu, stages = t["fast"], t["fast_cpu"], t["full_cpu"], t["stages"]
    timed: dict[str, TimingStats] = {**fast, **t["slow"]}
    ref_default = f"full_prt_{n_def}rays" if n_def != n_sel else "full_prt"
    metrics: dict[str, Any] = {f"time_ms/{name}": 1e3 * s.median for name, s in timed.items()}
    metrics.update({f"speedup/{name}": timed["full_prt"].median / s.median for name, s in timed.items()})
    metrics.update({f"speedup_{n_def}rays/{name}": timed[ref_default].median / s.median
                    for name, s in timed.items()})
    if fast_cpu is not None:
        # Load-robust: CPU time of local / MoMo-PRT against full PRT's critical-path CPU time (this
        # process + the busiest bake worker), i.e. what idle cores would give.
        metrics.update({f"speedup_cpu/{name}": full_cpu["full_prt"].median / s.median
                        for name, s in fast_cpu.items()})
    metrics["time_ms_cpu/full_prt"] = 1e3 * full_cpu["full_prt"].median
    for kind in kinds:
        name = f"momo_prt_{kind}"
        metrics[f"speedup_transfer/{name}"] = stages["full_prt"]["transfer"] / stages[name]["transfer"]
        metrics[f"ratio/{name}_vs_local"] = fast[name].median / fast["local"].median
        if fast_cpu is not None:
            metrics[f"ratio_cpu/{name}_vs_local"] = fast_cpu[name].median / fast_cpu["local"].median
    metrics.update({f"image_rmse/{key}": val for key, val in image_rmse.items()})
    for kind in kinds:
        name = f"momo_prt_{kind}"
        metrics[f"goal/{name}_{GOAL_SPEEDUP:g}x_full_prt"] = bool(metrics[f"speedup/{name}"] >= GOAL_SPEEDUP)
        metrics[f"goal/{name}_within_{GOAL_LOCAL_RATIO:g}x_local"] = bool(metrics[f"ratio/{name}_vs_local"]
                                                                          <= GOAL_LOCAL_RATIO)
    return metrics


def _method_details(t: Mapping[str, Any], metrics: Mapping[str, Any], full: Mapping[str, SampleRenderer],
                    fp: FullPRTSettings) -> dict:
    """Per method: timing statistics, stage medians, speed-up and what it is."""
    fast, fast_cpu = t["fast"], t["fast_cpu"]
    methods = {}
    for name, s in {**fast, **t["slow"]}.items():
        m = {"time_ms": _stats_ms(s), "stages_ms": {k: 1e3 * v for k, v in t["stages"][name].items()},
             "stage_coverage": t["stage_coverage"][name], "speedup": metrics[f"speedup/{name}"]}
        if name in fast:
            m["method"] = "local" if name == "local" else "momo_prt"
            if fast_cpu is not None:
                m["cpu_time_ms"] = _stats_ms(fast_cpu[name])
        else:
            m.update(method="full_prt", kind=fp.kind, num_rays=full[name].bake["num_rays"],
                     workers=int(fp.workers), cpu_time_ms=_stats_ms(t["full_cpu"][name]))
        if name.startswith("momo_prt_"):
            m["kind"] = name[len("momo_prt_"):]
        methods[name] = m
    return methods


def run_table1(
    model,
    output_dir: str | Path,
    *,
    cache_dir: str | Path | None = None,
    regions: Sequence[str] | None = None,
    bands: int = 3,
    light: str | torch.Tensor = "side",
    width: int = 256,
    height: int | None = None,
    per_pixel: bool = True,
    antialias: bool = False,
    cull_backfaces: bool = False,
    background: float | Sequence[float] = 0.0,
    camera: Mapping[str, Any] | None = None,
    sigma: float = 1.0,
    seed: int = 0,
    repeats: int = 15,
    warmup: int = 2,
    min_time: float = 0.0,
    cpu_clock: bool = True,
    full_prt: FullPRTSettings | Mapping[str, Any] | None = None,
    ray_selection: RaySelectionSettings | Mapping[str, Any] | None = None,
    momo_prt: MomoPRTSettings | Mapping[str, Any] | None = None,
    save_images: bool = True,
    progress: bool = True,
) -> dict:
    """Run Table 1; write ``table1.json``, ``table1.md``, ``table1.png`` (and ``renders/``) to ``output_dir``.

    Phases: the MoMo-PRT regressions (a checkpoint, or trained in the run), the full-PRT ray count
    (:func:`ray_count_errors`), the first sample's images, round-robin timing, then the metrics.

    Args:
        model: the morphable model (its mesh is the one timed).
        output_dir: where artefacts go (created).
        cache_dir: cache of the in-run MoMo-PRT training sets (default ``output_dir/cache``).
        regions: model regions baked by full PRT and regressed by MoMo-PRT (``None``: every vertex); all
            triangles occlude; other vertices are shaded unshadowed by every method.
        bands: SH bands.
        light: the render light (preset name or ``(K, 3)``).
        width, height, per_pixel, antialias, cull_backfaces, background: render settings.
        camera: :func:`~momoprt_torch.rendering.face_camera` options (aimed at the mean shape's centre).
        sigma, seed: the sample sequence (sample ``i`` is the same for every method).
        repeats, warmup, min_time: round-robin timing of local and MoMo-PRT (medians of ``repeats``).
        cpu_clock: also time local and MoMo-PRT on the process CPU clock (ratios robust to machine load).
        full_prt: :class:`FullPRTSettings` (or a mapping of its fields).
        ray_selection: :class:`RaySelectionSettings`.
        momo_prt: :class:`MomoPRTSettings` (``train``: :class:`SmallRegressionSettings`).
        save_images: write the first sample's render per method to ``renders/`` and ``renders.png``.
        progress: progress bars.

    Returns:
        The metrics dict (also ``table1.json``): headline numbers as flat keys (``time_ms/<method>``,
        ``speedup/<method>``, ``speedup_1024rays/<method>``, ``speedup_transfer/<method>``,
        ``ratio/<method>_vs_local``, ``ratio_cpu/<method>_vs_local``, ``image_rmse/<method>_vs_full_prt``,
        ``goal/...``, ``full_prt/num_rays``, ...) and the details under ``methods``, ``ray_selection``,
        ``momo_prt``, ``settings``, ``machine``.
    """
    t_start = time.perf_counter()
    fp = coerce_settings(FullPRTSettings, full_prt, "full_prt")
    rs = coerce_settings(RaySelectionSettings, ray_selection, "ray_selection")
    mp = coerce_settings(MomoPRTSettings, momo_prt, "momo_prt")
    if int(repeats) < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    cache_dir = Path(cache_dir) if cache_dir is not None else out / "cache"
    kinds = list(mp.kinds)
    machine_start = machine_info()
    dtype = model.dtype
    vertex_index = model.region_indices(regions).cpu()
    lt = light_preset(light, bands, dtype=dtype) if isinstance(light, str) else torch.as_tensor(light)
    lt = lt.to(dtype)
    bg = (float(background) if isinstance(background, (int, float))
          else torch.as_tensor(list(background), dtype=dtype))
    cam = framing_camera(model.mean.detach(), int(width), None if height is None else int(height),
                         **dict(camera or {}))
    options = {"sigma": sigma, "seed": seed, "per_pixel": per_pixel, "antialias": antialias,
               "cull_backfaces": cull_backfaces, "background": bg}
    log.info("Table 1 on %s: %d vertices, %d triangles, %d shadowed (regions %s), %dx%d px", model.name,
             model.num_vertices, model.num_faces, vertex_index.numel(), list(regions) if regions else "all",
             cam.width, cam.height)

    # MoMo-PRT before the bake pool starts: its training set bakes with its own processes.
    t0 = time.perf_counter()
    regs, momo_info = _regressions(model, mp, cache_dir, vertex_index, bands, progress)
    momo_seconds = time.perf_counter() - t0

    workers = int(fp.workers)
    with (BakePool(workers) if workers > 1 else contextlib.nullcontext()) as pool:
        sampling = _Sampling(model, cam, lt, vertex_index, pool, options)
        selection, sweep = _full_prt_ray_count(sampling, fp, rs, bands, progress)
        n_sel, n_def = int(selection["num_rays"]), int(fp.default_rays)
        log.info("full PRT ray count: %d (%s)", n_sel, selection)
        bake = {"kind": fp.kind, "seed": int(fp.seed), "workers": workers}
        renderers = {"local": sampling.renderer("local"),
                     **{f"momo_prt_{k}": sampling.renderer("momo_prt", regression=regs[k]) for k in kinds}}
        full = {"full_prt": sampling.renderer("full_prt", bake={**bake, "num_rays": n_sel})}
        if n_def != n_sel:
            full[f"full_prt_{n_def}rays"] = sampling.renderer("full_prt", bake={**bake, "num_rays": n_def})
        # the first sample's images: MoMo-PRT against full PRT of the same transfer kind
        references = {fp.kind: full["full_prt"], **{
            k: sampling.renderer("full_prt", bake={**bake, "kind": k, "num_rays": n_sel})
            for k in kinds if k != fp.kind}}
        images, region_px, image_rmse = _first_sample_images(sampling, renderers, references, kinds)
        timing = _time_methods(renderers, full, fp, repeats, warmup, min_time, cpu_clock)
    machine_end = machine_info()

    metrics = _headline_metrics(timing, kinds, n_def, n_sel, image_rmse)
    metrics.update({
        "full_prt/num_rays": n_sel, "full_prt/selection_met": selection["met"],
        "full_prt/selection_error": selection["error"], "full_prt/kind": fp.kind, "full_prt/workers": workers,
        "mesh/name": model.name, "mesh/vertices": int(model.num_vertices), "mesh/faces": int(model.num_faces),
        "mesh/shadowed_vertices": int(vertex_index.numel()), "image/width": cam.width,
        "image/height": cam.height,
    })
    metrics.update({
        "methods": _method_details(timing, metrics, full, fp),
        "ray_selection": {"selection": selection, "sweep": sweep, **asdict(rs)},
        "momo_prt": {"regressions": momo_info, "setup_seconds": momo_seconds},
        "settings": {"regions": list(regions) if regions else None, "bands": bands,
                     "light": light if isinstance(light, str) else "custom", "per_pixel": per_pixel,
                     "antialias": antialias, "cull_backfaces": cull_backfaces, "sigma": sigma, "seed": seed,
                     "repeats": int(repeats), "warmup": int(warmup), "min_time": float(min_time),
                     "full_prt": asdict(fp), "momo_prt_kinds": kinds, "camera": dict(camera or {})},
        "paper": {"speedup": PAPER_SPEEDUP, "mesh": "about 50k vertices / 100k triangles",
                  "threads": "full PRT 6 threads (octree tracer), local and MoMo-PRT 1 thread"},
        "machine": {"start": machine_start, "end": machine_end},
        "seconds_total": time.perf_counter() - t_start,
    })
    files = []
    if save_images:
        files += _save_images(images, region_px, out)
    (out / "table1.json").write_text(json.dumps(metrics, indent=2, default=str))
    (out / "table1.md").write_text(table1_markdown(metrics))
    files += [str(out / "table1.json"), str(out / "table1.md"), str(plot_table1(metrics, out / "table1.png"))]
    metrics["files"] = files
    return metrics


def _save_images(images: dict[str, torch.Tensor], region_px: torch.Tensor, out: Path) -> list[str]:
    files = []
    srgb = {}
    for name, img in images.items():
        files.append(str(write_image(out / "renders" / f"{name}.png", img)))
        srgb[name] = linear_to_srgb(img)
    a, b = ("momo_prt_matrix", "full_prt_matrix") if "momo_prt_matrix" in srgb else ("momo_prt_vector",
                                                                                      "full_prt_vector")
    diff = difference_norm(srgb[a], srgb[b]) if a in srgb and b in srgb else None
    files.append(str(save_comparison_figure(srgb, diff, f"{a} - {b}", out / "renders.png", region_px)))
    return files


# --------------------------------------------------------------------------------------- reports
_LABELS = {"local": "local (no shadows)", "momo_prt_vector": "MoMo-PRT, vector",
           "momo_prt_matrix": "MoMo-PRT, 9x9 matrix"}


def _label(name: str, m: Mapping[str, Any]) -> str:
    if name in _LABELS:
        return _LABELS[name]
    return f"full PRT, {m.get('kind')}, {m.get('num_rays')} rays, {m.get('workers')} proc."


def _order(methods: Mapping[str, Any]) -> list[str]:
    full = sorted((n for n in methods if n.startswith("full_prt")),
                  key=lambda n: methods[n].get("num_rays", 0))
    rest = [n for n in ("momo_prt_matrix", "momo_prt_vector", "local") if n in methods]
    return full + rest


def _timing_lines(metrics: Mapping[str, Any]) -> list[str]:
    """The timing table of :func:`table1_markdown` with its stage breakdown and notes."""
    methods = metrics["methods"]
    paper = metrics["paper"]["speedup"]
    n_def = metrics["settings"]["full_prt"]["default_rays"]
    lines = [
        (f"# Table 1: time to draw and render a model sample ({metrics['mesh/name']}, "
         f"{metrics['mesh/vertices']:,} vertices, {metrics['mesh/faces']:,} triangles, "
         f"{metrics['mesh/shadowed_vertices']:,} shadowed; "
         f"{metrics['image/width']}x{metrics['image/height']} px)"),
        "",
        ("| method | ms per sample (median) | q1-q3 | CPU ms | speedup vs full PRT | speedup vs full PRT "
         f"@{n_def} rays | CPU-time speedup | paper | " + " | ".join(STAGES) + " | image RMSE vs full PRT |"),
        "|---|---|---|---|---|---|---|---|" + "---|" * len(STAGES) + "---|",
    ]
    for name in _order(methods):
        m = methods[name]
        t = m["time_ms"]
        kind = m.get("method")
        p = paper.get("full_prt" if kind == "full_prt" else kind)
        p_txt = f"{p:g}x" if p is not None and (kind != "full_prt" or name == "full_prt") else ""
        err = metrics.get(f"image_rmse/{name}_vs_full_prt")
        if name == "local":
            errs = [metrics.get(f"image_rmse/local_vs_full_prt_{k}") for k in ("matrix", "vector")]
            err = next((e for e in errs if e is not None), None)
        cpu_ms = m.get("cpu_time_ms", {}).get("median")
        sp_cpu = metrics.get(f"speedup_cpu/{name}",
                             1.0 if name == "full_prt" and cpu_ms is not None else None)
        lines.append(
            f"| {_label(name, m)} | {t['median']:.2f} | {t['q1']:.2f}-{t['q3']:.2f} | "
            f"{'' if cpu_ms is None else f'{cpu_ms:.2f}'} | {m['speedup']:.1f}x | "
            f"{metrics[f'speedup_{n_def}rays/{name}']:.1f}x | {'' if sp_cpu is None else f'{sp_cpu:.1f}x'} | "
            f"{p_txt} | "
            + " | ".join(f"{m['stages_ms'][s]:.2f}" for s in STAGES)
            + f" | {'' if err is None else f'{100 * err:.2f} %'} |")
    lines += ["",
              ("CPU ms: median CPU time (local, MoMo-PRT: a second round robin on the process clock; "
               "full PRT: "
                   "this process + the busiest bake worker, i.e. the time on idle cores); CPU-time "
                   "speedup = full "
                   "PRT's CPU ms / the method's, blind to other jobs on the machine."),
              "",
              ("Stage columns: median ms per stage (sample_mesh = draw coefficients + mesh + albedo; "
               "transfer = "
                   "nothing / `TransferRegression(theta)` / embree bake of the new shape). Image RMSE: "
                   "linear RGB "
                   "over the pixels of the shadowed region, relative to white, first sample, against "
                   "the full-PRT "
                   "render of the same transfer kind at the selected ray count (local: against matrix "
                   "full PRT)."),
              "",
              "Stages' share of each sample (median per call, the rest is bookkeeping): "
              + ", ".join(f"{_label(n, methods[n])} {100 * methods[n]['stage_coverage']:.1f} %"
                          for n in _order(methods)) + ".",
              ""]
    return lines


def _ratio_lines(metrics: Mapping[str, Any]) -> list[str]:
    """The ratios and goals section of :func:`table1_markdown`."""
    methods, paper = metrics["methods"], metrics["paper"]["speedup"]
    lines = ["## Ratios and goals", ""]
    for kind in ("matrix", "vector"):
        name = f"momo_prt_{kind}"
        if name not in methods:
            continue
        cpu = metrics.get(f"ratio_cpu/{name}_vs_local")
        lines.append(
            f"- {_LABELS[name]}: {metrics[f'speedup/{name}']:.1f}x faster than full PRT "
            f"(goal {GOAL_SPEEDUP:g}x: "
            f"{'met' if metrics[f'goal/{name}_{GOAL_SPEEDUP:g}x_full_prt'] else 'MISSED'}); "
            + (f"on CPU time {metrics[f'speedup_cpu/{name}']:.1f}x; " if f"speedup_cpu/{name}" in metrics
               else "")
            + f"transfer stage alone {metrics[f'speedup_transfer/{name}']:.0f}x; "
            f"{metrics[f'ratio/{name}_vs_local']:.2f}x the time of local (wall"
            + (f"; CPU clock {cpu:.2f}x" if cpu is not None else "")
            + f"; goal <= {GOAL_LOCAL_RATIO:g}x: "
            + ("met" if metrics[f"goal/{name}_within_{GOAL_LOCAL_RATIO:g}x_local"] else "MISSED") + ").")
    lines += [(f"- Paper (Table 1): MoMo-PRT {paper['momo_prt']:g}x, local {paper['local']:g}x faster "
               "than full "
               f"PRT (local {paper['local'] / paper['momo_prt']:.2f}x faster than MoMo-PRT).")]
    return lines


def _ray_count_lines(metrics: Mapping[str, Any]) -> list[str]:
    """The full-PRT ray-count section of :func:`table1_markdown`."""
    sel = metrics["ray_selection"]["selection"]
    lines = ["", "## Full-PRT ray count", ""]
    sweep = metrics["ray_selection"].get("sweep")
    if sweep:
        lines += [
            (f"First sample baked at each count against {sweep['reference_rays']} rays (independent seed, "
             f"{sweep['reference_seconds']:.1f} s); relative RMS shadowed irradiance under the "
             f"{metrics['ray_selection']['light']} light over the {sweep['vertices']:,} baked vertices "
             f"({100 * sweep['shadowed_fraction']:.1f} % with AO < 0.99)."),
            "",
            "| rays | bake s | rel. RMS | rel. RMS (AO < 0.99) | within tolerance |",
            "|---|---|---|---|---|",
        ]
        for r in sweep["rows"]:
            ok = r["rel_rms"] <= sel["tolerance"]
            lines.append(f"| {r['num_rays']} | {r['seconds']:.2f} | {100 * r['rel_rms']:.3f} % | "
                         f"{100 * r['shadowed_rel_rms']:.3f} % | {'yes' if ok else 'no'} |")
        lines += ["", f"Selected: {sel['num_rays']} rays ("
                  + ("the smallest count within " if sel["met"] else "NO count meets ")
                  + f"{100 * sel['tolerance']:g} %)."]
    else:
        lines.append(f"Given: {sel['num_rays']} rays (not measured in this run).")
    return lines


def _machine_lines(metrics: Mapping[str, Any]) -> list[str]:
    """The machine section of :func:`table1_markdown`."""
    ms, me = metrics["machine"]["start"], metrics["machine"]["end"]
    return ["", "## Machine", "",
              (f"torch {ms['torch']}, {ms['torch_threads']} torch thread(s) for local and MoMo-PRT, "
               "full PRT on "
               f"{metrics['full_prt/workers']} process(es); {ms['cpu_count']} cores; load average (1 min) "
               f"{ms['loadavg_1m']:.2f} at the start, {me['loadavg_1m']:.2f} at the end. Local and "
               "MoMo-PRT were "
               "timed round-robin (same faces, in turn); the machine was shared with other jobs, so "
               "the ratios "
               "are what holds up, not the absolute times.")]


def table1_markdown(metrics: Mapping[str, Any]) -> str:
    """Markdown of a :func:`run_table1` result: the timing table with the stage breakdown, the ray-count
    selection, the goals and the machine."""
    lines = (_timing_lines(metrics) + _ratio_lines(metrics) + _ray_count_lines(metrics)
             + _machine_lines(metrics))
    return "\n".join(lines) + "\n"


def plot_table1(metrics: Mapping[str, Any], path: str | Path) -> Path:
    """Bar chart (log scale) of the time per sample with its speed-up, and the share of every stage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = metrics["methods"]
    names = _order(methods)
    labels = [_label(n, methods[n]) for n in names]
    times = [methods[n]["time_ms"]["median"] for n in names]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 0.6 * len(names) + 2.2),
                                  gridspec_kw={"width_ratios": [1.3, 1]})
    y = range(len(names))
    ax.barh(y, times,
            color=["#c44e52" if n.startswith("full") else "#4c72b0" if n.startswith("momo") else "#55a868"
                             for n in names])
    for i, n in enumerate(names):
        sp = methods[n]["speedup"]
        ax.text(times[i] * 1.1, i,
                f"{times[i]:.1f} ms  ({sp:.0f}x)" if sp >= 10 else f"{times[i]:.1f} ms  ({sp:.2g}x)",
                va="center", fontsize=8)
    ax.set_xscale("log")
    ax.set_yticks(list(y), labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(min(times) / 2, max(times) * 30)
    ax.set_xlabel("ms per sample (median, log scale); (speed-up vs full PRT)")
    ax.set_title(
        f"{metrics['mesh/name']}: {metrics['mesh/vertices']:,} vertices, {metrics['image/width']} px"
    )
    left = [0.0] * len(names)
    colors = plt.get_cmap("tab10")
    for j, s in enumerate(STAGES):
        share = [100 * methods[n]["stages_ms"][s] / max(sum(methods[n]["stages_ms"].values()),
                                                        1e-12) for n in names]
        ax2.barh(y, share, left=left, color=colors(j), label=s)
        left = [a + b for a, b in zip(left, share)]
    ax2.set_yticks(list(y), [""] * len(names))
    ax2.invert_yaxis()
    ax2.set_xlim(0, 100)
    ax2.set_xlabel("share of the sample's time per stage (%)")
    ax2.legend(fontsize=7, ncol=3, loc="lower center", bbox_to_anchor=(0.5, 1.0))
    return save_figure(fig, path)
