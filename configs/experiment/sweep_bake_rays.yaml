# @package _global_
# primary: train
# MoMo-PRT error against the rays per vertex of the training bakes (bake.num_rays); the evaluation's
# reference bakes keep their own count (evaluation.num_rays), so every job is scored against the same
# full PRT. One cached training set per ray count.
#
#   python scripts/train.py -m experiment=sweep_bake_rays                         # local: joblib
#   python scripts/train.py -m experiment=sweep_bake_rays bake.num_rays=64,4096 model=ict
#   python scripts/train.py -m experiment=sweep_bake_rays hydra/launcher=submitit_slurm \
#       hydra.launcher.partition=<partition> hydra.launcher.cpus_per_task=2 workers=2
#   python scripts/collect.py root=outputs/multirun/train/<date> x=bake.num_rays
#
# Local jobs run in parallel (hydra.launcher.n_jobs, -1 = one per core), each baking with one process.
defaults:
  - override /hydra/launcher: joblib

workers: 1
compare_adam: false

hydra:
  sweeper:
    params:
      bake.num_rays: 128,256,512,1024
