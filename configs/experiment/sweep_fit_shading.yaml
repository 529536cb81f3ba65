# @package _global_
# primary: fit
# Local shading against MoMo-PRT self-shadowing when fitting synthetic full-PRT targets (the script's
# default target: a model sample rendered with a ray-traced bake of its exact shape under the side
# light), over several target faces (target.seed). One fit per job; shape / texture / light / image
# errors against the truth in metrics.json (fits.<shading>.*).
#
#   python scripts/fit.py -m experiment=sweep_fit_shading momo_prt.checkpoint=<train.py checkpoint>
#   python scripts/fit.py -m experiment=sweep_fit_shading target.seed=1,2,3,4,5,6,7,8
#   python scripts/fit.py -m experiment=sweep_fit_shading hydra/launcher=submitit_slurm \
#       hydra.launcher.partition=<partition> hydra.launcher.cpus_per_task=1
#   python scripts/collect.py root=outputs/multirun/fit/<date> x=target.seed 'metrics=[fits.*.shape_rms_mm,fits.*.image_rms]'
#
# Without momo_prt.checkpoint every momo_prt job trains the same regression in-process from one cached
# training set: run `python scripts/fit.py shadings=[momo_prt]` once first so that the parallel jobs
# find it baked (or pass a checkpoint).
defaults:
  - override /hydra/launcher: joblib

hydra:
  sweeper:
    params:
      shadings: "[local],[momo_prt]"
      target.seed: 1,2,3,4
