# The main job's default bakes (python scripts/train.py): 512 rays, about 0.3 % relative RMS irradiance
# error on a face, half the cost of bake=default.
defaults:
  - default
  - _self_
num_rays: 512
