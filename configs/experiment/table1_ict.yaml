# @package _global_
# Table 1 on ICT-FaceKit (default regions: 15,156 vertices / 30,168 triangles): the face region (9,409
# vertices) is baked by full PRT and regressed by MoMo-PRT, as scripts/train.py does; every triangle
# occludes; the rest (head, neck, eyes) is shaded unshadowed by every method.
#   python scripts/table1.py experiment=table1_ict
defaults:
  - override /model: ict

regions: [face]
