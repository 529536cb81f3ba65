# The main job: bake (or reuse) the training set, fit MoMo-PRT, evaluate it against full PRT (Fig. 3) on
# faces as they occur and in the paper's setting.
#
#   python scripts/train.py                                # ICT-FaceKit, faces as they occur, < 8 min on 2 cores
#   python scripts/train.py experiment=fig3_ict            # the paper's setting on ICT-FaceKit
#   python scripts/train.py model=synthetic                # the synthetic head
#   python scripts/train.py bake.kind=vector regression=adam
#
# Artefacts (checkpoint, metrics.json, report.md, plots) go to Hydra's run dir under outputs/train/.
defaults:
  - hydra: default
  - paths: default
  - model: ict
  - bake: training
  - dataset: faces
  - regression: ridge
  - _self_
  - experiment: null

# Vertices that are baked and regressed (all geometry still casts shadows); null = all vertices.
regions: [face]
# Processes for ray casting (embree holds the GIL, so processes, not threads).
workers: 2
progress: true

# The default run: 1280 faces as they occur (dataset=faces) baked at 64 rays (bake=training), the
# driving coefficients of regression/ridge.yaml (chosen by scripts/drivers.py). The sizes live in those
# group files, so dataset=tiny / bake=fast on the command line replace them.

evaluation:
  # Held-out settings, each with its own full-PRT reference bakes; the first is the main table
  # (metrics error_within_2sigma). faces: faces as they occur, every component varies (identity N(0, d^2),
  # 1-4 active blendshapes with weights d * U(0, 0.6)); paper: the paper's Fig. 3, the driving
  # coefficients only (per-coefficient RMS d), the others at the mean (other_sigma).
  settings: [faces, paper]
  distances: [0.5, 1.0, 1.5, 2.0, 3.0]
  per_distance: 6
  within: 2.0            # "within 2 sigma": the mean over distances <= this
  seed: 1000
  # Rays of the reference (full PRT) bake of every held-out shape: 1024 rays are within 0.04 % of white
  # of a converged bake on the visible face, far below the errors measured against them.
  num_rays: 1024
  lights: [ambient, side]
  other_sigma: 0.0
  faces:                 # options of momoprt_torch.morphable.faces_as_they_occur
    num_active: [1, 4]
    max_weight: 0.6
  # Also compare frontal renders (pixels of the baked region) at this resolution, as the paper does;
  # per-vertex errors also count hidden vertices (inside the mouth, behind the eyeballs). 0 = off.
  image_size: 256

# Also train the same module by Adam, for comparison with the closed-form ridge solve.
compare_adam: false
adam:
  epochs: 20
  lr: 0.1
  batch_size: 32
