# MoMo-PRT training by closed-form ridge least squares, streamed once over the baked shards
# (float64 normal equations, one solve for all vertices; the ridge weight is chosen on held-out shards).
# Use: fit = hydra.utils.instantiate(cfg.regression); module, report = fit(training_set, model=model)
_target_: momoprt_torch.regression.fit_from_training_set
_partial_: true
_convert_: all
method: ridge
# Driving coefficients ("shape:i" / "expression:i"); the paper: the first 3 shape and 3 expression ones.
# Also accepted: "all", "shape:all,expression:0-9", a list ["shape:0", ...], {shape: 3, expression: all}.
params: "shape:0-2,expression:0-2"
# Transfer kind the regression expects (vector: K per vertex, matrix: K x K as in the paper); checked
# against the training set's bake settings. null = take whatever the training set holds.
kind: null
# Fixed ridge weight (skips the search), or null to search ridge_grid on the held-out data.
# Weights are relative to standardised coefficients: (R + ridge I) w = r with R the correlation matrix.
ridge: null
ridge_grid: [0.0, 1.0e-6, 1.0e-5, 1.0e-4, 1.0e-3, 1.0e-2, 1.0e-1, 1.0]
# Validation split: the last round(fraction * shards) shards (rows index % round(1/fraction) with one shard).
holdout_fraction: 0.2
holdout_shards: null
# Refit on training + validation data with the chosen ridge.
refit: true
dtype: float32
device: cpu
progress: true
