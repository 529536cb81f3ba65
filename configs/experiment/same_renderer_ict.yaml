# @package _global_
# primary: reconstruction
# SAME-RENDERER protocol (the paper's Table 2 as first reproduced here; favourable: see the README). 20
# random ICT-FaceKit faces rendered with our own full PRT (1024-ray matrix bake of each exact shape, all
# vertices) under the side light at 128 x 128 and the known frontal pose, fitted with the local model and
# with MoMo-PRT driven by the paper's 3 shape + 3 expression coefficients (the regression of
# `python scripts/train.py model=ict`: 128 training shapes, 512-ray bakes of the face region); photometric
# stage at lr_scale 0.5. ICT Light has no albedo model, so the texture row is empty. The independent
# benchmark is experiment=benchmark_ict.
#
#   python scripts/reconstruction.py experiment=same_renderer_ict [momo_prt.checkpoint=<train.py model=ict checkpoint>]
#   (model.path=... or MOMOPRT_ICT_PATH if the data is not in ../shared/data/ict-facekit)
defaults:
  - override /model: ict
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
fit:
  stages:
    - name: photometric
      iterations: 300
      optimise: [shape, expression, color, light]
      lr_scale: 0.5
      weights: {image: 1.0, landmarks: 1.0e-4, shape: 2.0e-5, expression: 2.0e-5, color: 2.0e-5}
momo_prt:
  train:
    params: ["shape:0", "shape:1", "shape:2", "expression:0", "expression:1", "expression:2"]
    dataset: {n: 128, random_shape: 10, random_expression: 10}
