# Which coefficients should drive MoMo-PRT when every component of a face varies
# (momoprt_torch.experiments.drivers): greedy ranking of every shape and expression component on the
# main job's training set, then real fits of prefixes of the ranking and of comparison sets, their image
# error on validation faces and their cost per evaluation.
#
#   python scripts/drivers.py                       # on the main job's (cached) training set
#   python scripts/drivers.py selection.table=[10,40] selection.max_params=40
#
# Writes drivers.md / drivers.json / drivers.png / metrics.json under outputs/drivers/<date_time>/.
defaults:
  - hydra: default
  - paths: default
  - model: ict
  - bake: training
  - dataset: faces
  - _self_

regions: [face]
workers: 2
progress: true
evaluation:
  # Validation faces (faces as they occur), seeded apart from the main job's held-out faces (seed 1000).
  distances: [0.5, 1.0, 1.5, 2.0]
  per_distance: 6
  within: 2.0
  seed: 77
  num_rays: 1024
  lights: [side, ambient]
  image_size: 256
  faces:
    num_active: [1, 4]
    max_weight: 0.6
selection:
  max_params: 60
  candidates: null           # components ranked (a regression.params spec); null = every one
  holdout_fraction: 0.2      # held-out shards: greedy scores and the ridge choice
  ridge: 1.0e-3              # of the greedy scans (standardised coefficients)
  ridge_grid: [1.0e-4, 1.0e-3, 1.0e-2, 1.0e-1, 1.0]
  goals: {side: 0.005, ambient: 0.007}   # greedy score: sum over lights of (error / goal)^2
  table: [3, 6, 10, 20, 30, 40, 60]      # greedy prefixes fitted for real
  compare:
    "paper 3+3": null
    "first 10+10": {shape: 10, expression: 10}
    "first 20 shape + 3": {shape: 20, expression: 3}
  weights_image_size: 128
  timing_repeats: 9
  recommend: 40                          # prefix recommended (regression/ridge.yaml) and used below
  training:                              # the recommended drivers on other training sets
    bake_repeats: 3                      # bakes of the mean shape timed per setting (CPU s / shape)
    prefixes: [160, 320, 640, 960]       # the first n shapes of the base set
    variants:                            # changes of the base set, each baked once (cached)
      "128 rays": {bake: {num_rays: 128}, dataset: {n: 640, shard_size: 16}}
      "sigma in [0, 2.5]": {dataset: {n: 640, shard_size: 16, faces_sigma: [0.0, 2.5]}}
