"""Fit a :class:`~momoprt_torch.transfer.TransferRegression` from baked training shards, streaming.

The training set follows the contract of :class:`momoprt_torch.prt.dataset.TrainingSet`:
``.settings`` (dict), ``.bands``, ``.kind``, ``.model_hash`` (read from the attributes, else from
flat or nested settings keys), ``.num_samples``, ``.shard_paths``, ``.num_vertices`` and
``.load_shard(i) -> dict`` with ``shape (N, Ks)``, ``expression (N, Ke)``, ``transfer (N, V, D)``
float32, ``ao (N, V)``, ``index (N,)`` and ``vertex_index (V,)`` (optional). Only one shard is in
memory at a time.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import torch
from tqdm.auto import tqdm

from ..checks import ShapeError
from ..prt.dataset import TrainingSet
from ..transfer import (
    TRANSFER_KINDS,
    ModelMismatchError,
    TransferRegression,
    coefficient_names,
    parse_coefficients,
    theta_from_coefficients,
    transfer_dim,
)
from .adam import fit_adam
from .ridge import DEFAULT_RIDGE_GRID, fit_ridge

__all__ = ["fit_from_training_set", "open_training_set", "split_holdout", "training_batches"]


def open_training_set(training_set: Any) -> Any:
    """A path becomes ``momoprt_torch.prt.dataset.TrainingSet(path)``; objects pass through."""
    if isinstance(training_set, (str, os.PathLike)):
        return TrainingSet(training_set)
    return training_set


def _setting(settings: dict, *names: str, default: Any = None) -> Any:
    for n in names:
        if n in settings and settings[n] is not None:
            return settings[n]
    return default


def split_holdout(
    num_shards: int, holdout_fraction: float = 0.2, holdout_shards: Sequence[int] | None = None
) -> tuple[list[int], list[int], int]:
    """Decide the train/validation split.

    Returns:
        ``(train_shards, validation_shards, row_modulus)``. With at least two shards (or explicit
        ``holdout_shards``) whole shards are held out: the last ``round(fraction * S)`` (at least one,
        never all). With a single shard the rows with ``index % row_modulus == row_modulus - 1`` are held
        out (``row_modulus = round(1 / fraction)``); ``row_modulus = 0`` means no row split.
    """
    shards = list(range(num_shards))
    if holdout_shards is not None:
        val = sorted({int(i) % num_shards for i in holdout_shards})
        train = [i for i in shards if i not in val]
        if not train:
            raise ValueError("holdout_shards: expected at least one shard left for training")
        return train, val, 0
    if not 0.0 <= holdout_fraction < 1.0:
        raise ValueError(f"holdout_fraction: expected a value in [0, 1), got {holdout_fraction}")
    if holdout_fraction == 0.0:
        return shards, [], 0
    if num_shards >= 2:
        n_val = min(num_shards - 1, max(1, round(holdout_fraction * num_shards)))
        return shards[: num_shards - n_val], shards[num_shards - n_val:], 0
    return shards, [], max(2, round(1.0 / holdout_fraction))


def _baked_layout(ts, settings: Mapping[str, Any], kind: str | None, model) -> tuple[int, str, str | None]:
    """``(bands, kind, model_hash)`` of a training set, checked against the regression's ``kind`` and the
    ``model`` (a model or its hash; ``None``: unchecked)."""
    bake = settings.get("bake", {}) if isinstance(settings.get("bake"), dict) else {}
    bands = getattr(ts, "bands", None) or _setting(settings, "bands") or bake.get("bands")
    if bands is None:
        raise ValueError("training set: its settings do not say how many SH bands were baked")
    set_kind = getattr(ts, "kind", None) or _setting(settings, "kind") or bake.get("kind") or "vector"
    if kind is not None and kind != set_kind:
        raise ValueError(f"kind: the regression asks for {kind!r} transfer but the training set holds "
                         f"{set_kind!r} transfer; bake with kind={kind} or change regression.kind")
    if set_kind not in TRANSFER_KINDS:
        raise ValueError(f"training set kind: expected one of {TRANSFER_KINDS}, got {set_kind!r}")
    model_info = settings.get("model", {}) if isinstance(settings.get("model"), dict) else {}
    model_hash = getattr(ts, "model_hash", None) or _setting(settings, "model_hash") or model_info.get("hash")
    if model is not None and model_hash is not None:
        other = model if isinstance(model, str) else model.model_hash()
        if other != model_hash:
            raise ModelMismatchError(f"training set was baked for model hash {model_hash}, but the given "
                                     f"model has hash {other}; bake a training set for this model")
    return int(bands), set_kind, model_hash


def _baked_vertex_index(first: Mapping[str, Any], settings: Mapping[str, Any],
                        nv: int) -> torch.Tensor | None:
    """Which model vertices the rows are (the bake may cover a subset): the shards hold it."""
    vertex_index = first.get("vertex_index")
    if vertex_index is None:
        vertex_index = _setting(settings, "vertex_index")
    if vertex_index is None:
        return None
    vertex_index = torch.as_tensor(vertex_index, dtype=torch.int64)
    if vertex_index.numel() != nv:
        raise ShapeError(f"training set vertex_index: expected {nv} entries, got {vertex_index.numel()}")
    return vertex_index


class _HoldoutStream:
    """``(theta, targets)`` batches of a training set's shards, one shard at a time, split into training
    and validation rows by shard (the ids passed) or by sample index (``modulus``: every modulus-th
    sample is held out)."""

    def __init__(self, ts, first: Mapping[str, Any], coeffs, modulus: int, progress: bool):
        self.ts, self.first, self.coeffs, self.modulus, self.progress = ts, first, coeffs, modulus, progress

    def rows(self, shard: Mapping[str, Any], which: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        theta = theta_from_coefficients(shard["shape"], shard["expression"], self.coeffs)
        targets = shard["transfer"].reshape(shard["transfer"].shape[0], -1)
        if self.modulus:
            index = shard.get("index")
            index = torch.arange(theta.shape[0]) if index is None else torch.as_tensor(index).long()
            held = (index % self.modulus) == (self.modulus - 1)
            keep = held if which == "validation" else ~held
            if not bool(keep.any()):
                return None
            theta, targets = theta[keep], targets[keep]
        return theta, targets

    def __call__(self, ids: list[int], which: str, desc: str) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        for i in tqdm(ids, desc=desc, disable=not self.progress, leave=False):
            shard = self.first if i == 0 else self.ts.load_shard(i)
            batch = self.rows(shard, which)
            if batch is not None:
                yield batch


def fit_from_training_set(
    training_set: Any,
    params: Any = None,
    method: str = "ridge",
    kind: str | None = None,
    ridge: float | None = None,
    ridge_grid: Sequence[float] = DEFAULT_RIDGE_GRID,
    holdout_fraction: float = 0.2,
    holdout_shards: Sequence[int] | None = None,
    refit: bool = True,
    adam: dict | None = None,
    model: Any = None,
    dtype: torch.dtype | str = torch.float32,
    device: torch.device | str = "cpu",
    progress: bool = True,
) -> tuple[TransferRegression, dict]:
    """Train MoMo-PRT from a baked training set, one shard in memory at a time.

    Args:
        training_set: a ``TrainingSet`` (or its folder path).
        params: driving coefficients (:func:`~momoprt_torch.transfer.parse_coefficients`; ``None`` is
            the paper's first 3 shape + 3 expression components; ``{"shape": "all", ...}`` works).
        method: ``"ridge"`` (closed form, streamed once) or ``"adam"`` (mini-batch gradient descent,
            streamed every epoch).
        kind: expected transfer kind (``"vector"``/``"matrix"``); checked against the bake settings.
        ridge: a fixed ridge weight (skips the grid search); otherwise ``ridge_grid`` is searched on
            the held-out data (needs a holdout).
        holdout_fraction, holdout_shards: the validation split, see :func:`split_holdout`.
        refit: refit the ridge on all data after choosing the weight.
        adam: keyword arguments of :func:`~momoprt_torch.regression.fit_adam` (epochs, lr, ...).
        model: a :class:`MorphableModel` (or hash) the bake must belong to.
        dtype, device: of the returned module.
        progress: tqdm bars over shards.

    Returns:
        ``(module, report)``; the module carries ``model_hash``, ``vertex_index`` and the training
        settings in ``metadata`` (so :meth:`TransferRegression.save` records them).
    """
    t_start = time.perf_counter()
    if method not in ("ridge", "adam"):
        raise ValueError(f"method: expected 'ridge' or 'adam', got {method!r}")
    if isinstance(dtype, str):
        dtype = getattr(torch, dtype.replace("torch.", ""))
    ts = open_training_set(training_set)
    settings = dict(getattr(ts, "settings", {}) or {})
    num_shards = len(ts.shard_paths)
    if num_shards == 0:
        raise ValueError("training set has no shards")
    bands, kind, model_hash = _baked_layout(ts, settings, kind, model)
    d = transfer_dim(bands, kind)
    first = ts.load_shard(0)
    nv = int(getattr(ts, "num_vertices", first["transfer"].shape[1]))
    if tuple(first["transfer"].shape[1:]) != (nv, d):
        raise ShapeError(f"training set transfer: expected shape (N, {nv}, {d}) for {bands} bands {kind}, "
                         f"got {tuple(first['transfer'].shape)}")
    coeffs = parse_coefficients(params, first["shape"].shape[1], first["expression"].shape[1])
    vertex_index = _baked_vertex_index(first, settings, nv)
    train_ids, val_ids, modulus = split_holdout(num_shards, holdout_fraction, holdout_shards)
    stream = _HoldoutStream(ts, first, coeffs, modulus, progress)

    has_val = bool(val_ids) or bool(modulus)
    val_ids_eff = val_ids if val_ids else (train_ids if modulus else [])

    if method == "ridge":
        grid = [float(ridge)] if ridge is not None else [float(r) for r in ridge_grid]
        if len(grid) > 1 and not has_val:
            raise ValueError("fit_from_training_set: a ridge grid needs a holdout (holdout_fraction > 0 or "
                             "holdout_shards), or pass ridge=<weight>")
        fit = fit_ridge(
            stream(train_ids, "train", "ridge: accumulate"), len(coeffs), grid,
            validation=stream(val_ids_eff, "validation", "ridge: validation") if has_val else None,
            refit=refit,
        )
        module = fit.to_module(bands, kind, coeffs, dtype=dtype, vertex_index=vertex_index,
                               model_hash=model_hash, device=device)
        report = dict(fit.report)
        del fit
    elif method == "adam":
        module = TransferRegression(nv, bands, kind, coeffs, vertex_index=vertex_index, model_hash=model_hash,
                                    dtype=dtype, device=device)
        report = fit_adam(
            module,
            lambda: stream(train_ids, "train", "adam: epoch"),
            (lambda: stream(val_ids_eff, "validation", "adam: validation")) if has_val else None,
            progress=progress, **(adam or {}),
        )
        report["num_train"] = report["train"]["count"]
        report["num_validation"] = report["validation"]["count"] if report["validation"] else 0
    else:
        raise ValueError(f"method: expected 'ridge' or 'adam', got {method!r}")

    report.update({
        "coefficients": coefficient_names(coeffs),
        "num_params": len(coeffs),
        "bands": bands,
        "kind": kind,
        "num_vertices": nv,
        "num_samples": int(getattr(ts, "num_samples",
                                   report.get("num_train", 0) + report.get("num_validation", 0))),
        "num_shards": num_shards,
        "holdout": {"train_shards": train_ids, "validation_shards": val_ids, "row_modulus": modulus},
        "model_hash": model_hash,
    })
    report.setdefault("time_s", {})["fit_total"] = time.perf_counter() - t_start
    module.metadata["training"] = _training_metadata(method, coeffs, report, settings, ts)
    return module, report


def _training_metadata(method: str, coeffs, report: dict, settings: dict, ts) -> dict:
    """What a checkpoint records of its training (``metadata["training"]``)."""
    return {
        "method": method,
        "coefficients": coefficient_names(coeffs),
        "ridge": report.get("ridge"),
        "adam": report.get("settings"),
        "holdout": report["holdout"],
        "num_train": report.get("num_train"),
        "num_validation": report.get("num_validation"),
        "validation": report.get("validation"),
        "theta_mean": report.get("theta_mean"),
        "theta_std": report.get("theta_std"),
        "bake_settings": json.loads(json.dumps(settings, default=str)),
        "training_set": str(getattr(ts, "path", getattr(ts, "root", ""))),
    }


def training_batches(training_set, coefficients: Sequence[tuple[str, int]], samples: range | None = None,
                     ) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """Stream ``(theta (N, P), targets (N, V*D))`` from a training set, one shard at a time, keeping only
    the samples whose index lies in ``samples``: the batches :func:`~momoprt_torch.regression.fit_ridge`
    takes, for fits on a prefix or a chosen slice of a set (training-size and driving-coefficient studies).

    Args:
        training_set: a :class:`~momoprt_torch.prt.TrainingSet` (or anything with ``iter_shards()``).
        coefficients: the driving coefficients, ``[("shape", 0), ...]``.
        samples: sample indices to keep (``None``: all).
    """
    for shard in training_set.iter_shards():
        keep = torch.ones_like(shard["index"], dtype=torch.bool)
        if samples is not None:
            keep = (shard["index"] >= samples.start) & (shard["index"] < samples.stop)
        if not bool(keep.any()):
            continue
        theta = theta_from_coefficients(shard["shape"][keep], shard["expression"][keep], coefficients)
        yield theta.double(), shard["transfer"][keep].reshape(int(keep.sum()), -1)
