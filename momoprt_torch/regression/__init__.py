"""Training MoMo-PRT: streaming closed-form ridge least squares, Adam, and fitting from baked shards.

The module itself is :class:`momoprt_torch.transfer.TransferRegression`.
"""

from .adam import evaluate_regression, fit_adam
from .ridge import DEFAULT_RIDGE_GRID, NormalEquations, RankDeficiencyWarning, RidgeFit, fit_ridge, ridge_path
from .training_set import fit_from_training_set, open_training_set, split_holdout, training_batches

__all__ = [
    "DEFAULT_RIDGE_GRID",
    "NormalEquations",
    "RankDeficiencyWarning",
    "RidgeFit",
    "evaluate_regression",
    "fit_adam",
    "fit_from_training_set",
    "fit_ridge",
    "open_training_set",
    "ridge_path",
    "split_holdout",
    "training_batches",
]
