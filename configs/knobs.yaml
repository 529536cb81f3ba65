# Speed against error for every knob of MoMo-PRT (training shapes, driving coefficients, ridge weight,
# vector vs matrix, bake rays), fitted and evaluated side by side on the same held-out shapes.
#
#   python scripts/knobs.py [model=ict]
#
# Writes knobs.md / knobs.csv / knobs.json and pareto.png under outputs/knobs/<date_time>/.
defaults:
  - hydra: default
  - paths: default
  - model: ict
  - bake: quick
  - dataset: quick
  - _self_

regions: [face]
workers: 2
progress: true
evaluation:
  distances: [0.5, 1.0, 1.5, 2.0]
  per_distance: 4
  seed: 1000
  num_rays: 2048
  lights: [ambient, side]
  other_sigma: 0.0
  # coefficients the held-out shapes vary (null: the largest coefficient set below)
  coefficients: null
knobs:
  sample_counts: [16, 32, 64, 128]
  coefficient_sets:
    "1+1": {shape: 1, expression: 1}
    "3+3 (paper)": null
    "6+6": {shape: 6, expression: 6}
  ridges: [0.0, 1.0e-4, 1.0e-2, 1.0, 100.0]
  ridge_grid: [0.0, 1.0e-6, 1.0e-4, 1.0e-2, 1.0]
  kinds: [vector, matrix]
  ray_counts: [64, 128, 256, 512]
