# @package _global_
# primary: reconstruction
# SAME-RENDERER protocol (the paper's Table 2 as first reproduced here) on the synthetic head: 20 random
# faces (shape, expression, albedo at sigma 1) rendered with our own full PRT (1024-ray matrix bake of each
# exact shape, all vertices) under the side light at 128 x 128 and the known frontal pose, each fitted with
# the local model and with MoMo-PRT (300 Adam iterations, fit=reconstruction). The synthetic head's shadows
# depend on more than the paper's 3 + 3 components, so its regression is driven by all 24 shape + 8
# expression components (with the paper's 6 the goal is missed, see README).
#
#   python scripts/reconstruction.py experiment=same_renderer_synthetic [momo_prt.checkpoint=...]
#   python scripts/reconstruction.py -m experiment=same_renderer_synthetic same_renderer.seed=0,100 hydra/launcher=joblib
defaults:
  - override /model: synthetic
  - override /fit: reconstruction

protocol: same_renderer
same_renderer:
  num_faces: 20
  seed: 0
  sigma: 1.0
  width: 128
  light: side
  use_landmarks: true
  face_regions: [face]
  target_bake:
    kind: matrix
    num_rays: 1024
    regions: null
