"""Gradient training of a :class:`~momoprt_torch.transfer.TransferRegression` with Adam (for comparison
with the closed-form ridge solve), plus streaming evaluation of any regression module."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable

import torch
from tqdm.auto import tqdm

from ..checks import ShapeError, check_tensor
from ..transfer import TransferRegression
from .ridge import regression_metrics

__all__ = ["evaluate_regression", "fit_adam"]

Batches = Iterable[tuple[torch.Tensor, torch.Tensor]]


def _flat_targets(targets: torch.Tensor, module: TransferRegression) -> torch.Tensor:
    m = module.num_vertices * module.dim
    if targets.dim() != 2:
        targets = targets.reshape(targets.shape[0], -1)
    if targets.shape[1] != m:
        raise ShapeError(f"targets: expected (N, {module.num_vertices}, {module.dim}) or (N, {m}), "
                         f"got {tuple(targets.shape)}")
    return targets


@torch.no_grad()
def evaluate_regression(
    module: TransferRegression, batches: Batches, batch_size: int = 256
) -> dict[str, float]:
    """Stream ``(theta (N, P), targets (N, V, D) or (N, V*D))`` batches through ``module``.

    Returns:
        ``count``, ``mse``, ``rmse``, ``relative`` (``sqrt(SSE / sum Y^2)``) and ``unexplained``
        (``SSE / sum (Y - mean Y)^2``), the same definitions as the ridge statistics.
    """
    m = module.num_vertices * module.dim
    sse = torch.zeros((), dtype=torch.float64)
    s1 = torch.zeros(m, dtype=torch.float64, device=module.device)
    s2 = torch.zeros(m, dtype=torch.float64, device=module.device)
    n = 0
    for theta, targets in batches:
        targets = _flat_targets(targets, module)
        check_tensor(theta, (targets.shape[0], module.num_params), "theta")
        for s in range(0, theta.shape[0], batch_size):
            th = theta[s:s + batch_size].to(module.device)
            y = targets[s:s + batch_size].to(device=module.device, dtype=torch.float64)
            pred = module(th).reshape(th.shape[0], -1).to(torch.float64)
            sse += ((pred - y) ** 2).sum().cpu()
            s1 += y.sum(0)
            s2 += (y * y).sum(0)
            n += th.shape[0]
    centred = (s2 - s1 * s1 / max(n, 1)).clamp_min(0.0).sum()
    return regression_metrics(sse, s2.sum(), centred, n, m)


@torch.no_grad()
def _standardise(module, theta: torch.Tensor, targets: torch.Tensor, reset: bool):
    """Standardise theta and the targets with the first batch (so that ``lr`` is a fraction of the target
    spread per step) and re-express the module's weights in those units (zeroed with ``reset``); returns
    ``(mu, sd, y_mu, y_sd)``."""
    mu = theta.mean(0)
    sd = theta.std(0) if theta.shape[0] > 1 else torch.ones_like(mu)
    sd = torch.where(sd > 1e-8 * (1 + mu.abs()), sd, torch.ones_like(sd))
    # Per-output target scale: every output has its own weights, so this changes the optimisation path
    # only, not the minimiser. Near-constant outputs get a floor.
    y_mu = targets.mean(0).view_as(module.offset)
    y_sd = (targets - y_mu.reshape(1, -1)).square().mean(0).sqrt().view_as(module.offset)
    spread = float(y_sd.square().mean().sqrt())
    y_sd = y_sd.clamp_min(1e-3 * spread if spread > 0 else 1.0)
    if reset:
        module.basis.zero_()
    else:  # T0' = (T0 + W mu - y_mu) / y_sd,  W' = W sd / y_sd
        module.offset.add_(torch.einsum("pvd,p->vd", module.weight, mu)).sub_(y_mu).div_(y_sd)
        module.weight.mul_(sd.view(-1, 1, 1)).div_(y_sd)
    return mu, sd, y_mu, y_sd


@torch.no_grad()
def _unstandardise(module, mu, sd, y_mu, y_sd) -> None:
    """Undo :func:`_standardise` on the weights: ``T = y_mu + y_sd (T0' + W' (theta - mu) / sd)``
    ``== (y_mu + y_sd (T0' - W' mu / sd)) + (y_sd W' / sd) theta``."""
    module.weight.mul_(y_sd).div_(sd.view(-1, 1, 1))
    module.offset.mul_(y_sd).add_(y_mu).sub_(torch.einsum("pvd,p->vd", module.weight, mu))


def fit_adam(
    module: TransferRegression,
    batches: Callable[[], Batches],
    validation: Callable[[], Batches] | None = None,
    epochs: int = 30,
    lr: float = 0.1,
    final_lr_ratio: float = 0.01,
    batch_size: int = 32,
    weight_decay: float = 0.0,
    reset: bool = True,
    seed: int = 0,
    eval_every: int = 0,
    progress: bool = False,
) -> dict:
    """Train ``module`` in place by mini-batch Adam on the mean squared transfer error.

    The batches are streamed again every epoch (nothing is held in memory but one batch). For
    conditioning, training runs on standardised ``theta`` (per-coefficient mean and standard deviation
    of the first batch) and standardised targets (per-output mean and spread; each output has its own
    weights, so this changes the optimisation path, not the minimiser), and the affine change is
    folded back into the basis at the end, so the module keeps its plain meaning ``T = T0 + W theta``
    (the learning rate is thus a fraction of each output's spread per step).

    Args:
        module: the regression to train (its parameters are unfrozen during training and frozen again).
        batches: a callable returning a fresh iterable of ``(theta (N, P), targets (N, V, D) or (N, V*D))``.
        validation: likewise for held-out data (evaluated at the end, and every ``eval_every`` epochs).
        epochs, lr, batch_size, weight_decay: Adam settings; the learning rate decays geometrically
            to ``lr * final_lr_ratio`` over the epochs.
        reset: start from ``W = 0``, ``T0`` = mean target of the first batch; ``False`` fine-tunes the
            current weights.
        seed: for shuffling the rows inside each batch.
        progress: show a tqdm bar over epochs.

    Returns:
        A report dict: ``method``, ``epochs`` (per-epoch ``train_mse`` and optional ``validation``),
        ``train`` and ``validation`` metrics (as :func:`evaluate_regression`), ``time_s``.
    """
    t_start = time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    dev, dt = module.device, module.dtype
    mu = sd = None
    history = []
    was_trainable = module.weight.requires_grad
    module.requires_grad_(True)
    opt = None
    gamma = final_lr_ratio ** (1.0 / max(epochs - 1, 1))
    try:
        for epoch in tqdm(range(epochs), desc="adam", disable=not progress):
            total, count = 0.0, 0
            for theta, targets in batches():
                targets = _flat_targets(targets, module)
                check_tensor(theta, (targets.shape[0], module.num_params), "theta")
                theta = theta.to(device=dev, dtype=dt)
                targets = targets.to(device=dev, dtype=dt)
                if mu is None:
                    mu, sd, y_mu, y_sd = _standardise(module, theta, targets, reset)
                    opt = torch.optim.Adam(module.parameters(), lr=lr, weight_decay=weight_decay)
                order = torch.randperm(theta.shape[0], generator=gen).to(dev)
                for s in range(0, theta.shape[0], batch_size):
                    idx = order[s:s + batch_size]
                    th = (theta[idx] - mu) / sd
                    pred = module(th).reshape(idx.numel(), -1)
                    resid = pred - (targets[idx] - y_mu.reshape(1, -1)) / y_sd.reshape(1, -1)
                    loss = resid.square().mean()
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    with torch.no_grad():  # the raw-unit mean squared error, for the report
                        total += float((resid * y_sd.reshape(1, -1)).square().mean()) * idx.numel()
                    count += idx.numel()
            if count == 0:
                raise ValueError("fit_adam: batches() yielded no samples")
            entry = {"epoch": epoch, "train_mse": total / count, "lr": opt.param_groups[0]["lr"]}
            if validation is not None and eval_every and (epoch + 1) % eval_every == 0 and epoch + 1 < epochs:
                entry["validation"] = _evaluate_standardised(module, validation(), mu, sd, y_mu, y_sd)
            history.append(entry)
            for g in opt.param_groups:
                g["lr"] *= gamma
            if not math.isfinite(entry["train_mse"]):
                raise FloatingPointError(f"fit_adam: training diverged at epoch {epoch} (lr={lr} too large?)")
    finally:
        if mu is not None:
            _unstandardise(module, mu, sd, y_mu, y_sd)
        module.requires_grad_(was_trainable)
    t_train = time.perf_counter()
    report = {
        "method": "adam",
        "settings": {"epochs": epochs, "lr": lr, "final_lr_ratio": final_lr_ratio, "batch_size": batch_size,
                     "weight_decay": weight_decay, "reset": reset, "seed": seed},
        "epochs": history,
        "train": evaluate_regression(module, batches()),
        "validation": evaluate_regression(module, validation()) if validation is not None else None,
    }
    t_end = time.perf_counter()
    report["time_s"] = {"train": t_train - t_start, "evaluate": t_end - t_train, "total": t_end - t_start}
    return report


def _evaluate_standardised(
    module: TransferRegression, batches: Batches, mu, sd, y_mu, y_sd
) -> dict[str, float]:
    """Raw-unit validation metrics mid-training (the module holds standardised weights then)."""
    sse, ss, n = 0.0, 0.0, 0
    with torch.no_grad():
        for theta, targets in batches:
            t = _flat_targets(targets, module).to(module.device, module.dtype)
            th = (theta.to(module.device, module.dtype) - mu) / sd
            pred = module(th).reshape(th.shape[0], -1) * y_sd.reshape(1, -1) + y_mu.reshape(1, -1)
            sse += float((pred - t).double().square().sum())
            ss += float(t.double().square().sum())
            n += th.shape[0]
    m = module.num_vertices * module.dim
    mse = sse / max(n * m, 1)
    return {"count": n, "mse": mse, "rmse": mse**0.5, "relative": (sse / ss) ** 0.5 if ss > 0 else 0.0}
