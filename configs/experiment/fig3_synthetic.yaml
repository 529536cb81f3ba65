# @package _global_
# The paper's Fig. 3 setting on the synthetic head: 600 training shapes over the paper's 3 + 3 driving
# coefficients, 1024-ray bakes, 10 shapes per distance; main table the paper's setting.
defaults:
  - override /model: synthetic
  - override /dataset: default
  - override /bake: default

dataset:
  n: 600
  # The paper varies the driving components only (corners + random shapes over the first 3 + 3); random
  # shapes over 10 + 10 components make the regression average over components it cannot see.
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
