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
  train:                 # what differs from momo_prt/source (mitsuba_compare.yaml)
    params: null
    dataset: {random_shape: 10, random_expression: 10}
    evaluation: {per_distance: 1, other_sigma: 0.0}
