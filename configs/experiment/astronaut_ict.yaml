# @package _global_
# primary: fit
# The astronaut portrait (experiment=astronaut) with the model named explicitly: ICT-FaceKit is already
# fit.yaml's default model, so this composes the same config as experiment=astronaut. A real face shape
# and blendshape expression space, but a constant albedo (ICT Light has no albedo model), so the light and
# the shape must explain all the shading.
#
#   python scripts/fit.py experiment=astronaut_ict momo_prt.checkpoint=outputs/train/<ict run>/momoprt.safetensors
defaults:
  - astronaut
  - override /model: ict
