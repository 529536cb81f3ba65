"""Which coefficients should drive MoMo-PRT when every component of a face varies (``scripts/drivers.py``).

The paper drives the regression by the first 3 shape and 3 expression components. On faces as they occur
(:func:`momoprt_torch.morphable.faces_as_they_occur`: all 100 ICT-FaceKit identity modes vary, 1-4
blendshapes are active) the components that change the shadows most are others (``jawOpen``, lip
blendshapes, identity modes that reshape the mouth and eyes), and each driver costs a ``V x D`` slice of
the basis (3.05 MB on the 9,409-vertex ICT face with 9x9 transfer) that every evaluation reads. This study

1. ranks every component by **greedy forward selection** on a cheap proxy of the image error: the baked
   transfer of the training set, shaded with the study's lights and the mean shape's normals and weighted
   per vertex by how many pixels of a frontal render it covers (so hidden vertices count as little as in
   an image). One pass over the shards accumulates the float64 normal equations of all components; any
   subset is then solved and scored on held-out shards from those statistics alone
   (:meth:`~momoprt_torch.regression.NormalEquations.select`);
2. fits the real regression (every transfer coefficient) for prefixes of the ranking and for comparison
   sets (the paper's 3 + 3, first-k), from one more pass, and measures their **image and per-vertex errors**
   on validation faces (their own seed, not the main job's held-out seed) against full-PRT bakes, with the
   local model for scale;
3. measures what each ``P`` costs: basis size and the time of one transfer / shaded-irradiance evaluation;
4. fits the recommended prefix (``selection.recommend`` drivers) on prefixes of the training set (fewer
   shapes) and on variant training sets (other ray counts, distance ranges; each baked once and cached) and
   measures the same errors, with each set's bake cost, for the training-set knobs.

The ranking is cached under ``cache_dir/drivers`` (keyed by the training set and the selection settings), so
a rerun with other tables or variants does not repeat the greedy scan.

Outputs in the run dir: ``drivers.md`` (the ranking and the speed-against-error table), ``drivers.json``,
``drivers.png`` (error against P and against time) and ``metrics.json``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from ..morphable import MorphableModel
from ..plotting import save_figure
from ..prt import bake_training_set, bake_transfer, cached_training_set, training_set_dir
from ..radiance import cosine_lobe
from ..regression import NormalEquations, fit_ridge, split_holdout, training_batches
from ..regression.ridge import ridge_path
from ..rendering import face_camera, rasterize
from ..sh import light_preset
from ..timing import machine_info, time_round_robin
from ..transfer import (
    TransferRegression,
    coefficient_names,
    pack_basis,
    parse_coefficients,
    theta_from_coefficients,
)
from .approximation import (
    cached_reference_transfers,
    evaluate_approximation,
    evaluation_shapes,
    mean_within,
    summarise_by_distance,
)

log = logging.getLogger(__name__)

__all__ = [
    "component_names",
    "fit_prefix",
    "frontal_pixel_weights",
    "greedy_selection",
    "light_projection",
    "run_driver_study",
    "subset_error",
]


def component_names(model: MorphableModel) -> list[str]:
    """``shape:i`` for every identity component, then ``expression:j`` (with its name where the model has
    one)."""
    return [f"shape:{i}" for i in range(model.num_shape)] + [
        f"expression:{j} ({n})" if not n.startswith("expression") else f"expression:{j}"
        for j, n in enumerate(model.expression_names)]


def frontal_pixel_weights(model: MorphableModel, shape: torch.Tensor, expression: torch.Tensor,
                          vertex_index: torch.Tensor, size: int = 128) -> torch.Tensor:
    """How much each baked vertex shows in frontal renders: ``(V',)`` float64 summing to one.

    Every face ``shape (N, Ks)`` / ``expression (N, Ke)`` is rasterised by the main job's frontal camera;
    the barycentric weights of the pixels whose triangle lies in the baked region are summed per vertex and
    averaged over the faces. Weighting per-vertex squared errors by it approximates an image error.
    """
    inside = torch.zeros(model.num_vertices, dtype=torch.bool)
    inside[vertex_index] = True
    face_in = inside[model.faces.cpu()].all(1)
    cam = face_camera(size, distance=600.0, field_of_view_mm=260.0)
    total = torch.zeros(model.num_vertices, dtype=torch.float64)
    with torch.no_grad():
        for i in range(shape.shape[0]):  # one render per face
            frags = rasterize(model(shape[i: i + 1], expression[i: i + 1]).cpu().float(), model.faces.cpu(),
                              cam)
            tri, bary = frags.triangle_id[0], frags.bary[0]
            hit = (tri >= 0) & face_in[tri.clamp_min(0)]
            total.index_add_(0, model.faces.cpu()[tri[hit]].reshape(-1), bary[hit].reshape(-1).double())
    w = total[vertex_index].clamp_min(0.0)  # barycentrics are a hair negative at edges
    if float(w.sum()) <= 0:
        raise ValueError("frontal_pixel_weights: no baked vertex is visible from the frontal camera")
    return w / w.sum()


def light_projection(model: MorphableModel, vertex_index: torch.Tensor, lights: dict[str, torch.Tensor],
                     kind: str, weights: torch.Tensor | None = None) -> torch.Tensor:
    """``(V', D, L)`` float64 map from a vertex's transfer ``(D,)`` to its outgoing radiance under each light
    (mean albedo's RMS over RGB / pi, the mean shape's normals for matrix transfer), times ``sqrt(weights)``.

    ``einsum("nvd,vdl->nvl", transfer, projection)`` then gives per-vertex radiance whose squared error,
    summed over vertices, is the weighted mean squared radiance error.
    """
    idx = vertex_index.long().cpu()
    bands = round(math.sqrt(next(iter(lights.values())).shape[0]))
    lmat = torch.stack([light.double().cpu()[:, 0] for light in lights.values()], 1)  # (K, L), white lights
    albedo = model.albedo_mean.detach().cpu()[idx].double().pow(2).mean(1).sqrt() / math.pi  # (V',)
    scale = albedo * (weights.double().sqrt() if weights is not None else 1.0)
    if kind == "vector":
        return scale[:, None, None] * lmat[None]
    with torch.no_grad():
        normals = model.vertex_normals(model.mean[None])[0].cpu()[idx].double()
    c = cosine_lobe(normals, bands)  # (V', K), float64 like the normals
    proj = c[:, :, None, None] * lmat[None, None]  # (V', K_j, K_k, L): E = sum_j c_j (T l)_j
    return (scale[:, None, None, None] * proj).reshape(idx.numel(), -1, lmat.shape[1])


def _projected_statistics(ts, projection: torch.Tensor, coefficients, train_ids, val_ids, progress: bool):
    """One pass: normal equations of the projected radiance on every coefficient, training and held-out
    shards."""
    proj = projection.float()
    stats = {"train": None, "validation": None}
    for i in tqdm(range(ts.num_shards), desc="drivers: projected statistics", disable=not progress,
                  leave=False):
        part = "validation" if i in val_ids else "train" if i in train_ids else None
        if part is None:
            continue
        shard = ts.load_shard(i)
        theta = theta_from_coefficients(shard["shape"], shard["expression"], coefficients).double()
        y = torch.einsum("nvd,vdl->nlv", shard["transfer"], proj).reshape(theta.shape[0], -1)
        if stats[part] is None:
            ref = stats["train"] if part == "validation" else stats["validation"]
            stats[part] = NormalEquations.empty(theta.shape[1], y.shape[1],
                                                x_shift=None if ref is None else ref.x_shift,
                                                y_shift=None if ref is None else ref.y_shift)
        stats[part].update(theta, y)
    return stats["train"], stats["validation"]


def subset_error(train: NormalEquations, validation: NormalEquations, indices: Sequence[int], ridge: float,
                 num_lights: int) -> torch.Tensor:
    """Held-out RMS radiance error ``(L,)`` per light of the ridge fit on ``train`` with the parameters
    ``indices`` (projected statistics: outputs light-major, vertex-minor)."""
    sub_t, sub_v = train.select(indices), validation.select(indices)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # rank warnings are expected while scanning candidates
        (_, weight, offset), = list(ridge_path(sub_t, [ridge]))
    sse = sub_v.sse(weight, offset, per_output=True).view(num_lights, -1).sum(1)
    return (sse / max(validation.count, 1)).sqrt()


def greedy_selection(train: NormalEquations, validation: NormalEquations, max_params: int,
                     goals: Sequence[float], ridge: float = 1e-3, candidates: Sequence[int] | None = None,
                     progress: bool = True) -> tuple[list[int], list[list[float]]]:
    """Greedy forward selection: at each step add the parameter (of ``candidates``, default all) that most
    lowers the held-out error ``sum_l (error_l / goal_l)^2``. Returns the order and the per-light RMS errors
    after each step."""
    goals_t = torch.tensor([float(g) for g in goals], dtype=torch.float64)
    pool = list(range(train.num_params)) if candidates is None else [int(c) for c in candidates]
    chosen: list[int] = []
    curve: list[list[float]] = []
    for _ in tqdm(range(min(max_params, len(pool))), desc="drivers: greedy selection", disable=not progress):
        best = None
        for c in pool:
            if c in chosen:
                continue
            err = subset_error(train, validation, chosen + [c], ridge, len(goals))
            score = float((err / goals_t).pow(2).sum())
            if best is None or score < best[0]:
                best = (score, c, err)
        chosen.append(best[1])
        curve.append(best[2].tolist())
    return chosen, curve


def _transfer_statistics(ts, coefficients, train_ids, val_ids, progress: bool):
    """One pass: full-transfer normal equations of ``coefficients`` (training and held-out shards)."""
    stats = {"train": None, "validation": None}
    for i in tqdm(range(ts.num_shards), desc="drivers: transfer statistics", disable=not progress,
                  leave=False):
        part = "validation" if i in val_ids else "train" if i in train_ids else None
        if part is None:
            continue
        shard = ts.load_shard(i)
        theta = theta_from_coefficients(shard["shape"], shard["expression"], coefficients).double()
        y = shard["transfer"].reshape(theta.shape[0], -1)
        if stats[part] is None:
            ref = stats["train"] if part == "validation" else stats["validation"]
            stats[part] = NormalEquations.empty(theta.shape[1], y.shape[1],
                                                x_shift=None if ref is None else ref.x_shift,
                                                y_shift=None if ref is None else ref.y_shift)
        stats[part].update(theta, y)
    return stats["train"], stats["validation"]


def _solve_subset(train, validation, indices, ridge_grid) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Ridge weight chosen on the held-out statistics, then the solve on all of them."""
    sub_t, sub_v = train.select(indices), validation.select(indices)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        best = min(((float(sub_v.sse(w, b)), lam) for lam, w, b in ridge_path(sub_t, ridge_grid)))
        (_, weight, offset), = list(ridge_path(sub_t + sub_v, [best[1]]))
    return weight, offset, best[1]


def _errors(model, shapes, lights, refs, image_size: int, within: float, reg) -> dict[str, float]:
    """Mean errors within ``within`` sigma (% of white) of ``reg`` and the local model on the validation
    faces."""
    res = evaluate_approximation(model, reg, shapes, lights, refs, image_size=image_size)
    return {k: 100 * v for k, v in mean_within(summarise_by_distance(res), within).items()}


def _regression(weight, offset, coefficients, ts, model) -> TransferRegression:
    d = ts.coeff_dim
    nv = ts.num_vertices
    basis = pack_basis(weight.float().view(-1, nv, d), offset.float().view(nv, d))
    return TransferRegression(nv, ts.bands, ts.kind, coefficients, basis=basis, vertex_index=ts.vertex_index,
                              model_hash=model.model_hash())


def _costs(reg: TransferRegression, repeats: int) -> dict[str, float]:
    light = light_preset("side", bands=reg.bands)
    normals = torch.nn.functional.normalize(torch.randn(1, reg.num_vertices, 3), dim=-1)
    theta = torch.zeros(1, reg.num_params)
    with torch.no_grad():
        t = time_round_robin({"transfer": lambda: reg(theta),
                              "irradiance": lambda: reg.irradiance(theta, light, normals
                                                                   if reg.kind == "matrix" else None)},
                             repeats=repeats, clock="cpu")
    return {"basis_mb": reg.basis.numel() * reg.basis.element_size() / 2**20,
            "transfer_ms": 1e3 * t["transfer"].median, "irradiance_ms": 1e3 * t["irradiance"].median}


def _subsets(
    order: list[int], table: Sequence[int], compare: dict[str, Any], model
) -> dict[str, list[tuple[str, int]]]:
    """Driver sets to fit for real: greedy prefixes of the table's sizes, then the comparison sets."""
    names = [("shape", i) for i in range(model.num_shape)] + [("expression",
                                                               j) for j in range(model.num_expression)]
    out = {f"greedy {p}": [names[c] for c in order[:p]] for p in table if p <= len(order)}
    for label, spec in (compare or {}).items():
        out[label] = parse_coefficients(spec, model.num_shape, model.num_expression)
    return out


def fit_prefix(training_set, coefficients, n: int, ridge_grid: Sequence[float], holdout_fraction: float = 0.2,
               ) -> tuple[TransferRegression, float]:
    """Ridge fit on the first ``n`` samples of a training set: the last ``holdout_fraction`` of them choose
    the
    ridge weight, then all ``n`` are refitted. Returns the module and the chosen weight."""
    n = min(int(n), training_set.num_samples)
    n_val = max(1, round(holdout_fraction * n))
    fit = fit_ridge(training_batches(training_set, coefficients, range(n - n_val)), ridge=list(ridge_grid),
                    validation=training_batches(training_set, coefficients, range(n - n_val, n)))
    module = fit.to_module(training_set.bands, training_set.kind, coefficients,
                           vertex_index=training_set.vertex_index, model_hash=training_set.model_hash)
    return module, fit.ridge


def _ranking_key(ts, sel: dict, light_names: list[str]) -> str:
    keep = {k: sel.get(k) for k in ("max_params", "holdout_fraction", "ridge", "goals", "candidates",
                                     "weights_image_size")}
    blob = json.dumps({"set": str(Path(ts.path).name), "lights": light_names, **keep}, sort_keys=True,
                      default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _ranking(ts, model, sel, lights, everything, progress, cache_dir) -> dict:
    """Greedy ranking on the projected statistics (cached on disk): order, curve, all-components error."""
    light_names = list(lights)
    path = Path(cache_dir) / "drivers" / f"ranking-{_ranking_key(ts, sel, light_names)}.json"
    if path.exists():
        return json.loads(path.read_text())
    goals = dict(sel.get("goals", {"side": 0.005, "ambient": 0.007}))
    train_ids, val_ids, _ = split_holdout(ts.num_shards, float(sel.get("holdout_fraction", 0.2)))
    held = [ts.load_shard(i) for i in val_ids]
    weights = frontal_pixel_weights(model, torch.cat([h["shape"] for h in held]),
                                    torch.cat([h["expression"] for h in held]), ts.vertex_index,
                                    int(sel.get("weights_image_size", 128)))
    del held
    proj = light_projection(model, ts.vertex_index, lights, ts.kind, weights)
    p_train, p_val = _projected_statistics(ts, proj, everything, train_ids, val_ids, progress)
    ridge = float(sel.get("ridge", 1e-3))
    pool = None if sel.get("candidates") is None else [everything.index(c) for c in parse_coefficients(
        sel["candidates"], model.num_shape, model.num_expression)]
    order, curve = greedy_selection(p_train, p_val, int(sel.get("max_params", 60)),
                                    [goals[n] for n in light_names], ridge, pool, progress)
    out = {"order": order, "curve": curve,
           "all": subset_error(p_train, p_val, list(range(len(everything))), ridge,
                               len(light_names)).tolist()}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")  # one per writer: a cache may be shared
    tmp.write_text(json.dumps(out))
    tmp.replace(path)
    return out


def _bake_seconds(model, bake: dict, mask, repeats: int = 3) -> float:
    """Median CPU seconds of one training bake of the mean shape with these settings (one process)."""
    opts = {k: v for k, v in bake.items() if k not in ("workers",)}
    with torch.no_grad():
        verts = model()[0].cpu()
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        bake_transfer(verts, model.faces.cpu(), vertex_mask=mask, progress=False, **opts)
        times.append(time.process_time() - t0)
    return sorted(times)[len(times) // 2]


def _training_rows(model, ts, coeffs, training: dict, bake: dict, dataset: dict, mask, ridge_grid, evaluate,
                   cache_dir, workers, progress) -> list[dict]:
    """The recommended drivers fitted on prefixes of the training set and on variant training sets."""
    rows = []
    repeats = int(training.get("bake_repeats", 3))
    base_cost = _bake_seconds(model, bake, mask, repeats)
    for n in training.get("prefixes", ()):
        reg, lam = fit_prefix(ts, coeffs, int(n), ridge_grid)
        rows.append({"set": f"first {int(n)} shapes", "n": int(n), "num_rays": int(bake.get("num_rays", 0)),
                     "bake_cpu_s_per_shape": base_cost, "ridge": lam, **evaluate(reg)})
    for label, change in (training.get("variants") or {}).items():
        b, d = dict(bake, **(change.get("bake") or {})), dict(dataset, **(change.get("dataset") or {}))
        opts = dict(**b, **d, vertex_mask=mask)
        vts = bake_training_set(model, training_set_dir(cache_dir, model, opts), workers=workers,
                                progress=progress, **opts)
        reg, lam = fit_prefix(vts, coeffs, vts.num_samples, ridge_grid)
        rows.append({"set": label, "n": vts.num_samples, "num_rays": int(b.get("num_rays", 0)),
                     "bake_cpu_s_per_shape": _bake_seconds(model, b, mask, repeats), "ridge": lam,
                     **evaluate(reg)})
    return rows


def run_driver_study(
    model: MorphableModel,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    bake: dict,
    dataset: dict,
    regions: Sequence[str] | None = ("face",),
    evaluation: dict | None = None,
    selection: dict | None = None,
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """Rank the components, fit prefixes of the ranking and comparison sets, measure error and cost.

    Args:
        model: the morphable model.
        output_dir: where ``drivers.md``, ``drivers.json``, ``drivers.png`` and ``metrics.json`` go.
        cache_dir: the training set (the main job's, with the same ``bake`` / ``dataset``) and the
            validation references are cached here.
        bake, dataset: the training set, as :func:`momoprt_torch.experiments.training.run_training` takes
            them.
        regions: baked and regressed vertices.
        evaluation: validation faces: ``distances``, ``per_distance``, ``seed`` (not the main job's),
            ``num_rays`` (references), ``lights``, ``image_size``, ``faces`` (sampler options), ``within``.
        selection: ``max_params`` (greedy steps), ``holdout_fraction`` (held-out shards for the greedy scores
            and the ridge choice), ``ridge`` (of the greedy scans), ``ridge_grid``, ``goals`` (per light,
            weights of the greedy score), ``candidates`` (driver spec of the components ranked; default all),
            ``table`` (prefix sizes fitted for real), ``compare`` (label -> driver spec),
            ``weights_image_size`` (renders of the pixel weights), ``timing_repeats``, ``recommend`` (the
            prefix size recommended and used for the training-set rows; default the last table size),
            ``training`` (``prefixes``: shape counts of the base set; ``variants``: label ->
            ``{"bake": {...}, "dataset": {...}}`` changes of the base set, each baked and cached;
            ``bake_repeats``: bakes of the mean shape timed per setting).
        workers: ray-casting processes.
        progress: progress bars.

    Returns:
        The metrics: ``ranking`` (names in greedy order), ``proxy_curve``, ``rows`` (one per fitted set:
        ``P``, errors within 2 sigma, costs), ``local`` (the local model's errors), ``recommended``
        (``P``, ``params``), ``training`` (one row per training-set prefix / variant).

    Raises:
        ValueError: bad selection settings, before anything is baked.
    """
    sel = dict(selection or {})
    evaluation = dict(evaluation or {})
    max_params = int(sel.get("max_params", 60))
    table = [int(p) for p in sel.get("table", (6, 10, 20, 30, 40, 60))]
    goals = dict(sel.get("goals", {"side": 0.005, "ambient": 0.007}))
    if max_params < 1 or any(p < 1 for p in table):
        raise ValueError(f"selection: expected max_params >= 1 and table sizes >= 1, got {max_params} "
                         f"and {table}")
    light_names = list(evaluation.get("lights", ["side", "ambient"]))
    if set(goals) != set(light_names):
        raise ValueError(f"selection.goals: expected one goal per light {light_names}, got {sorted(goals)}")
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    ts = cached_training_set(model, cache_dir, regions=regions, workers=workers, progress=progress, **bake,
                             **dataset)
    vertex_index = ts.vertex_index
    mask = torch.zeros(model.num_vertices, dtype=torch.bool)
    mask[vertex_index] = True
    train_ids, val_ids, _ = split_holdout(ts.num_shards, float(sel.get("holdout_fraction", 0.2)))
    if not val_ids:
        raise ValueError("selection: the training set needs at least two shards (one is held out)")
    lights = {name: light_preset(name, bands=ts.bands, dtype=torch.float64) for name in light_names}
    everything = parse_coefficients("all", model.num_shape, model.num_expression)
    names = component_names(model)
    ranking = _ranking(ts, model, sel, lights, everything, progress, cache_dir)
    order, curve, proxy_all = ranking["order"], ranking["curve"], ranking["all"]

    subsets = _subsets(order, table, sel.get("compare"), model)
    union = list(dict.fromkeys(c for s in subsets.values() for c in s))
    t_train, t_val = _transfer_statistics(ts, union, train_ids, val_ids, progress)
    shapes = evaluation_shapes(model, union, distances=evaluation.get("distances", (0.5, 1.0, 1.5, 2.0)),
                               per_distance=int(evaluation.get("per_distance", 4)),
                               seed=int(evaluation.get("seed", 77)),
                               setting="faces", faces=evaluation.get("faces"))
    ref_options = {k: v for k, v in bake.items() if k not in ("bands", "kind", "num_rays")}
    ref_options.update(num_rays=int(evaluation.get("num_rays", 1024)), workers=workers)
    refs, _ = cached_reference_transfers(model, shapes, ts.bands, ts.kind, vertex_index, ref_options,
                                         cache_dir, progress)
    within = float(evaluation.get("within", 2.0))
    evaluate = functools.partial(_errors, model, shapes, lights, refs, int(evaluation.get("image_size", 256)),
                                 within)
    ridge_grid = list(sel.get("ridge_grid", (1e-4, 1e-3, 1e-2, 1e-1, 1.0)))
    rows = []
    for label, coeffs in tqdm(subsets.items(), desc="drivers: fit and evaluate", disable=not progress):
        weight, offset, lam = _solve_subset(t_train, t_val, [union.index(c) for c in coeffs], ridge_grid)
        reg = _regression(weight, offset, coeffs, ts, model)
        err = evaluate(reg)
        rows.append({"set": label, "P": len(coeffs), "ridge": lam, "coefficients": coefficient_names(coeffs),
                     **{k: v for k, v in err.items() if k.startswith("momo_prt")},
                     **_costs(reg, int(sel.get("timing_repeats", 9)))})
        del reg, weight, offset
    local = {k: v for k, v in err.items() if k.startswith("local")}
    del t_train, t_val
    recommend = int(sel.get("recommend", table[-1]))
    rec = [everything[c] for c in order[:recommend]]
    training = _training_rows(model, ts, rec, dict(sel.get("training") or {}), bake, dataset, mask,
                              ridge_grid, evaluate, cache_dir, workers, progress)
    metrics = {
        "model": model.summary(), "training_set": {"dir": str(ts.path), "samples": ts.num_samples},
        "lights": light_names, "goals": goals,
        "ranking": [names[c] for c in order],
        "ranking_params": coefficient_names([everything[c] for c in order]),
        "proxy_curve": [{"P": i + 1, "added": names[c],
                         **{f"proxy_{n}": 100 * e for n, e in zip(light_names, errs)}}
                        for i, (c, errs) in enumerate(zip(order, curve))],
        "proxy_all": {f"proxy_{n}": 100 * e for n, e in zip(light_names, proxy_all)},
        "rows": rows, "local": local, "validation": {**evaluation, "num_faces": int(shapes.distance.numel())},
        "recommended": {"P": len(rec), "params": ",".join(coefficient_names(rec))}, "training": training,
        "seconds": time.perf_counter() - t_start, "machine": machine_info(),
    }
    (output_dir / "drivers.json").write_text(json.dumps(metrics, indent=1, default=str))
    (output_dir / "metrics.json").write_text(json.dumps(metrics, indent=1, default=str))
    (output_dir / "drivers.md").write_text(drivers_report(metrics))
    plot_drivers(metrics, output_dir / "drivers.png")
    return metrics


def drivers_report(m: dict) -> str:
    """``drivers.md``: the speed-against-error table of the fitted sets, then the greedy ranking."""
    lights = m["lights"]
    head = " | ".join(f"MoMo-PRT image, {n} (%)" for n in lights) + " | " + " | ".join(
        f"per vertex, {n} (%)" for n in lights)
    lines = [f"# Driving coefficients on faces as they occur: {m['model']['name']}", "",
             f"Training set: {m['training_set']['samples']} shapes ({m['training_set']['dir']}); validation: "
             f"{m['validation']['num_faces']} faces (seed {m['validation'].get('seed')}), mean "
             "within 2 sigma; "
             f"local model: " + ", ".join(f"{k} {v:.3f} %" for k, v in sorted(m["local"].items())) + ".", "",
             f"| set | P | {head} | basis (MiB) | transfer (ms) | irradiance (ms) | ridge |",
             "| --- | --- | " + " | ".join("---" for _ in range(2 * len(lights))) + " | --- | --- | "
                                                                                    "--- | --- |"]
    for r in m["rows"]:
        vals = [r.get(f"momo_prt_image/{n}", float("nan")) for n in lights] + [r.get(f"momo_prt/{n}",
                                                                                     float("nan"))
                                                                               for n in lights]
        lines.append(f"| {r['set']} | {r['P']} | " + " | ".join(f"{v:.3f}" for v in vals)
                     + f" | {r['basis_mb']:.1f} | {r['transfer_ms']:.2f} | {r['irradiance_ms']:.2f} | "
                       f"{r['ridge']:g} |")
    if m.get("training"):
        lines += ["", f"## Training set knobs (the recommended {m['recommended']['P']} drivers)", "",
                  f"| training set | shapes | rays | bake CPU s / shape | offline CPU s | {head} | ridge |",
                  "| --- | --- | --- | --- | --- | " + " | ".join("---" for _ in range(2 * len(lights)))
                  + " | --- |"]
        for r in m["training"]:
            vals = [r.get(f"momo_prt_image/{n}", float("nan")) for n in lights] + [
                r.get(f"momo_prt/{n}", float("nan")) for n in lights]
            lines.append(f"| {r['set']} | {r['n']} | {r['num_rays']} | {r['bake_cpu_s_per_shape']:.3f} | "
                         f"{r['n'] * r['bake_cpu_s_per_shape']:.0f} | " + " | ".join(f"{v:.3f}" for v in vals)
                         + f" | {r['ridge']:g} |")
        lines += [
            "",
            f"Recommended `regression.params` ({m['recommended']['P']}): `{m['recommended']['params']}`",
        ]
    lines += ["",
              "## Greedy ranking (proxy: held-out shards, pixel-weighted per-vertex radiance, % of white)",
              "", "| P | added | " + " | ".join(f"proxy {n}" for n in lights) + " |",
              "| --- | --- | " + " | ".join("---" for _ in lights) + " |"]
    for r in m["proxy_curve"]:
        lines.append(f"| {r['P']} | {r['added']} | " + " | ".join(f"{r[f'proxy_{n}']:.3f}" for n in lights)
                     + " |")
    lines += ["", "All components: " + ", ".join(f"{k} {v:.3f}" for k, v in m["proxy_all"].items()) + ".", "",
              "Ranking as `regression.params`: `" + ",".join(m["ranking_params"]) + "`", ""]
    return "\n".join(lines)


def plot_drivers(m: dict, path: Path) -> Path:
    """Image error against P (greedy prefixes and comparison sets) and against the irradiance time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for light, marker in zip(m["lights"], "os"):
        for greedy, style in ((True, "-"), (False, "none")):
            rows = [r for r in m["rows"] if r["set"].startswith("greedy") == greedy]
            ys = [r.get(f"momo_prt_image/{light}", float("nan")) for r in rows]
            lab = f"{light}, {'greedy prefixes' if greedy else 'comparison sets'}"
            axes[0].plot([r["P"] for r in rows], ys, marker=marker, ls=style, label=lab)
            axes[1].plot([r["irradiance_ms"] for r in rows], ys, marker=marker, ls=style, label=lab)
            if not greedy:
                for r, y in zip(rows, ys):
                    axes[0].annotate(r["set"], (r["P"], y), fontsize=7, xytext=(3, 3),
                                     textcoords="offset points")
        proxy = [r[f"proxy_{light}"] for r in m["proxy_curve"]]
        axes[0].plot(range(1, len(proxy) + 1), proxy, ":", lw=1, label=f"{light}, proxy (held-out shards)")
    for ax, xl in zip(axes, ("driving coefficients P", "shaded irradiance per evaluation [ms, CPU]")):
        ax.set_xlabel(xl)
        ax.set_ylabel("image error vs full PRT [% of white]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[0].set_title("error against P (faces as they occur)", fontsize=9)
    axes[1].set_title("error against cost", fontsize=9)
    return save_figure(fig, path)
