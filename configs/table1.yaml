# The paper's Table 1 (Sec. 3.2): time to draw a model sample and render it with the local model,
# MoMo-PRT (vector and 9x9 matrix transfer) and full PRT (an embree bake of every new shape), with the
# speed-ups relative to full PRT, a per-stage breakdown and the full-PRT ray count measured in the run.
# Writes table1.json, table1.md, table1.png, renders/ and metrics.json to the Hydra run dir.
#
#   python scripts/table1.py experiment=table1_ict          # ICT-FaceKit (face region shadowed)
#   python scripts/table1.py experiment=table1_synthetic    # the paper's size: 50,248 vertices / 100,492 triangles
#   python scripts/table1.py momo_prt.checkpoint=outputs/train/<date>/momoprt.safetensors
#   python scripts/table1.py model=synthetic model.resolution=16 render.width=32 repeats=2 full_prt.repeats=1   # smoke test
# full_prt, ray_selection and momo_prt (with momo_prt.train): the dataclasses FullPRTSettings,
# RaySelectionSettings and MomoPRTSettings of momoprt_torch.experiments.table1 hold their options, defaults
# and meanings (ConfigStore schemas table1/*; `python scripts/table1.py --cfg job` prints them).
defaults:
  - table1/full_prt@full_prt: default           # the embree bake of every new sample
  - table1/ray_selection@ray_selection: default  # the full-PRT ray count, measured on the first sample
  - table1/momo_prt@momo_prt: default           # kinds, checkpoint, the small in-run regression (train)
  - _self_
  - hydra: default
  - paths: default
  - model: ict
  - light: side
  - render: default
  - camera: frontal
  - experiment: null

bands: 3
# Vertices baked by full PRT and regressed by MoMo-PRT (null = every vertex); every triangle occludes and
# the other vertices are shaded unshadowed by all methods. A full-PRT render must bake every vertex it
# shows shadowed, so this is the same set for both PRT methods.
regions: null
sigma: 1.0          # the drawn coefficients' standard deviation
seed: 0             # sample i of the sequence is the same face for every method
# Local and MoMo-PRT: round robin (same faces, in turn), medians of `repeats` after `warmup` rounds.
repeats: 15
warmup: 2
min_time: 0.0       # > 0: more rounds until each method ran this many seconds
cpu_clock: true     # a second round robin on the process CPU clock (load-robust MoMo/local ratio)
threads: 1          # torch intra-op threads for local and MoMo-PRT (the paper: 1); null = torch default
save_images: true
progress: true
