"""Faces as they occur: random model coefficients that look like the faces a camera meets.

:meth:`MorphableModel.sample` varies every coefficient at once, which for a blendshape expression model
(ICT-FaceKit) means all 57 blendshapes active together, a face nobody makes; the paper's Fig. 3 varies a
few driving coefficients and keeps the rest at the mean, which nobody's face is either.
:func:`faces_as_they_occur` draws

* every identity (shape) coefficient from ``N(0, sigma^2)``;
* for a blendshape expression model (``model.expression_range`` set): between ``num_active[0]`` and
  ``num_active[1]`` active blendshapes (uniform count), with weights ``sigma * U(0, max_weight)``
  clipped to the range, all others at zero. ``frequent`` names blendshapes that are active with a given
  probability of their own (by default ``jawOpen`` in 30 % of the faces: people talk and smile with
  their mouth open); the others are drawn uniformly among those compatible with the ones already
  chosen. Pairs in ``incompatible`` (default ``model.metadata["expression_incompatibilities"]``, e.g.
  ICT-FaceKit's ``eyeLookIn_L`` / ``eyeLookOut_L`` or ``eyeBlink_L`` / ``eyeWide_L``) are never active
  together, and a blendshape listed in ``requires`` (default
  ``model.metadata["expression_requirements"]``, e.g. ``mouthClose`` needs ``jawOpen``) is only drawn
  when what it needs is active, and never with a larger weight;
* for a PCA expression model: every expression coefficient from ``N(0, sigma^2)``.

``sigma`` is the face's *distance* from the mean: it scales the identity spread and the expression
weights together, so ``sigma = 1`` is a typical face and ``sigma = 2`` a face two standard deviations
out (weights up to ``min(2 * max_weight, hi)``). Face ``i`` depends only on ``(seed, i)`` (its own numpy
generator), so sets can be extended and computed in parts.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

__all__ = ["DEFAULT_FREQUENT_EXPRESSIONS", "FACES_VERSION", "faces_as_they_occur"]

#: Version of the distribution: bumped whenever a seed would give other faces, so that training sets
#: baked from them (which record it) are not reused across versions.
FACES_VERSION = 1

#: Blendshapes active more often than the others: name -> probability that a face has it.
DEFAULT_FREQUENT_EXPRESSIONS: dict[str, float] = {"jawOpen": 0.3}


def _name_pairs(pairs, names: Sequence[str], what: str) -> list[tuple[int, int]]:
    """Index pairs of ``(name_a, name_b)`` entries, skipping names the model does not have."""
    index = {n: i for i, n in enumerate(names)}
    out = []
    for pair in pairs:
        if len(pair) != 2:
            raise ValueError(f"{what}: expected pairs of expression names, got {pair!r}")
        a, b = (str(x) for x in pair)
        if a in index and b in index:
            out.append((index[a], index[b]))
    return out


def _check_arguments(n: int, sigma, num_active, max_weight: float) -> tuple[np.ndarray, int, int]:
    sig = np.asarray(torch.as_tensor(sigma, dtype=torch.float64).cpu().numpy(), dtype=np.float64)
    if sig.ndim == 0:
        sig = np.full(int(n), float(sig))
    if sig.shape != (int(n),):
        raise ValueError(f"sigma: expected a number or one value per face ({n},), got shape "
                         f"{tuple(sig.shape)}")
    if not np.all(np.isfinite(sig)) or np.any(sig < 0):
        raise ValueError("sigma: expected finite, non-negative distances")
    lo, hi = (int(x) for x in num_active)
    if lo < 0 or hi < lo:
        raise ValueError(f"num_active: expected (min, max) with 0 <= min <= max, got {tuple(num_active)}")
    if not max_weight > 0:
        raise ValueError(f"max_weight: expected a positive blendshape weight, got {max_weight}")
    return sig, lo, hi


def _active_blendshapes(rng: np.random.Generator, count: int, num: int, frequent: list[tuple[int, float]],
                        conflicts: list[set[int]], needs: dict[int, int]) -> list[int]:
    """Indices of the active blendshapes of one face (frequent ones first, by their own probability)."""
    chosen: list[int] = []
    for j, p in frequent:
        if rng.random() < p and not conflicts[j] & set(chosen) and needs.get(j, j) in chosen + [j]:
            chosen.append(j)
    while len(chosen) < count:
        taken = set(chosen)
        allowed = [j for j in range(num) if j not in taken and not conflicts[j] & taken
                   and needs.get(j, j) in taken | {j}]
        if not allowed:
            break
        chosen.append(allowed[int(rng.integers(len(allowed)))])
    return chosen


def faces_as_they_occur(
    model,
    n: int = 1,
    *,
    sigma: float | Sequence[float] | torch.Tensor = 1.0,
    seed: int = 0,
    num_active: Sequence[int] = (1, 4),
    max_weight: float = 0.6,
    frequent: Mapping[str, float] | None = None,
    incompatible: Sequence[Sequence[str]] | None = None,
    requires: Mapping[str, str] | None = None,
    indices: Sequence[int] | None = None,
) -> dict[str, torch.Tensor]:
    """Random coefficients of faces as they occur (see the module docstring for the distribution).

    Args:
        model: a :class:`~momoprt_torch.MorphableModel`.
        n: number of faces (ignored when ``indices`` is given).
        sigma: distance of each face from the mean: one value, or ``(n,)`` (one per face).
        seed: the set's seed; face ``i`` depends only on ``(seed, i)``.
        num_active: inclusive range of the number of active blendshapes per face.
        max_weight: largest blendshape weight at ``sigma = 1`` (weights are ``sigma * U(0, max_weight)``,
            clipped to ``model.expression_range``).
        frequent: ``{name: probability}`` of blendshapes drawn more often (default
            :data:`DEFAULT_FREQUENT_EXPRESSIONS`; names the model lacks are ignored; ``{}`` for none).
        incompatible: pairs of blendshape names never active together (default
            ``model.metadata.get("expression_incompatibilities", [])``).
        requires: ``{name: needed}``: ``name`` is active only together with ``needed`` and at most at its
            weight (default ``model.metadata.get("expression_requirements", {})``).
        indices: compute only these faces of the set (values do not depend on which others are computed).

    Returns:
        ``{"shape": (N, Ks), "expression": (N, Ke), "sigma": (N,)}`` in the model's dtype and device, full
        coefficient vectors.

    Raises:
        ValueError: a negative ``n`` or ``sigma``, a bad ``num_active`` range or ``max_weight``, malformed
            pairs.

    Example:
        >>> from momoprt_torch import load_model
        >>> model = load_model("ict")
        >>> faces = faces_as_they_occur(model, 3, seed=0)
        >>> faces["shape"].shape, faces["expression"].shape
        (torch.Size([3, 100]), torch.Size([3, 57]))
        >>> [int(k) for k in (faces["expression"] > 0).sum(1)]  # 1-4 active blendshapes each
        [4, 4, 2]
    """
    if indices is None and (not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0):
        raise ValueError(f"n: expected a non-negative number of faces, got {n!r}")
    rows = list(range(int(n))) if indices is None else [int(i) for i in indices]
    if any(i < 0 for i in rows):
        raise ValueError("indices: expected non-negative face indices")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
    sig, lo_active, hi_active = _check_arguments(len(rows), sigma, num_active, max_weight)
    names = list(model.expression_names)
    ks, ke = model.num_shape, model.num_expression
    blend = model.expression_range
    meta = getattr(model, "metadata", {}) or {}
    freq = DEFAULT_FREQUENT_EXPRESSIONS if frequent is None else dict(frequent)
    for name, p in freq.items():
        if not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"frequent[{name!r}]: expected a probability in [0, 1], got {p}")
    freq_idx = [(names.index(k), float(p)) for k, p in freq.items() if k in names]
    pairs = _name_pairs(meta.get("expression_incompatibilities",
                                 []) if incompatible is None else incompatible,
                        names, "incompatible")
    conflicts: list[set[int]] = [set() for _ in range(ke)]
    for a, b in pairs:
        conflicts[a].add(b)
        conflicts[b].add(a)
    req = meta.get("expression_requirements", {}) if requires is None else requires
    needs = {names.index(a): names.index(b) for a, b in dict(req).items() if a in names and b in names}
    shape = np.zeros((len(rows), ks))
    expr = np.zeros((len(rows), ke))
    for row, i in enumerate(rows):  # one face at a time (a few hundred), never per vertex
        rng = np.random.default_rng([int(seed), i])
        shape[row] = rng.standard_normal(ks) * sig[row]
        if blend is None:
            expr[row] = rng.standard_normal(ke) * sig[row]
            continue
        count = int(rng.integers(lo_active, hi_active + 1))
        active = _active_blendshapes(rng, count, ke, freq_idx, conflicts, needs)
        weights = np.clip(rng.random(len(active)) * max_weight * sig[row], blend[0], blend[1])
        expr[row, active] = weights
        for j in active:  # a blendshape that needs another one is at most as strong as it
            if j in needs:
                expr[row, j] = min(expr[row, j], expr[row, needs[j]])
    dt, dev = model.dtype, model.device
    return {"shape": torch.from_numpy(shape).to(dt).to(dev),
            "expression": torch.from_numpy(expr).to(dt).to(dev),
            "sigma": torch.from_numpy(sig).to(dt).to(dev)}
