# MoMo-PRT training by closed-form ridge least squares, streamed once over the baked shards
# (float64 normal equations, one solve for all vertices; the ridge weight is chosen on held-out shards).
# Use: fit = hydra.utils.instantiate(cfg.regression); module, report = fit(training_set, model=model)
_target_: momoprt_torch.regression.fit_from_training_set
_partial_: true
_convert_: all
method: ridge
# Driving coefficients ("shape:i" / "expression:i"). The default: the first 40 of the greedy ranking of
# every component on faces as they occur (python scripts/drivers.py, its drivers.md): 32 identity modes and
# 8 ICT blendshapes (26 jawOpen, 42 mouthRollUpper, 29 mouthDimple_L, 24 jawForward, 33 mouthFunnel,
# 41 mouthRollLower, 39 mouthPucker, 49 mouthUpperUp_L); basis 41 x V x 81 float32 (118 MiB on the 9,409-vertex
# ICT face). The paper's: "shape:0-2,expression:0-2" (experiment=fig3_ict). Also accepted: "all",
# "shape:all,expression:0-9", a list ["shape:0", ...], {shape: 3, expression: all}.
params: "shape:1,expression:26,shape:4,shape:3,shape:2,shape:7,shape:0,shape:11,shape:8,shape:6,shape:5,shape:10,\
  expression:42,shape:14,shape:22,shape:16,shape:12,shape:17,shape:15,shape:13,expression:29,expression:24,shape:23,\
  shape:57,shape:26,shape:18,shape:29,expression:33,shape:39,shape:30,shape:27,expression:41,shape:49,expression:39,\
  shape:78,shape:21,shape:19,expression:49,shape:41,shape:46"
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
