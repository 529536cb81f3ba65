# Render a model sample in every shading mode and compare them as in the paper's Fig. 2:
# local (unshadowed), MoMo-PRT (from a trained TransferRegression checkpoint) and full PRT (an embree
# bake of the exact shape). Writes <mode>.png/.exr, side_by_side.png, comparison.png (with the heat
# map of the RGB difference norm) and metrics.json under the Hydra run dir.
#
#   python scripts/render.py                                         # ICT-FaceKit (model=ict), side light
#   python scripts/render.py momo_prt.checkpoint=outputs/train/<date_time>/momoprt.safetensors
#   python scripts/render.py light=ambient render=hd camera=three_quarter
#   python scripts/render.py model=synthetic                         # the synthetic head
#   python scripts/render.py coefficients.expression='[1.5,0,0.8]' pose.axis_angle='[0,0.3,0]'
defaults:
  - _self_
  - hydra: default
  - paths: default
  - model: ict
  - light: side
  - render: default
  - camera: frontal

bands: 3
# Random coefficients (N(0, sigma^2)) from this seed, overridden by any explicit coefficients below.
seed: 0
sigma: 1.0
coefficients:
  shape: null        # list of leading coefficients, e.g. [2.0, -1.0]; null = the random sample
  expression: null
  color: null
# Model-to-world head pose about the centre of the face (radians, mm). The light stays in model space.
pose:
  axis_angle: [0.0, 0.0, 0.0]
  translation: [0.0, 0.0, 0.0]
modes: [local, momo_prt, full_prt]
momo_prt:
  checkpoint: null   # TransferRegression .safetensors; momo_prt is skipped (logged) without one
full_prt:            # keyword arguments of momoprt_torch.prt.bake_transfer
  kind: vector       # vector | matrix
  num_rays: 256
  workers: 1
  progress: true
