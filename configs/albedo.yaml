# De-lit albedo study (issue #14 item 5): synthetic targets with a known smooth albedo, rendered with full
# PRT, de-lit with local / MoMo-PRT / full-PRT shading, both with the true geometry and light (oracle) and
# after a fit; albedo error and shadow left (correlation and slope of recovered/true against the true AO).
# Writes albedo_study.md, albedo_study.png and metrics.json to the Hydra run dir.
#
#   python scripts/albedo.py momo_prt.checkpoint=outputs/train/<ict run>/momoprt.safetensors
#   python scripts/albedo.py model=synthetic num_targets=2 width=64 modes=[oracle]    # smoke test
defaults:
  - momo_prt/source@momo_prt: default   # momo_prt.checkpoint, or momo_prt.train (in-process training; TransferTraining)
  - bake@momo_prt.train.bake: quick
  - _self_
  - hydra: default
  - paths: default
  - model: ict
  - loss: default
  - fit: reconstruction
  - fitter: default              # momoprt_torch.fitting.FitterOptions (fitter.*)
  - experiment: null

num_targets: 3
seed: 0                # target i is drawn from seed + i
sigma: 1.0             # shape / expression coefficients of the targets
amplitude: 0.3         # relative modulation of the smooth albedo
width: 128
light: side
target_rays: 1024      # matrix bake of each target (its AO is the shadow reference)
shadings: [local, momo_prt, full_prt]
modes: [oracle, fit]   # oracle: true geometry and light; fit: the fit's (known pose, exact landmarks)
regions: [face]        # vertices whose pixels are used and scored
progress: true
threads: 1
figure: null           # also copy albedo_study.png to this path
albedo:                # delit_albedo options
  smoothness: 0.3
  prior_weight: 0.01
  mirror: true
  mirror_weight: 1.0
