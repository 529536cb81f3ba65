# @package _global_
# Speed against error on ICT-FaceKit (scripts/pareto.py), the face region baked (9,409 vertices; all
# default regions occlude). 18 minutes on the shared 2-core VM from an empty cache (load ~4), 4.3 min cached.
#
#   python scripts/pareto.py experiment=pareto_ict [model.path=/path/to/ICT-FaceKit]
defaults:
  - override /model: ict

regions: [face]
baseline:
  n: 128
  num_rays: 512
evaluation:
  distances: [0.5, 1.0, 1.5]
  per_distance: 2
knobs:
  training_rays: [64, 512]   # one set fewer than the synthetic preset: bakes cost twice as much here
timing:
  repeats: 11
