# @package _global_
# Speed against error on the built-in synthetic head (scripts/pareto.py): the defaults of
# configs/pareto.yaml: 15 minutes on the shared 2-core VM from an empty cache (load ~5), 2.6 min cached.
#
#   python scripts/pareto.py experiment=pareto_synthetic
defaults:
  - override /model: synthetic

regions: [face]
baseline:
  n: 128
  num_rays: 512
evaluation:
  distances: [0.5, 1.0, 1.5]
  per_distance: 2
