# Shadow-aware reconstruction (issue #11). Two protocols:
#
# * protocol=independent (default): the benchmark. Targets path-traced by Mitsuba 3 (direct light) from
#   ICT-FaceKit faces with every identity mode ~N(0, 1), 1-4 blendshapes, the whole opaque head, a per-target
#   skin albedo (constant or smoothly varying), a random positive SH light (ambient + a lobe from the side or
#   above, soft to hard), yaw +-20 / pitch +-10 degrees, known intrinsics, unknown pose, 68 projected
#   landmarks + N(0, 1 px) noise (self-occluded ones invisible). Targets are rendered once into the cache
#   (paths.cache_dir/reconstruction_targets/<model+settings key>/seed_<n>/); a rerun into the same run dir
#   (hydra.run.dir=...) resumes without refitting. Each target is fitted with the landmarks only, then from
#   that fit with local shading, MoMo-PRT and full PRT (re-baked). Writes benchmark.md, metrics.json,
#   per_target.json, shape_scatter.png, error_maps.png, vertex_errors.npz, fits/ to the run dir.
# * protocol=same_renderer: the paper's Table 2 as first reproduced here (full-PRT targets from our own
#   renderer, true pose held fixed, exact landmarks): experiment=same_renderer_ict / same_renderer_synthetic.
#
#   python scripts/reconstruction.py experiment=benchmark_ict                       # validation split
#   python scripts/reconstruction.py experiment=benchmark_ict benchmark.split=test  # final numbers only
#   python scripts/reconstruction.py experiment=same_renderer_ict
defaults:
  - momo_prt/source@momo_prt: default   # momo_prt.checkpoint, or momo_prt.train (in-process training; TransferTraining)
  - bake@momo_prt.train.bake: quick
  - _self_
  - hydra: default
  - paths: default
  - model: ict_head
  - loss: default
  - fit: default                  # schedule: default | fast (Schedule presets) | reconstruction
  - fitter: face                  # momoprt_torch.fitting.FitterOptions: default | face | face_antialiased
  - experiment: null

protocol: independent
progress: true
threads: 1           # torch intra-op threads (null = torch default; 1 is fastest on a busy 2-core box), set after the model is built
mitsuba_threads: 1   # Dr.Jit threads of the target renders
reference_errors: null   # vertex_errors.npz of an earlier run: drawn as "before" rows of error_maps.png

# How targets are drawn and rendered (momoprt_torch.experiments.reconstruction.TargetSettings; the cache key).
targets:
  _target_: momoprt_torch.experiments.reconstruction.TargetSettings
  width: 128
  spp: 2048                  # noise measured per target from two independent halves; must stay < max_noise
  max_noise: 0.005           # 0.5 % of white (per-channel RMS on face pixels)
  max_spp: 8192              # samples doubled up to this while the noise is not below max_noise
  identity_sigma: 1.0
  blendshapes: [1, 4]
  blendshape_max: 0.6
  jaw_open_probability: 0.35
  smooth_albedo_probability: 0.5
  albedo_scale: [0.8, 1.1]
  albedo_variation: [0.05, 0.2]
  albedo_wavelength_mm: [60.0, 200.0]
  hardness: [2.0, 32.0]      # light lobe ((1 + d.w) / 2)^p, p log-uniform: 2 = soft (3 SH bands), 32 = hard
  ambient: [0.05, 0.35]
  intensity: [0.7, 1.0]
  above_probability: 0.4
  yaw_degrees: 20.0
  pitch_degrees: 10.0
  translation_mm: [5.0, 5.0, 20.0]
  landmark_noise_px: 1.0
  occlusion_tolerance_mm: 1.5
  distance_mm: 600.0
  field_of_view_mm: 210.0
  envmap_size: [128, 256]
# What is fitted and reported (momoprt_torch.experiments.reconstruction.BenchmarkSettings).
benchmark:
  _target_: momoprt_torch.experiments.reconstruction.BenchmarkSettings
  split: validation          # validation: every choice of settings; test: final numbers only
  splits:
    validation: {seed: 1000, count: 10}
    test: {seed: 2000, count: 30}
  num_targets: null          # the first n targets of the split (null = all)
  shard: null                # "k/n": every n-th target from the k-th, so n processes share a split (then one
                             # run without it into the same hydra.run.dir reports all, refitting nothing)
  methods: [local, momo_prt, full_prt]
  full_prt_targets: null     # full PRT only on the first n targets (null = all)
  loss_pixels: model         # image-loss pixels: model (the fit's face region) | landmarks (mask from the
                             # target's landmarks) | target (the target's true face pixels: an oracle)
  forehead: 0.0              # loss_pixels=landmarks: mask reaches this x face height above the brows
  fit_albedo: null           # smooth albedo basis of the fits: {degree: 2, std: 0.1, regions: [face]} | null
  fit_width: null            # fit at this resolution (a divisor of targets.width; targets box-filtered down)
  init: landmarks            # photometric fits start from: landmarks (the landmark fit) | truth (an oracle)
  truth_bake_rays: 512       # full-PRT bake of each true shape: MoMo-PRT / local error at the truth (0: off)
  transfer_rank: null        # MoMo-PRT fits with the regression compressed to this rank (null = as loaded)
  face_regions: [face]
  alpha: 0.05
  save_images: true
  progress: ${progress}

# protocol=same_renderer (Table 2 as first reproduced; see experiment=same_renderer_*): full-PRT targets
# (a ray-traced bake of each exact target shape) under the side light at the known pose.
same_renderer:
  num_faces: 20
  seed: 0              # face i is drawn from seed + i
  sigma: 1.0           # standard deviation of the sampled shape / expression / colour coefficients
  width: 128           # square images
  light: side          # SH light preset of the targets (ambient | side | directional | random)
  use_landmarks: true  # exact projected landmarks as a weak anchor (weight in fit.stages[*].weights)
  face_regions: [face] # vertices of the shape / texture errors, pixels of the image error and of the fit
  alpha: 0.05
  save_images: true
  camera:              # momoprt_torch.fitting.fitter.default_camera options
    distance: 600.0
  target_bake:         # momoprt_torch.prt.bake_transfer options of the target bakes (all vertices)
    kind: matrix
    num_rays: 1024
    regions: null
    workers: 1
