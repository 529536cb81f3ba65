# `face` with analytic silhouette antialiasing: the outline gets gradients. Chosen with target.mask=landmarks
# on the reconstruction benchmark's validation split (docs/reconstruction.md, step 3); scripts/fit.py's default.
defaults:
  - face
  - _self_
antialias: true
