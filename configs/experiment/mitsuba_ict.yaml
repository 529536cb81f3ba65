# @package _global_
# Mitsuba 3 comparison on ICT-FaceKit (python scripts/mitsuba_compare.py experiment=mitsuba_ict): a face that
# varies the paper's 3 shape + 3 expression coefficients, MoMo-PRT trained on them (the settings of
# `python scripts/train.py model=ict`: 128 shapes, 512-ray matrix bakes; the training set cache is shared).
defaults:
  - override /model: ict

width: 256
face:
  seed: 0
  sigma: 1.0
  num_shape: 3
  num_expression: 3
momo_prt:
  train:
    params: null
    workers: 1
    bake:
      bands: ${bands}
      kind: matrix
      num_rays: 512
    dataset:
      n: 128
      k: 3
      seed: 0
      shard_size: 16
      random_shape: 10
      random_expression: 10
    evaluation:
      distances: [1.0, 2.0]
      per_distance: 1
      num_rays: 1024
      lights: [side]
      other_sigma: 0.0
