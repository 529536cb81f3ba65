# Speed against error across the whole pipeline (issue 7, item 3): every knob varied from one baseline,
# timed (medians, round robin) and scored against ONE ground truth on the same held-out shapes.
#
#   python scripts/pareto.py experiment=pareto_synthetic      # ~15 min on 2 shared cores from an empty cache
#   python scripts/pareto.py experiment=pareto_ict            # ICT-FaceKit face region
#   python scripts/pareto.py knobs.resolutions=[128,256] recommend.frame_budget_ms=50
#
# Writes pareto.csv, pareto.md, pareto.png, recommendations.md and metrics.json to the Hydra run dir.
defaults:
  - _self_
  - hydra: default
  - paths: default
  - model: ict
  - experiment: null

threads: 1            # torch intra-op threads (1: the timings; two threads stall on a shared 2-core box)
workers: 2            # ray-casting processes for training sets and the ground truth (timed bakes use one)
progress: true
regions: [face]       # baked and regressed vertices; errors count the pixels of these triangles only

# The setting every knob varies from (the library's defaults).
baseline:
  kind: matrix
  bands: 3
  coefficients: null  # driving coefficients; null = the paper's first 3 shape + 3 expression
  per_pixel: true
  resolution: 256
  dtype: float32
  num_rays: 512       # rays per vertex of the training bakes (scripts/train.py's default)
  n: 128              # training shapes (scripts/train.py's default)

# Further training-set options (momoprt_torch.prt.bake_training_set) and the ridge fit.
training:
  k: 3
  seed: 0
  shard_size: 16
  random_shape: all        # components the random samples vary ("all": every one, so that every
  random_expression: all   # driving-coefficient set can learn from them)
  ridge_grid: [0.0, 1.0e-6, 1.0e-4, 1.0e-2, 1.0]
  holdout_fraction: 0.2

# ONE ground truth: vector transfer with the lights' bands is exact for those band-limited lights.
ground_truth:
  kind: vector
  bands: 5            # bands of the lights too: the side light's lobe has energy above band 3
  num_rays: 4096
  seed: 7             # independent of the training (0) and full-PRT (0) seeds
  resolution: null    # of the anti-aliased reference (error_filtered): null = the largest tested one, which
                      # every tested resolution must divide; 'error' compares at each image's own resolution

evaluation:
  distances: [0.5, 1.0, 1.5]   # per-coefficient RMS of the held-out shapes' coefficients
  per_distance: 2
  seed: 1000
  coefficients: all            # which coefficients the held-out shapes vary
  lights: [side, ambient]
  error: mean                  # mean | max over the lights, or one light's name: what the front and rules use

camera:
  distance: 600.0     # mm, frontal
  margin: 1.05        # field of view / the baked region's extent

knobs:
  full_prt_rays: [64, 256, 1024]         # full PRT: a bake of every new shape (matrix, baseline bands)
  full_prt_bands: [2, 3, 4, 5]           # full PRT bakes with full_prt_knob_rays rays: bands and kind
  full_prt_kinds: [vector, matrix]       #   without the regression's own error on top (5 bands = the light's)
  full_prt_knob_rays: 1024
  training_rays: [64, 256, 512]          # rays of the MoMo-PRT training bakes
  bands: [2, 3, 4]
  kinds: [vector, matrix]
  coefficients: [2, 6, 12, all]   # P: the first ceil(P/2) shape + P//2 expression components; all: every one
  training_sizes: [16, 32, 64, 128]
  ridges: [0.0, 1.0e-2, 100.0]          # fixed ridge weights (the baseline picks one from training.ridge_grid)
  per_pixel: [false, true]
  resolutions: [128, 256, 512]
  dtypes: [float32, float64]
  references: [local, full_prt_ground_truth_settings]

timing:
  repeats: 15         # timed round-robin rounds (median reported) after warmup rounds
  warmup: 2
  min_time: 0.0
  clock: cpu          # cpu (process CPU time: robust to other jobs) | wall
  rebake_every: 10    # full PRT fitting re-bakes every 10 iterations (the fitter's default)
  fit_iterations: true
  bake_repeats: 3     # offline cost: median of 3 bakes of the mean shape per training setting (after a warm-up)

# The rules that turn the table into recommendations.
recommend:
  frame_budget_ms: 33.0       # interactive: lowest error within this frame time
  error_tolerance: 1.0        # fitting: fastest iteration with error <= this (% of white)
  ground_truth_budget_s: 60.0 # ground truth: lowest error within this time per frame
  error_tie: 0.02             # errors within 2 % (relative) of the lowest count as equal: the faster wins
  resolution: baseline        # output size the overall picks must have (baseline | a number | null = any):
                              # the image size is the application's requirement, not a quality knob
