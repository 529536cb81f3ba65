# @package _global_
# primary: reconstruction
# The benchmark's protocol in miniature, for the test suite (tests/test_reconstruction_benchmark.py): the
# resolution-24 synthetic head, 3 validation targets at 64 x 64 path-traced with 32 spp (noise ~1 % of
# white, so max_noise 5 %), a short schedule, and a tiny in-process MoMo-PRT regression (16-ray bakes of
# 6 shapes). Seconds of CPU; it checks that the protocol runs end to end, not the numbers of the issue.
#
#   python scripts/reconstruction.py experiment=benchmark_tiny
defaults:
  - override /model: synthetic

model:
  resolution: 24
protocol: independent
targets:
  width: 64
  spp: 32
  max_noise: 0.05
  max_spp: null
benchmark:
  splits:
    validation: {seed: 0, count: 3}
    test: {seed: 100, count: 2}
  save_images: false
  truth_bake_rays: 32
fitter:
  full_prt:
    num_rays: 32
fit:
  lr_decay: 0.3
  window: 10
  min_iterations: 10
  stages:
    - name: landmarks
      iterations: 30
      optimise: [rotation, translation, shape, expression]
      weights: {image: 0.0, landmarks: 1.0, shape: 0.5, expression: 0.5, color: 0.0}
    - name: photometric
      iterations: 60
      optimise: [rotation, translation, shape, expression, color, light]
      lr_scale: 0.5
      weights: {image: 1.0, landmarks: 1.0e-4, shape: 5.0e-5, expression: 5.0e-5, color: 5.0e-5}
momo_prt:
  train:
    params: ["shape:0", "shape:1", "expression:0"]
    bake: {num_rays: 16}
    dataset: {n: 6, k: 1, shard_size: 3, random_shape: 2, random_expression: 1}
    evaluation: {distances: [1.0], per_distance: 1, num_rays: 16}
