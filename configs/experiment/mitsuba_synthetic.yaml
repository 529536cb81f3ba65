# @package _global_
# Mitsuba 3 comparison on the built-in synthetic head (python scripts/mitsuba_compare.py experiment=mitsuba_synthetic):
# a random face (all coefficients, sigma 1), 256 x 256, lobe light, MoMo-PRT driven by every coefficient.
defaults:
  - override /model: synthetic

width: 256
face:
  seed: 0
  sigma: 1.0
mitsuba:
  spp: [1, 4, 16, 64, 256, 1024]
  reference_spp: 4096
full_prt:
  ray_counts: [64, 256, 1024, 4096]
