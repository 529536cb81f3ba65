# @package _global_
# primary: train
# MoMo-PRT error against the driving coefficients (regression.params): the first 1, 3 (the paper) and 6
# shape and expression components. Every job regresses from the SAME cached training set (random
# shapes vary the first 10 components of each part), and its held-out shapes add the non-driving
# components at 1 sigma (evaluation.other_sigma), so that every job is scored on shapes that vary all of
# them (the driving ones at the evaluation distances).
#
#   python scripts/train.py experiment=sweep_coefficients            # once: bakes the shared training set
#   python scripts/train.py -m experiment=sweep_coefficients         # then the sweep (local: joblib)
#   python scripts/train.py -m experiment=sweep_coefficients hydra/launcher=submitit_slurm \
#       hydra.launcher.partition=<partition> hydra.launcher.cpus_per_task=2 workers=2
#   python scripts/collect.py root=outputs/multirun/train/<date> x=regression.params
#
# Bake the shared set once first (the single run above, or scripts/bake.py with the same settings):
# parallel jobs that find it missing would all bake the same shards.
defaults:
  - override /hydra/launcher: joblib

workers: 1
compare_adam: false
evaluation:
  other_sigma: 1.0

hydra:
  sweeper:
    params:
      # 1 + 1, 3 + 3 (the paper), 6 + 6 (regression.params takes a spec string or a list; each value
      # here is a list, so its commas do not split the sweep)
      regression.params: "[shape:0,expression:0],[shape:0,shape:1,shape:2,expression:0,expression:1,expression:2],[shape:0,shape:1,shape:2,shape:3,shape:4,shape:5,expression:0,expression:1,expression:2,expression:3,expression:4,expression:5]"
