# @package _global_
# primary: fit
# The paper's Sec. 3.4 / Fig. 4-5 on a real photograph: scikit-image's astronaut portrait
# (skimage.data.astronaut(), sRGB decoded to linear) from its 68 hand-placed landmarks
# (momoprt_torch/data/astronaut_landmarks.json; target.landmarks=detect detects them instead), fitted
# with the local model and with MoMo-PRT; comparison.png shows the target, both fits and both fitted
# albedos on the mean shape (Fig. 5). The fitting settings are experiment=photo's.
#
#   python scripts/fit.py experiment=astronaut [momo_prt.checkpoint=...] [figure=path.png]
defaults:
  - photo
target:
  name: astronaut
  crop: auto           # a square around the landmarks
  crop_margin: 0.6
