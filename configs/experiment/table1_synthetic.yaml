# @package _global_
# Table 1 at the paper's mesh size: the synthetic head at resolution 194 = 50,248 vertices / 100,492
# triangles (the paper: about 50k / 100k), every vertex baked by full PRT and regressed by MoMo-PRT.
#   python scripts/table1.py experiment=table1_synthetic
defaults:
  - override /model: synthetic

model:
  resolution: 194
regions: null
