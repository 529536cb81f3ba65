# The main job's training set (python scripts/train.py): faces as they occur
# (momoprt_torch.morphable.faces_as_they_occur: every identity mode N(0, s^2), 1-4 active blendshapes with
# weights s * U(0, 0.6)), their distance s uniform in faces_sigma, so that the regression sees every
# component vary as it will in use; sample 0 is the mean face (k: 0, the single "corner"). 1280 shapes
# at 64 rays (bake=training) cost about 390 CPU seconds; more shapes lower the error slowly (see the README's
# main-job section), narrower faces_sigma ranges raise it.
defaults:
  - default
  - _self_
n: 1280
k: 0
faces_fraction: 1.0
faces_sigma: [0.0, 2.0]
shard_size: 32
