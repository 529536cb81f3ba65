"""Closed-form ridge least squares that streams over batches (MoMo-PRT training, Eq. 5-6 of the paper).

Every vertex and every transfer coefficient shares the same design matrix ``X = [theta, 1]`` (one
row per training shape), so the whole regression is ONE ``(P+1) x (P+1)`` system with ``M = V*D``
right-hand sides. We stream the batches once and accumulate, in float64,

    G = Z^T Z  ((P+1) x (P+1)),   C = Z^T Yc  ((P+1) x M),   yy = sum Yc^2  (M,)

with ``Z = [theta - x_shift, 1]`` and ``Yc = Y - y_shift`` (shifts taken from the first batch, which
keeps the float64 sums free of cancellation). From those sufficient statistics alone we can

* solve for any ridge weight (theta centred and standardised, the bias never penalised), and
* evaluate the squared error of any linear predictor on another set of statistics
  (``SSE = sum yy - 2 tr(B^T C) + tr(B^T G B)``), so choosing the ridge on held-out data needs no
  second pass over the data. (Being a difference of large sums, it resolves relative errors down to
  about ``sqrt(float64 eps) ~ 1e-8``, far below any transfer error of interest.)

The solve uses one symmetric eigendecomposition of the standardised Gram matrix for the whole ridge
grid (``w = Q (L + lambda)^-1 Q^T r``); directions with zero eigenvalue (fewer samples than
parameters, duplicated or collinear samples, constant coefficients) get zero weight, which is the
minimum-norm (pseudo-inverse) solution at ``lambda = 0`` and the ridge solution otherwise, and a
warning says so.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import torch

from ..checks import ShapeError, check_tensor
from ..transfer import TransferRegression, transfer_dim

__all__ = [
    "DEFAULT_RIDGE_GRID",
    "NormalEquations",
    "RankDeficiencyWarning",
    "RidgeFit",
    "fit_ridge",
    "regression_metrics",
    "ridge_path",
]

#: Ridge weights relative to unit-variance (standardised) coefficients: ``(R + lambda I) w = r``
#: with ``R`` the correlation matrix of theta, so ``lambda`` is dimensionless.
DEFAULT_RIDGE_GRID: tuple[float, ...] = (0.0, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)

# Columns of Y converted to float64 at a time (bounds the temporary to ~128 MB per 1e6 rows... per chunk).
_CHUNK_ELEMENTS = 1 << 24
# Relative eigenvalue threshold below which a direction of the design counts as unidentified.
_RANK_TOL = 1e-10


class RankDeficiencyWarning(UserWarning):
    """The training design does not determine all weights (ridge / minimum norm was used)."""


@dataclass
class NormalEquations:
    """Float64 sufficient statistics of a least-squares problem ``Y ~ [theta, 1] B``.

    Attributes:
        gram: ``(P+1, P+1)`` ``Z^T Z``, ``Z = [theta - x_shift, 1]`` (``gram[-1, -1]`` is the count).
        cross: ``(P+1, M)`` ``Z^T (Y - y_shift)``.
        yy: ``(M,)`` ``sum (Y - y_shift)^2`` per output.
        x_shift: ``(P,)``; y_shift: ``(M,)``. Statistics can only be added when the shifts agree.

    Example:
        >>> ne = NormalEquations.empty(2, 5)
        >>> ne.update(torch.randn(10, 2), torch.randn(10, 5))
        >>> ne.count
        10
    """

    gram: torch.Tensor
    cross: torch.Tensor
    yy: torch.Tensor
    x_shift: torch.Tensor | None = None
    y_shift: torch.Tensor | None = None
    chunk_elements: int = field(default=_CHUNK_ELEMENTS, repr=False)

    @classmethod
    def empty(
        cls,
        num_params: int,
        num_outputs: int,
        x_shift: torch.Tensor | None = None,
        y_shift: torch.Tensor | None = None,
        device: torch.device | str | None = None,
    ) -> NormalEquations:
        """Zero statistics; shifts are taken from the first batch unless given."""
        f64 = {"dtype": torch.float64, "device": device}
        return cls(
            torch.zeros(num_params + 1, num_params + 1, **f64),
            torch.zeros(num_params + 1, num_outputs, **f64),
            torch.zeros(num_outputs, **f64),
            None if x_shift is None else x_shift.to(**f64),
            None if y_shift is None else y_shift.to(**f64),
        )

    @property
    def num_params(self) -> int:
        return self.gram.shape[0] - 1

    @property
    def num_outputs(self) -> int:
        return self.cross.shape[1]

    @property
    def count(self) -> int:
        return round(float(self.gram[-1, -1]))

    def update(self, theta: torch.Tensor, targets: torch.Tensor) -> None:
        """Accumulate one batch: ``theta (N, P)``, ``targets (N, M)`` (any float dtype)."""
        sizes = check_tensor(theta, ("N", self.num_params), "theta")
        check_tensor(targets, ("N", self.num_outputs), "targets", sizes)
        if theta.shape[0] == 0:
            return
        dev = self.gram.device
        x = theta.to(device=dev, dtype=torch.float64)
        if self.x_shift is None:
            self.x_shift = x.mean(0)
        if self.y_shift is None:
            self.y_shift = targets.to(device=dev, dtype=torch.float64).mean(0)
        z = torch.cat([x - self.x_shift, torch.ones_like(x[:, :1])], dim=1)  # (N, P+1)
        self.gram += z.T @ z
        n, m = targets.shape
        step = max(1, self.chunk_elements // max(n, 1))
        for s in range(0, m, step):
            e = min(m, s + step)
            yc = targets[:, s:e].to(device=dev, dtype=torch.float64) - self.y_shift[s:e]
            self.cross[:, s:e] += z.T @ yc
            self.yy[s:e] += (yc * yc).sum(0)

    def _check_compatible(self, other: NormalEquations) -> None:
        if other.gram.shape != self.gram.shape or other.cross.shape != self.cross.shape:
            raise ShapeError(f"NormalEquations: expected matching sizes, got {tuple(self.cross.shape)} and "
                             f"{tuple(other.cross.shape)}")
        for a, b, what in ((self.x_shift, other.x_shift, "x_shift"),
                           (self.y_shift, other.y_shift, "y_shift")):
            if a is not None and b is not None and not torch.equal(a, b):
                raise ValueError(f"NormalEquations: cannot add statistics with different {what}; create "
                                 "them with the same shifts")

    def __add__(self, other: NormalEquations) -> NormalEquations:
        self._check_compatible(other)
        if other.count == 0:
            return NormalEquations(self.gram.clone(), self.cross.clone(), self.yy.clone(), self.x_shift,
                                   self.y_shift)
        if self.count == 0:
            return NormalEquations(other.gram.clone(), other.cross.clone(), other.yy.clone(),
                                   other.x_shift, other.y_shift)
        return NormalEquations(self.gram + other.gram, self.cross + other.cross, self.yy + other.yy,
                               self.x_shift, self.y_shift)

    def add_(self, other: NormalEquations) -> NormalEquations:
        """In-place ``self += other`` (avoids a second ``(P+1) x M`` allocation)."""
        self._check_compatible(other)
        if other.count == 0:
            return self
        if self.count == 0:
            self.x_shift, self.y_shift = other.x_shift, other.y_shift
        self.gram += other.gram
        self.cross += other.cross
        self.yy += other.yy
        return self

    def select(self, indices: Sequence[int]) -> NormalEquations:
        """The statistics of the same data with only the parameters ``indices`` (in that order): what
        :meth:`update` would have accumulated from ``theta[:, indices]``, so every subset of the
        coefficients can be solved after one pass over the data.

        Example:
            >>> theta, y = torch.randn(20, 3), torch.randn(20, 2)
            >>> full, part = NormalEquations.empty(3, 2), NormalEquations.empty(2, 2)
            >>> full.update(theta, y); part.update(theta[:, [2, 0]], y)
            >>> bool(torch.allclose(full.select([2, 0]).gram, part.gram))
            True
        """
        idx = [int(i) for i in indices]
        p = self.num_params
        if any(i < 0 or i >= p for i in idx) or len(set(idx)) != len(idx):
            raise ValueError(f"select: expected distinct parameter indices in [0, {p}), got {idx}")
        rows = torch.tensor(idx + [p], dtype=torch.long, device=self.gram.device)
        return NormalEquations(self.gram[rows][:, rows].clone(), self.cross[rows].clone(), self.yy.clone(),
                               None if self.x_shift is None else self.x_shift[rows[:-1]].clone(),
                               self.y_shift, self.chunk_elements)

    # ------------------------------------------------------------------ errors from statistics
    def _augmented(self, weight: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """``B`` ``(P+1, M)`` so that the prediction in shifted coordinates is ``Z B``."""
        w = weight.to(self.cross)
        b = offset.to(self.cross) + self.x_shift @ w - self.y_shift
        return torch.cat([w, b.unsqueeze(0)], dim=0)

    def sse(self, weight: torch.Tensor, offset: torch.Tensor, per_output: bool = False) -> torch.Tensor:
        """Sum of squared errors of ``Y ~ theta @ weight + offset`` on these statistics.

        Args:
            weight: ``(P, M)`` in raw theta units; offset: ``(M,)``.
            per_output: return ``(M,)`` instead of the total.
        """
        if self.count == 0:
            return torch.zeros((self.num_outputs,) if per_output else (), dtype=torch.float64)
        bmat = self._augmented(weight, offset)
        val = self.yy - 2.0 * (bmat * self.cross).sum(0) + ((self.gram @ bmat) * bmat).sum(0)
        val = val.clamp_min(0.0)  # round-off can make a perfect fit slightly negative
        return val if per_output else val.sum()

    def total_sum_squares(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(sum Y^2, sum (Y - mean Y)^2)`` over all outputs, recovered from the shifted statistics."""
        n = float(self.gram[-1, -1])
        if n == 0:
            z = torch.zeros((), dtype=torch.float64)
            return z, z
        s = self.cross[-1]  # sum of (Y - y_shift)
        raw = self.yy + 2.0 * self.y_shift * s + n * self.y_shift**2
        centred = self.yy - s * s / n
        return raw.sum(), centred.clamp_min(0.0).sum()

    def metrics(self, weight: torch.Tensor, offset: torch.Tensor) -> dict[str, float]:
        """Error summary: ``mse``, ``rmse``, ``relative`` (``sqrt(SSE / sum Y^2)``) and
        ``unexplained`` (``SSE / sum (Y - mean)^2``, 1 - R^2), plus ``count``."""
        return regression_metrics(self.sse(weight, offset), *self.total_sum_squares(), self.count,
                                  self.num_outputs)


def regression_metrics(sse: torch.Tensor, ss_raw: torch.Tensor, ss_centred: torch.Tensor, n: int,
                       m: int) -> dict[str, float]:
    """Error summary of ``n`` rows of ``m`` outputs from the sum of squared errors ``sse`` and the raw and
    mean-centred sums of squares of the targets (see :meth:`NormalEquations.metrics`)."""
    sse_f = float(sse)
    mse = sse_f / max(n * m, 1)
    return {
        "count": int(n),
        "mse": mse,
        "rmse": mse**0.5,
        "relative": (sse_f / float(ss_raw)) ** 0.5 if float(ss_raw) > 0 else 0.0,
        "unexplained": sse_f / float(ss_centred) if float(ss_centred) > 0 else 0.0,
    }


# ---------------------------------------------------------------------------------------------- solving
@dataclass
class _Standardised:
    mean: torch.Tensor  # (P,) mean of theta - x_shift
    scale: torch.Tensor  # (P,) standard deviation (1 where constant)
    evals: torch.Tensor  # (P,) eigenvalues of the correlation matrix
    evecs: torch.Tensor  # (P, P)
    qr: torch.Tensor  # (P, M) Q^T r
    y_mean: torch.Tensor  # (M,) mean of Y - y_shift
    rank: int
    constant: list[int]


def _standardise(stats: NormalEquations) -> _Standardised:
    n = float(stats.gram[-1, -1])
    if n <= 0:
        raise ValueError("ridge: no training samples were accumulated")
    p = stats.num_params
    g = stats.gram
    mx = g[:p, -1] / n
    my = stats.cross[-1] / n
    sxx = g[:p, :p] / n - torch.outer(mx, mx)  # covariance
    sxx = 0.5 * (sxx + sxx.T)
    var = sxx.diagonal().clamp_min(0.0)
    # A coefficient whose variance vanishes relative to its magnitude carries no information.
    mag = (var + (mx + stats.x_shift) ** 2).clamp_min(1e-300)
    constant = var <= 1e-12 * mag
    scale = torch.where(constant, torch.ones_like(var), var.sqrt())
    corr = sxx / torch.outer(scale, scale)
    corr[constant, :] = 0.0
    corr[:, constant] = 0.0
    r = (stats.cross[:p] / n - torch.outer(mx, my)) / scale[:, None]
    r[constant] = 0.0
    evals, evecs = torch.linalg.eigh(corr)
    top = float(evals.max()) if p else 0.0
    tol = _RANK_TOL * max(top, 1.0) * max(p, 1)
    evals = torch.where(evals > tol, evals, torch.zeros_like(evals))
    rank = int((evals > 0).sum())
    return _Standardised(mx, scale, evals, evecs, evecs.T @ r, my, rank,
                         torch.nonzero(constant).flatten().tolist())


def _solution(st: _Standardised, stats: NormalEquations, ridge: float) -> tuple[torch.Tensor, torch.Tensor]:
    denom = st.evals + ridge
    inv = torch.where(st.evals > 0, 1.0 / torch.where(denom > 0, denom, torch.ones_like(denom)),
                      torch.zeros_like(denom))
    w_std = st.evecs @ (inv[:, None] * st.qr)  # (P, M) per unit standardised theta
    weight = w_std / st.scale[:, None]
    # y = y_shift + my + W^T (x - x_shift - mx)
    offset = stats.y_shift + st.y_mean - (stats.x_shift + st.mean) @ weight
    return weight, offset


def _design_messages(st: _Standardised, n: int, p: int) -> list[str]:
    msgs = []
    if n < p + 1:
        msgs.append(f"only {n} training samples for {p} coefficients + bias: the least-squares problem is "
                    "underdetermined; using the minimum-norm / ridge solution")
    if st.constant:
        msgs.append(f"driving coefficients {st.constant} are constant over the training set; their weights "
                    "are set to zero")
    if st.rank < p - len(st.constant) and n >= p + 1:
        msgs.append(f"design matrix has rank {st.rank} < {p} (duplicated or collinear samples); "
                    "weights along "
                    "the unidentified directions are zero (minimum norm) or shrunk by the ridge")
    return [f"ridge: {m}" for m in msgs]


def _path(st: _Standardised, stats: NormalEquations, ridges: Sequence[float]):
    for lam in ridges:
        if lam < 0:
            raise ValueError(f"ridge: expected non-negative weights, got {lam}")
        yield (float(lam), *_solution(st, stats, float(lam)))


def ridge_path(
    stats: NormalEquations, ridges: Sequence[float]
) -> Iterator[tuple[float, torch.Tensor, torch.Tensor]]:
    """Solutions for several ridge weights from one eigendecomposition.

    Warns (:class:`RankDeficiencyWarning`) when the design does not determine all weights.

    Yields:
        ``(ridge, weight (P, M) float64, offset (M,) float64)`` with ``Y ~ theta @ weight + offset``
        in raw theta units.
    """
    st = _standardise(stats)
    for msg in _design_messages(st, stats.count, stats.num_params):
        warnings.warn(msg, RankDeficiencyWarning, stacklevel=2)
    yield from _path(st, stats, ridges)


@dataclass
class RidgeFit:
    """Result of :func:`fit_ridge`.

    Attributes:
        weight: ``(P, M)`` float64, raw theta units (``Y ~ theta @ weight + offset``).
        offset: ``(M,)`` float64.
        ridge: the chosen ridge weight.
        report: JSON-serialisable dict: ``ridge``, ``curve`` (validation error per ridge of the fit
            on the training part), ``train`` (final fit on all data, in-sample), ``validation``
            (the training-part fit at the chosen ridge on the held-out data), ``rank``, ``warnings``,
            ``theta_mean`` / ``theta_std`` (the training distribution of the coefficients),
            ``time_s`` (``accumulate``, ``solve``, ``total``).
        train_stats: the statistics the returned weights were solved from (training + validation
            data after a refit), for reuse.
        validation_stats: the held-out statistics (or ``None``).
    """

    weight: torch.Tensor
    offset: torch.Tensor
    ridge: float
    report: dict
    train_stats: NormalEquations | None = field(default=None, repr=False)
    validation_stats: NormalEquations | None = field(default=None, repr=False)

    def to_module(
        self, bands: int, kind: str = "vector", coefficients=None, dtype: torch.dtype = torch.float32,
        **kwargs
    ):
        """A :class:`~momoprt_torch.transfer.TransferRegression` holding this solution (``M = V * D``
        outputs in vertex-major order); ``kwargs`` go to its constructor (``vertex_index``,
        ``model_hash``, ``metadata``, ``device``)."""
        d = transfer_dim(bands, kind)
        p, m = self.weight.shape
        if m % d:
            raise ShapeError(f"RidgeFit: {m} outputs are not a multiple of D={d} ({bands} bands, {kind})")
        basis = torch.cat([self.weight.to(dtype), self.offset.to(dtype).unsqueeze(0)]).view(p + 1, m // d, d)
        return TransferRegression(m // d, bands, kind,
                                  coefficients if coefficients is not None else {"shape": p},
                                  basis=basis, dtype=dtype, **kwargs)


def _accumulate(batches: Iterable, stats: NormalEquations | None, num_params: int | None,
                ref: NormalEquations | None = None) -> NormalEquations | None:
    for batch in batches:
        theta, targets = batch[0], batch[1]
        if theta.dim() != 2 or targets.dim() != 2:
            raise ShapeError(f"batches: expected (theta (N, P), targets (N, M)), got shapes "
                             f"{tuple(theta.shape)} and {tuple(targets.shape)}")
        if stats is None:
            p = theta.shape[1] if num_params is None else num_params
            stats = NormalEquations.empty(
                p, targets.shape[1],
                x_shift=None if ref is None else ref.x_shift, y_shift=None if ref is None else ref.y_shift,
            )
        stats.update(theta, targets)
    return stats


def fit_ridge(
    batches: Iterable[tuple[torch.Tensor, torch.Tensor]],
    num_params: int | None = None,
    ridge: float | Sequence[float] = 1e-4,
    validation: Iterable[tuple[torch.Tensor, torch.Tensor]] | None = None,
    refit: bool = True,
) -> RidgeFit:
    """Streaming closed-form ridge regression ``targets ~ theta @ weight + offset``.

    Args:
        batches: iterable of ``(theta (N, P), targets (N, M))`` training batches, visited once.
        num_params: ``P`` (checked against the batches; inferred when ``None``).
        ridge: one ridge weight (on standardised theta, see :data:`DEFAULT_RIDGE_GRID`) or a grid.
            A grid needs ``validation``: the ridge with the lowest held-out error is chosen.
        validation: held-out batches, visited once (before or after ``batches``, it does not matter).
        refit: after choosing the ridge, refit on training + validation data (the returned weights);
            otherwise return the training-part fit.

    Returns:
        :class:`RidgeFit`.

    Example:
        >>> theta = torch.randn(50, 3)
        >>> y = theta @ torch.randn(3, 4) + 1.0
        >>> fit = fit_ridge([(theta[:25], y[:25]), (theta[25:], y[25:])], ridge=0.0)
        >>> bool(torch.allclose(fit.offset, torch.ones(4, dtype=torch.float64)))
        True
    """
    t0 = time.perf_counter()
    grid = [float(ridge)] if isinstance(ridge, (int, float)) else [float(r) for r in ridge]
    if not grid:
        raise ValueError("ridge: expected a weight or a non-empty grid")
    train = _accumulate(batches, None, num_params)
    if train is None or train.count == 0:
        raise ValueError("fit_ridge: no training samples in batches")
    if num_params is not None and train.num_params != num_params:
        raise ShapeError(f"fit_ridge: expected theta with {num_params} columns, got {train.num_params}")
    val = None
    if validation is not None:
        val = _accumulate(validation, None, train.num_params, ref=train)
        if val is not None and val.num_outputs != train.num_outputs:
            raise ShapeError(f"validation: expected targets with {train.num_outputs} columns, got "
                             f"{val.num_outputs}")
    has_val = val is not None and val.count > 0
    if len(grid) > 1 and not has_val:
        raise ValueError("fit_ridge: a ridge grid needs held-out validation batches to choose from")
    t1 = time.perf_counter()

    st = _standardise(train)
    messages = _design_messages(st, train.count, train.num_params)
    curve = []
    best = None
    for lam, w, b in _path(st, train, grid):
        entry = {"ridge": lam, "train": train.metrics(w, b)}
        if has_val:
            entry["validation"] = val.metrics(w, b)
        curve.append(entry)
        score = entry["validation" if has_val else "train"]["mse"]
        if best is None or score < best[0]:
            best = (score, lam, w, b)
    _, lam, w, b = best
    del best
    validation_metrics = val.metrics(w, b) if has_val else None
    rank = st.rank
    if refit and has_val:
        del w, b, st
        train.add_(val)  # in place: the statistics of all data, without a third (P+1) x M array
        st = _standardise(train)
        rank = st.rank
        # Keep the training-part messages (they explain the validation curve) plus any new ones.
        messages += [m for m in _design_messages(st, train.count, train.num_params) if m not in messages]
        (_, w, b), = list(_path(st, train, [lam]))
    for msg in messages:
        warnings.warn(msg, RankDeficiencyWarning, stacklevel=2)
    theta_mean = (train.x_shift + st.mean).tolist()  # of the data the returned weights were fit on
    theta_std = torch.where(torch.tensor([i in st.constant for i in range(train.num_params)]),
                            torch.zeros_like(st.scale), st.scale).tolist()
    t2 = time.perf_counter()
    report = {
        "method": "ridge",
        "ridge": lam,
        "ridge_grid": grid,
        "curve": curve,
        "train": train.metrics(w, b),
        "validation": validation_metrics,
        "num_train": train.count - (val.count if refit and has_val else 0),
        "num_validation": val.count if has_val else 0,
        "refit_on_all": bool(refit and has_val),
        "rank": rank,
        "num_params": train.num_params,
        "theta_mean": theta_mean,
        "theta_std": theta_std,
        "warnings": messages,
        "time_s": {"accumulate": t1 - t0, "solve": t2 - t1, "total": t2 - t0},
    }
    return RidgeFit(w, b, lam, report, train, val)
