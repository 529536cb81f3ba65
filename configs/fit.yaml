# Fit a morphable model to an image by analysis-by-synthesis (paper Sec. 2.4, 3.4): shape, expression,
# albedo, pose and SH light, with the local model and / or MoMo-PRT self-shadowing. Writes to the Hydra
# run dir: target.png, comparison.png (target, fits, Fig. 5 views), metrics.json, and per shading mode
# parameters.json, reconstruction.png/.exr, overlay.png, error_map.png/.exr, mesh.ply/.obj,
# loss_curve.png, albedo_mean_shape.png/.exr (the fitted albedo on the mean shape under ambient light).
#
#   python scripts/fit.py                                          # synthetic full-PRT target, both models
#   python scripts/fit.py target.image=face.jpg target.landmarks=face.pts
#   python scripts/fit.py target.image=face.jpg                   # landmarks detected (pip install ".[photo]")
#   python scripts/fit.py target.images='photos/*.jpg'           # a folder: summary.csv/json, contact_sheet.png
#   python scripts/fit.py experiment=astronaut                     # skimage's astronaut portrait
#   python scripts/fit.py shadings=[local] fit=fast width=64       # quick look
#   python scripts/fit.py momo_prt.checkpoint=outputs/train/<date>/momoprt.safetensors
defaults:
  # momo_prt.checkpoint, or momo_prt.train: how a regression is trained in-process without one (every
  # component drives it; 256 shapes; momoprt_torch.experiments.training.TransferTraining), with the bakes of
  # the bake/ group
  - momo_prt/source@momo_prt: default
  - bake@momo_prt.train.bake: quick
  - _self_
  - hydra: default
  - paths: default
  - model: ict
  - loss: default
  - fit: default                  # schedule: default | fast (Schedule presets) | reconstruction
  - fitter: face_antialiased      # momoprt_torch.fitting.FitterOptions: default | face | face_antialiased
  - experiment: null

seed: 0
progress: true
threads: 1             # torch intra-op threads (null = torch default; 1 is fastest on a busy 2-core box), set after the model is built
# Fits to run, one per shading mode: local | momo_prt | full_prt (full_prt re-bakes the current shape).
shadings: [local, momo_prt]
width: 256             # fitting resolution: photographs are resized to it, synthetic targets rendered at it
init_pose: auto        # auto (from landmarks when given) | landmarks | none | truth (synthetic only)
optimizer: null        # adam | lbfgs; null = the schedule's (fit.optimizer)
figure: null           # also copy comparison.png to this path
target:
  name: null           # "astronaut": skimage.data.astronaut() with the shipped landmarks
  image: null          # any OpenImageIO format (8/16-bit: sRGB decoded; EXR/HDR: linear)
  images: null         # a folder run: a glob ('photos/*.jpg') or a directory; see `folder` below
  landmarks: null      # .json or iBUG .pts (68 points); null = detected (dlib, the photo extra); detect = always detect
  face: null           # detected faces: null (the largest) | an index (largest first) | all (folder runs)
  detector: hog        # hog (dlib's frontal HOG, fast) | cnn (MMOD, more pose-robust, ~10 s per image)
  upsample: 1          # image doublings before detection (1 finds faces down to ~40 px)
  linear: null         # force (true) / skip (false) sRGB decoding; null = by format
  crop: null           # auto (square around the landmarks) | [x0, y0, x1, y1] | none | null (auto when detected or
                       # in a folder run, else none)
  crop_margin: 0.6     # crop=auto: margin around the landmarks' extent, as a fraction of it
  # A synthetic target when neither name nor image is given: a model sample rendered at `width`.
  seed: 1
  sigma: 1.0
  shading: full_prt    # full_prt (embree bake of the exact shape) | momo_prt | local
  light: side          # SH light preset
  kind: matrix
  num_rays: 1024
  noise: 0.0           # Gaussian pixel noise (linear)
  use_landmarks: true  # give the fit the projected model landmarks
  mask: landmarks      # image-loss pixels: landmarks (a face mask from the target's landmarks; chosen on the
                       # reconstruction benchmark's validation split) | null (the fit's own face region)
  mask_forehead: 0.0   # mask=landmarks: how far above the brows (x face height)
  pose:
    axis_angle: [0.0, 0.0, 0.0]
    translation: [0.0, 0.0, 0.0]
camera:                # the initial camera (intrinsics fixed unless fitter.optimise_focal)
  distance: 600.0
  fov_degrees: null    # photographs: angle spanned by the smaller side (null: field_of_view_mm)
  field_of_view_mm: null   # null: 1.1 x the model's extent (synthetic) / 300 mm (photographs)
folder:                # target.images runs (momoprt_torch.experiments.folder.run_folder)
  batch_size: 4        # images of equal size fitted at once by the batched Fitter
  skip_done: true      # skip images whose <name>/result.json exists (rerun with the same hydra.run.dir)
layers:                # per fit: <shading>/layers/*.{exr,png}, mesh.obj (+ texture), mesh.ply (+ ao)
  enabled: true
  envmap_height: 64    # the fitted light as a lat-long map (width 2x), README's env-map convention
  sphere_size: 128     # ... and as a unit-albedo sphere
  texture_size: 512    # pixels per UDIM tile of the OBJ's albedo texture (used tiles packed in one row)
  ao_rays: 256         # embree rays per vertex for the PLY's ambient occlusion (0: none)
  figure: null         # also copy layers.png (one row of layers per fit) to this path
albedo:                # de-lit albedo from the photo (momoprt_torch.fitting.albedo.delit_albedo)
  delight: true
  regions: null        # vertices whose pixels count; null = fitter.image_regions
  smoothness: 0.3      # Laplacian weight, relative to a seen vertex's data weight
  prior_weight: 0.01   # pull toward the seen skin mean (and, where unseen, the mirrored side)
  mirror: true         # mirrored fill of unseen vertices from their mirror image across x = 0
  mirror_weight: 1.0
