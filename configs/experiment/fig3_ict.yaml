# @package _global_
# The paper's Fig. 3 setting on ICT-FaceKit: 600 training shapes (the 64 corners of the +/-2 sigma cube of
# the first 3 shape + 3 expression components, then random shapes over those 6), the paper's 3 + 3 driving
# coefficients, 9x9 matrix transfer, 1024-ray training bakes, 4096-ray references, 10 shapes per distance
# up to d = 4. The main table is the paper's setting; faces as they occur (every component varies) is the
# second one. About 40 minutes on 2 cores.
defaults:
  - override /model: ict
  - override /dataset: default
  - override /bake: default

dataset:
  n: 600
  # The paper varies the driving components only (corners + random shapes over the first 3 + 3); random
  # shapes over 10 + 10 components make the regression average over components it cannot see: on ICT
  # 0.62 % / 1.01 % image error (side / ambient) instead of 0.13 % / 0.18 %.
  random_shape: null
  random_expression: null
  shard_size: 25
bake:
  kind: matrix
  num_rays: 1024
regression:
  params: "shape:0-2,expression:0-2"
evaluation:
  settings: [paper, faces]
  distances: [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]
  per_distance: 10
  num_rays: 4096
