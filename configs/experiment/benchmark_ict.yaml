# @package _global_
# primary: reconstruction
# The independent reconstruction benchmark on ICT-FaceKit (issue #11) with the settings chosen on the
# validation split (see README, "Reconstruction on independent targets").
#
#   python scripts/reconstruction.py experiment=benchmark_ict                       # validation (10 targets)
#   python scripts/reconstruction.py experiment=benchmark_ict benchmark.split=test  # test (30), final numbers
protocol: independent
