"""Fitting a folder of photographs: ``python scripts/fit.py target.images='photos/*.jpg'`` (or a directory).

A folder run is a loop over images in small phases:

1. :func:`list_images` expands the glob / directory; :func:`item_names` gives every image its own output
   folder name (the file stem, made unique).
2. :func:`prepare_items` reads each image, takes its landmark file (``<stem>.pts`` / ``<stem>.json``
   beside it, or ``target.landmarks`` for a single image) or detects the faces (one, or every face with
   ``target.face=all``), crops and resizes. A bad image (unreadable, no face) becomes a failed row and
   the run goes on. Images whose folder holds a finished ``result.json`` are skipped (a rerun with the
   same ``hydra.run.dir`` resumes).
3. :func:`fit_items` fits the ready images per shading mode, in batches of ``folder.batch_size`` images
   of equal size (auto crops are square, so after the resize to ``width`` they all are) through the
   batched :class:`~momoprt_torch.fitting.Fitter`; :func:`split_result` cuts a batch's
   :class:`~momoprt_torch.fitting.FitResult` into per-image ones. A batch that fails is retried image by
   image, so one bad fit costs only itself.
4. Per image the outputs of a single fit (:func:`~.photo.write_fit_outputs`, layers included) go to
   ``<name>/<shading>/``, then ``<name>/result.json`` marks it done. The run writes
   ``summary.csv`` / ``summary.json`` (one row per image: status, error, fit losses, landmark error,
   time) and ``contact_sheet.png``.
"""

from __future__ import annotations

import csv
import glob
import json
import logging
import math
import textwrap
import time
from collections.abc import Mapping, Sequence
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from ..fitting import detect_landmarks, fit
from ..io import read_image, write_image
from ..plotting import save_figure
from .photo import (
    SHADING_SHORT,
    comparison_figure,
    load_photo,
    photo_camera,
    prepare_photo,
    write_fit_outputs,
)
from .training import ensure_transfer

__all__ = [
    "IMAGE_EXTENSIONS",
    "contact_sheet",
    "fit_items",
    "item_names",
    "list_images",
    "prepare_items",
    "run_folder",
    "split_result",
    "write_summary",
]

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".exr", ".hdr", ".ppm", ".pgm")
DONE = "result.json"


def list_images(spec: str | Path | Sequence[str | Path]) -> list[Path]:
    """Sorted image files of a directory (by extension, :data:`IMAGE_EXTENSIONS`), a glob pattern, a file,
    or a list of those.

    Raises:
        FileNotFoundError: nothing matches (the message names the pattern).
    """
    specs = [spec] if isinstance(spec, (str, Path)) else list(spec)
    out: list[Path] = []
    for s in specs:
        p = Path(str(s)).expanduser()
        if p.is_dir():
            out += sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_EXTENSIONS)
        elif p.is_file():
            out.append(p)
        else:
            out += sorted(Path(f) for f in glob.glob(str(p), recursive=True) if Path(f).is_file())
    if not out:
        raise FileNotFoundError(f"target.images: no image matches {spec!r} (a directory, a glob such as "
                                "'photos/*.jpg', or a list of files)")
    return list(dict.fromkeys(out))


def item_names(paths: Sequence[Path]) -> list[str]:
    """One output folder name per image: the stem, with the extension (then a counter) added on clashes."""
    stems = [p.stem for p in paths]
    names, used = [], set()
    for p, stem in zip(paths, stems):
        name = stem if stems.count(stem) == 1 else f"{stem}_{p.suffix.lstrip('.').lower()}"
        base, k = name, 1
        while name in used:
            k += 1
            name = f"{base}_{k}"
        used.add(name)
        names.append(name)
    return names


def _landmark_file(path: Path) -> Path | None:
    for ext in (".pts", ".json"):
        f = path.with_suffix(ext)
        if f.is_file():
            return f
    return None


def prepare_items(paths: Sequence[Path], names: Sequence[str], target: Mapping[str, Any], width: int | None,
                  output_dir: Path, skip_done: bool = True) -> tuple[list[dict], list[dict]]:
    """Read, detect / load landmarks, crop and resize every image.

    Returns:
        ``(items, rows)``: items ready to fit (``name``, ``path``, ``face``, and
        :func:`~.photo.prepare_photo`'s keys), and summary rows of the images that failed
        (``status="failed"``, ``error``) or were finished before (``status="skipped"``, the old row).
    """
    tcfg = dict(target or {})
    items: list[dict] = []
    rows: list[dict] = []
    # Folder runs always crop around the face (crop=null means auto here): equal-sized crops batch.
    opts = {"width": width, "crop": tcfg.get("crop") or "auto",
            "crop_margin": float(tcfg.get("crop_margin", 0.6)),
            "detector": str(tcfg.get("detector", "hog")), "upsample": int(tcfg.get("upsample", 1))}
    for path, name in zip(paths, names):
        t0 = time.perf_counter()
        done = output_dir / name / DONE
        if skip_done and done.is_file():
            rows.append({**json.loads(done.read_text()), "status": "skipped"})
            continue
        try:
            given = tcfg.get("landmarks")
            lm_file = (None if given == "detect" else given if given and len(paths) == 1
                       else _landmark_file(path))
            photo = load_photo(path, lm_file, tcfg.get("linear"))
            if photo["landmarks"] is None and tcfg.get("face") == "all":
                pts, vis, boxes = detect_landmarks(photo["image"], face="all", detector=opts["detector"],
                                                   upsample=opts["upsample"])
                for k in range(pts.shape[0]):
                    ready = prepare_photo({**photo, "landmarks": pts[k], "visible": vis[k]}, **opts)
                    items.append({**ready, "detected": True, "box": boxes[k].tolist(),
                                  "name": f"{name}_face{k}",
                                  "path": str(path), "face": k, "prepare_s": time.perf_counter() - t0})
                continue
            ready = prepare_photo(photo, face=tcfg.get("face"), **opts)
            items.append({**ready, "name": name, "path": str(path), "face": tcfg.get("face"),
                          "prepare_s": time.perf_counter() - t0})
        except Exception as e:  # noqa: BLE001 (a bad image is a row of the report, not the end of the run)
            log.warning("%s: skipped (%s: %s)", path, type(e).__name__, e)
            rows.append({"name": name, "path": str(path), "status": "failed",
                         "error": f"{type(e).__name__}: {e}"})
    return items, rows


def split_result(result, i: int):
    """The ``i``-th image of a batched :class:`~momoprt_torch.fitting.FitResult` (history, stages and
    timings stay those of the batch)."""
    cam = result.camera
    cam_i = replace(cam, focal=cam.focal[i:i + 1], principal=cam.principal[i:i + 1],
                    rotation=cam.rotation[i:i + 1],
                    translation=cam.translation[i:i + 1]) if cam.batch_size > 1 else cam
    out = {}
    for f in fields(result):
        v = getattr(result, f.name)
        out[f.name] = v[i:i + 1] if isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] > 1 else v
    out["camera"] = cam_i
    return type(result)(**out)


def _groups(items: Sequence[dict], batch_size: int) -> list[list[int]]:
    by_size: dict[tuple[int, int], list[int]] = {}
    for i, it in enumerate(items):
        by_size.setdefault(tuple(it["image"].shape[:2]), []).append(i)
    out = []
    for idx in by_size.values():
        out += [idx[k:k + batch_size] for k in range(0, len(idx), batch_size)]
    return out


def _fit_group(items: Sequence[dict], idx: list[int], out: list, model, shading: str, camera, transfer,
               opts: Mapping[str, Any]) -> None:
    """Fit the equal-sized items ``idx`` in one batch; ``out[i] = (result, seconds)`` for each."""
    t0 = time.perf_counter()
    h, w = items[idx[0]]["image"].shape[:2]
    cam = photo_camera(model, w, h, camera)
    img = torch.stack([items[i]["image"] for i in idx])
    lms = torch.stack([items[i]["landmarks"] for i in idx])
    vis = torch.stack([items[i]["visible"].bool() for i in idx])
    res = fit(img, model, cam, lms, vis, shading=shading, transfer=transfer, **opts)
    secs = (time.perf_counter() - t0) / len(idx)
    for k, i in enumerate(idx):
        out[i] = (split_result(res, k) if len(idx) > 1 else res, secs)


def fit_items(items: Sequence[dict], model, shading: str, *, batch_size: int = 4,
              camera: Mapping | None = None, transfer=None, fit_options: Mapping[str, Any] | None = None,
              progress=None) -> list[tuple[Any, float] | Exception]:
    """Fit every item with one shading mode, ``batch_size`` equal-sized images at a time.

    Returns:
        per item ``(FitResult, seconds)`` (the batch's wall time shared out), or the exception that
        stopped its fit.
    """
    opts = dict(fit_options or {})
    out: list[Any] = [None] * len(items)
    for idx in _groups(items, max(1, int(batch_size))):
        try:
            _fit_group(items, idx, out, model, shading, camera, transfer, opts)
        except Exception as e:  # noqa: BLE001
            if len(idx) == 1:
                log.warning("%s (%s): fit failed: %s", items[idx[0]]["name"], shading, e)
                out[idx[0]] = e
                continue
            log.warning("batch of %d failed (%s); fitting its images one by one", len(idx), e)
            for i in idx:
                try:
                    _fit_group(items, [i], out, model, shading, camera, transfer, opts)
                except Exception as e1:  # noqa: BLE001
                    log.warning("%s (%s): fit failed: %s", items[i]["name"], shading, e1)
                    out[i] = e1
        if progress is not None:
            progress.update(len(idx))
    return out


def _flat(prefix: str, m: Mapping[str, Any]) -> dict[str, Any]:
    keep = ("image_rms_fit_face", "landmark_error_px", "delit_seen_vertices")
    row = {f"{prefix}.{k}": m[k] for k in keep if k in m}
    for k in ("total", "image", "landmarks"):
        if k in m.get("final_loss", {}):
            row[f"{prefix}.loss_{k}"] = m["final_loss"][k]
    return row


def write_summary(rows: Sequence[Mapping[str, Any]], output_dir: str | Path) -> dict:
    """``summary.csv`` (one row per image, every column any row has) and ``summary.json`` (counts + rows)."""
    out = Path(output_dir)
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    with open(out / "summary.csv", "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=cols)
        wr.writeheader()
        for r in rows:
            wr.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    counts = {s: sum(r.get("status") == s for r in rows) for s in ("ok", "skipped", "failed")}
    summary = {"images": len(rows), **counts, "rows": list(rows)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    return summary


def contact_sheet(rows: Sequence[Mapping[str, Any]], output_dir: str | Path, shadings: Sequence[str],
                  path: str | Path, columns: int = 4) -> Path:
    """A grid of every image: target crop above each fit's render and de-lit albedo on the mean shape,
    read from the per-image folders; failed images show their error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(output_dir)
    n = max(1, len(rows))
    cols = min(columns, n)
    nrow = math.ceil(n / cols)
    per = 1 + 2 * len(shadings)
    fig, axes = plt.subplots(nrow * per, cols, figsize=(2.2 * cols, 2.2 * per * nrow), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for k, r in enumerate(rows):
        c, base = k % cols, (k // cols) * per
        folder = out / str(r.get("name", ""))
        if r.get("status") == "failed":
            msg = textwrap.fill(str(r.get("error", ""))[:160], 30)
            axes[base][c].text(0.5, 0.5, f"{r['name']}\nFAILED\n{msg}", ha="center", va="center", fontsize=6,
                               color="darkred", transform=axes[base][c].transAxes)
            continue
        panels = [("target.png", f"{r['name']}")]
        for s in shadings:
            e = r.get(f"{s}.landmark_error_px")
            panels += [(f"{s}/reconstruction.png", f"{SHADING_SHORT.get(s, s)} fit" +
                        (f" (lm {e:.1f} px)" if isinstance(e, float) else "")),
                       (f"{s}/albedo_delit_mean_shape.png", f"{SHADING_SHORT.get(s, s)} de-lit albedo")]
        for j, (f, label) in enumerate(panels):
            if (folder / f).is_file():
                axes[base + j][c].imshow(read_image(folder / f, linear=False)[..., :3].clamp(0, 1).numpy())
            axes[base + j][c].set_title(label, fontsize=7)
    return save_figure(fig, path)


def run_folder(
    model,
    output_dir: str | Path,
    cache_dir: str | Path,
    *,
    target: Mapping[str, Any],
    shadings: Sequence[str] = ("local", "momo_prt"),
    momo_prt: Mapping[str, Any] | None = None,
    width: int | None = 256,
    camera: Mapping[str, Any] | None = None,
    fitter: Mapping[str, Any] | None = None,
    fit_options: Mapping[str, Any] | None = None,
    batch_size: int = 4,
    skip_done: bool = True,
    layers: Mapping[str, Any] | None = None,
    albedo: Mapping[str, Any] | None = None,
    progress: bool = True,
) -> dict:
    """Fit every image of ``target["images"]`` (see the module docstring); returns the summary.

    Args:
        target: ``images`` (glob, directory or list) and the single-image keys (``landmarks`` for one
            image, ``face``, ``detector``, ``upsample``, ``crop``, ``crop_margin``, ``linear``).
        fitter: :class:`~momoprt_torch.fitting.Fitter` options; ``fit_options``: further
            :func:`~momoprt_torch.fitting.fit` arguments (``schedule``, ``loss``, ``optimizer``,
            ``init_pose``, ``seed``).
        batch_size: images fitted at once (equal sizes only).
        skip_done: skip images whose folder has a ``result.json``.

    Returns:
        ``{"images", "ok", "skipped", "failed", "rows", "seconds", "images_per_minute"}``; also written
        to ``summary.json`` / ``summary.csv`` beside ``contact_sheet.png``.
    """
    t0 = time.perf_counter()
    out = Path(output_dir)
    paths = list_images(target["images"])
    names = item_names(paths)
    out.mkdir(parents=True, exist_ok=True)
    items, rows = prepare_items(paths, names, target, width, out, skip_done)
    log.info("%d images: %d to fit, %d skipped (done before), %d failed to load / detect", len(paths),
             len(items),
             sum(r["status"] == "skipped" for r in rows), sum(r["status"] == "failed" for r in rows))
    fitter = dict(fitter or {})
    transfer = None
    if items and "momo_prt" in shadings:
        mp = dict(momo_prt or {})
        transfer, _ = ensure_transfer(model, mp.get("checkpoint"), out, cache_dir, mp.get("train"), progress)
    fit_opts = {**dict(fit_options or {}), **fitter, "progress": False}
    results: dict[str, list] = {}
    bar = tqdm(total=len(items) * len(shadings), desc="fit images", disable=not progress)
    for shading in shadings:
        bar.set_postfix_str(shading)
        results[shading] = fit_items(items, model, shading, batch_size=batch_size, camera=camera,
                                     transfer=transfer if shading == "momo_prt" else None,
                                     fit_options=fit_opts, progress=bar)
    bar.close()
    for k, it in enumerate(items):
        row: dict[str, Any] = {"name": it["name"], "path": it["path"], "status": "ok", "error": "",
                               "face": it["face"], "detected": it["detected"], "crop": it["crop"],
                               "seconds": it["prepare_s"]}
        errors = [f"{s}: {type(r).__name__}: {r}" for s in shadings
                  if isinstance(r := results[s][k], Exception)]
        if errors:
            rows.append({**row, "status": "failed", "error": "; ".join(errors)})
            continue
        folder = out / it["name"]
        write_image(folder / "target.png", it["image"])
        fits, delit = {}, {}
        for s in shadings:
            res, secs = results[s][k]
            m, info = write_fit_outputs(res, model, it["image"], folder / s, target_landmarks=it["landmarks"],
                                        title=f"{it['name']}: {s}",
                                        transfer=transfer if s == "momo_prt" else None,
                                        layers=layers, albedo=albedo, full_prt=fitter.get("full_prt"),
                                        image_regions=fitter.get("image_regions"))
            fits[s], delit[s] = res, info["delit_albedo"]
            row.update(_flat(s, m))
            row[f"{s}.seconds"] = secs
            row["seconds"] += secs
        comparison_figure(it["image"], fits, model, folder / "comparison.png", it["landmarks"], delit=delit,
                          title=f"{it['name']} ({model.name})")
        (folder / DONE).write_text(json.dumps(row, indent=1, default=float))
        rows.append(row)
    order = {n: i for i, n in enumerate(names)}
    rows.sort(key=lambda r: (order.get(str(r["name"]).split("_face")[0], len(order)), str(r["name"])))
    summary = write_summary(rows, out)
    contact_sheet(rows, out, shadings, out / "contact_sheet.png")
    fitted = sum(r["status"] == "ok" for r in rows)
    summary["seconds"] = time.perf_counter() - t0
    summary["images_per_minute"] = 60.0 * fitted / summary["seconds"] if fitted else 0.0
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    log.info("folder run: %d images, %d ok, %d skipped, %d failed (%.1f s)", summary["images"], summary["ok"],
             summary["skipped"], summary["failed"], summary["seconds"])
    return summary

