# @package _global_
# primary: train
# MoMo-PRT error against the number of training shapes (paper Sec. 3.2: 600 shapes; the first 64 are
# the corners of the +/-2 sigma cube of 3 shape + 3 expression components). One job per dataset.n, each
# with its own cached training set (the cache is keyed by every bake and dataset setting).
#
#   python scripts/train.py -m experiment=sweep_training_size                    # local: joblib
#   python scripts/train.py -m experiment=sweep_training_size dataset.n=64,600   # other sizes
#   python scripts/train.py -m experiment=sweep_training_size model=ict \
#       hydra/launcher=submitit_slurm hydra.launcher.partition=<partition> hydra.launcher.cpus_per_task=2
#   python scripts/collect.py root=outputs/multirun/train/<date> x=dataset.n
#
# Local jobs run in parallel (hydra.launcher.n_jobs, -1 = one per core), so each bakes with one process
# (workers: 1); on Slurm set workers to hydra.launcher.cpus_per_task.
defaults:
  - override /hydra/launcher: joblib

workers: 1
compare_adam: false

hydra:
  sweeper:
    params:
      dataset.n: 32,64,128,256
