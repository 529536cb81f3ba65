# @package _global_
# primary: reconstruction
# The independent reconstruction benchmark on ICT-FaceKit (issue #11) with the settings chosen on the
# validation split (docs/reconstruction.md; the runs' commands and numbers are in docs/results.md):
# antialiased silhouettes and the image loss on a face mask from the target's landmarks (against the model's
# own face region without antialiasing), and a smooth albedo basis on the face (quadratic polynomials of the
# position per channel, 10 % RMS per unit coefficient), since half of the targets have a smoothly varying
# skin albedo that the embedded model's albedo cannot express (against none: benchmark.fit_albedo=null).
# MoMo-PRT fits with the all-component regression compressed to 16 shared transfer modes (steps 14i-j: half
# the fitting time, no shape cost on validation; against the regression as loaded: benchmark.transfer_rank=null).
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
  fit_albedo: {degree: 2, std: 0.1, regions: [face]}
  transfer_rank: 16
