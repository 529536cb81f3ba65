# @package _global_
# primary: reconstruction
# The independent reconstruction benchmark on ICT-FaceKit (issue #11) with the settings chosen on the
# validation split (see docs/results.md, "Reconstruction on independent targets"): antialiased silhouettes
# and the image loss on a face mask from the target's landmarks, against the model's own face region without
# antialiasing (both runs' commands and numbers are in docs/results.md).
#
#   python scripts/reconstruction.py experiment=benchmark_ict momo_prt.checkpoint=<all-component checkpoint>
#   python scripts/reconstruction.py experiment=benchmark_ict benchmark.split=test ...   # final numbers only
#
# The checkpoint of the published run: every shape and expression component drives the regression, trained
# on 384 shapes of the whole head (reproduce.yaml, entry train_benchmark):
#   python scripts/train.py model=ict_head dataset.n=384 dataset.shard_size=16 dataset.random_shape=100 \
#     dataset.random_expression=100 regression.params=all ...
protocol: independent
fitter:
  antialias: true
benchmark:
  loss_pixels: landmarks
  full_prt_targets: 10
