# @package _global_
# The paper's Fig. 3 setting on ICT-FaceKit: 600 training shapes, 3 shape + 3 expression coefficients,
# 9x9 matrix transfer, 1024-ray training bakes, 4096-ray references, 10 shapes per distance.
# About an hour on 2 cores.
defaults:
  - override /model: ict

dataset:
  n: 600
  # The paper varies the driving components only (corners + random shapes over the first 3 + 3); random
  # shapes over 10 + 10 components, the default set's, make the regression average over components it
  # cannot see: on ICT 0.62 % / 1.01 % image error (side / ambient) instead of 0.13 % / 0.18 %.
  random_shape: null
  random_expression: null
  shard_size: 25
bake:
  kind: matrix
  num_rays: 1024
evaluation:
  per_distance: 10
  num_rays: 4096
