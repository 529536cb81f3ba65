# The main job's training bakes (python scripts/train.py): 64 rays per vertex. Ray noise (about 0.3 % of
# white on the visible face) is independent from shape to shape and averages out in the regression, so many
# cheap shapes beat few accurate ones (measured in the README's main-job section); the reference bakes of
# the evaluation have their own count (evaluation.num_rays).
defaults:
  - default
  - _self_
num_rays: 64
