# The paper's Table 2 (Sec. 3.3): random faces rendered with full PRT (a ray-traced bake of each exact
# target shape) under the shadowing side light at a known pose, fitted with the local model and with
# MoMo-PRT from the same initialisation; RMS shape / texture / illumination / image errors and a
# Wilcoxon signed-rank test per metric. Writes table2.md, metrics.json, per_face.json,
# paired_errors.png (and faces/*.png) to the Hydra run dir.
#
#   python scripts/reconstruction.py                                     # 20 faces, synthetic head
#   python scripts/reconstruction.py momo_prt.checkpoint=outputs/train/.../momoprt.safetensors
#   python scripts/reconstruction.py model=ict num_faces=10 width=160
#   python scripts/reconstruction.py num_faces=2 width=48 fit=fast      # smoke test
defaults:
  - _self_
  - hydra: default
  - paths: default
  - model: ict
  - loss: default
  - fit: reconstruction
  - experiment: null

num_faces: 20
seed: 0              # face i is drawn from seed + i
sigma: 1.0           # standard deviation of the sampled shape / expression / colour coefficients
width: 128           # square images
light: side          # SH light preset of the targets (ambient | side | directional | random)
use_landmarks: true  # exact projected landmarks as a weak anchor (weight in fit.stages[*].weights)
face_regions: [face] # vertices of the shape / texture errors, pixels of the image error and of the fit
alpha: 0.05
save_images: true
progress: true
threads: 1           # torch intra-op threads (null = torch default; 1 is fastest on a busy 2-core box), set after the model is built
camera:              # momoprt_torch.fitting.fitter.default_camera options
  distance: 600.0
# Target bakes (momoprt_torch.prt.bake_transfer): the exact shape of every target, all vertices.
target_bake:
  kind: matrix
  num_rays: 1024
  regions: null
  workers: 1
# Fitter options shared by both fits (momoprt_torch.fitting.Fitter).
fitter:
  light_mode: closed_form   # closed_form (Eq. 8-9 at every step) | optimise
  per_pixel: true
  antialias: false
  cull_backfaces: true
  illumination:
    prior_weight: 1.0e-4
    saturation: 0.99
    differentiable: true
    max_pixels: 8192
momo_prt:
  checkpoint: null   # TransferRegression .safetensors; null = train one in-process (training set cached)
  # In-process training (momoprt_torch.experiments.reconstruction.ensure_transfer). The synthetic head's
  # shadows depend on more than the paper's first 3 shape + 3 expression components, so the default
  # regression is driven by all of them, with training shapes that vary all of them.
  train:
    params: all
    regions: [face]
    workers: 1
    bake:
      bands: 3
      kind: matrix
      num_rays: 512
    dataset:
      n: 256
      k: 3
      seed: 0
      shard_size: 16
      random_shape: 100        # all components (clamped to the model's count)
      random_expression: 100
    evaluation:
      distances: [1.0, 2.0]
      per_distance: 2
      num_rays: 1024
      lights: [side]
      other_sigma: 1.0
