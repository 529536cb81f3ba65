# Regenerate every published result (momoprt_torch.experiments.reproduce): run each experiment below as its
# own script, then write docs/results.md, docs/figures/ and the README's results block from the runs.
#
#   python scripts/reproduce.py                     # everything (hours); resumes: finished runs are kept
#   python scripts/reproduce.py only=[table1_ict]   # one experiment; sections without a run here are kept
#   python scripts/reproduce.py force=[train]       # rerun a finished one
#   python scripts/reproduce.py --quick             # tiny settings, documents in the run dir (CI)
#
# Runs live in a fixed folder per mode (outputs/reproduce/full | quick) so that a rerun resumes.
defaults:
  - hydra: default
  - paths: default
  - _self_

quick: false
only: null
force: []
timeout_minutes: null
jobs: 1   # experiments at once (each its own process, after the runs it reads); 2 for --quick in CI, 1 for timings
progress: true
# Full mode writes the documents into the repository; quick mode into its run dir.
docs_dir: ${oc.select:docs_override,null}
hydra:
  run:
    dir: ${paths.output_root}/reproduce/${reproduce_mode:${quick}}

# One entry per published experiment: the script, its command line, tiny overrides for quick mode, the
# markdown report it writes, figures to copy, and README rows ({label: dotted metrics key}). "{runs}" in an
# override is the folder holding every experiment's run (e.g. the default checkpoint of the train run).
experiments:
  train:
    title: "The main job: MoMo-PRT on ICT-FaceKit"
    script: train
    overrides: [compare_adam=false]
    quick: [dataset.n=8, dataset.k=1, dataset.shard_size=4, bake.num_rays=16, evaluation.per_distance=1,
            "evaluation.distances=[1]", evaluation.num_rays=32, evaluation.image_size=24, progress=false,
            workers=1, "+model.identities=3", "+model.expressions=3", regression.params=all]
    report: report.md
    figures: [error_vs_distance.png]
    summary:
      "main job (faces as they occur): MoMo-PRT image error within 2 sigma, side light (fraction of white)": error_within_2sigma.momo_prt_image/side
      "main job (faces as they occur): local model, side light": error_within_2sigma.local_image/side
      "main job (faces as they occur): MoMo-PRT, ambient light": error_within_2sigma.momo_prt_image/ambient
      "main job (faces as they occur): local model, ambient light": error_within_2sigma.local_image/ambient
      "main job: wall seconds (bake included)": timings.total_s
  fig3_ict:
    title: "Fig. 3 in the paper's setting (ICT-FaceKit)"
    script: train
    overrides: [experiment=fig3_ict, compare_adam=false]
    quick: [dataset.n=8, dataset.k=1, dataset.shard_size=4, bake.num_rays=16, evaluation.per_distance=1,
            "evaluation.distances=[1]", evaluation.num_rays=32, evaluation.image_size=24, progress=false,
            workers=1, "+model.identities=3", "+model.expressions=3"]
    report: report.md
    figures: [error_vs_distance.png]
    summary:
      "Fig. 3 (paper's setting): MoMo-PRT image error within 2 sigma, side (fraction of white)": error_within_2sigma.momo_prt_image/side
      "Fig. 3 (paper's setting): MoMo-PRT, ambient": error_within_2sigma.momo_prt_image/ambient
  table1_ict:
    title: "Table 1: time to draw and render a sample (ICT-FaceKit)"
    script: table1
    overrides: [experiment=table1_ict]
    quick: [model=synthetic, model.resolution=16, render.width=24, repeats=2, warmup=1, cpu_clock=false,
            full_prt.repeats=1, full_prt.default_rays=16, "ray_selection.ray_counts=[8,16]",
            ray_selection.reference_rays=64, momo_prt.train.num_rays=16, momo_prt.train.n=8, momo_prt.train.k=1,
            momo_prt.train.shard_size=4, momo_prt.train.workers=1, progress=false, save_images=false]
    report: table1.md
    figures: [table1.png]
  table1_synthetic:
    title: "Table 1 at the paper's mesh size (synthetic head, 50k vertices)"
    script: table1
    overrides: [experiment=table1_synthetic]
    quick: [model.resolution=16, render.width=24, repeats=2, warmup=1, cpu_clock=false, full_prt.repeats=1,
            full_prt.default_rays=16, "ray_selection.ray_counts=[8,16]", ray_selection.reference_rays=64,
            momo_prt.train.num_rays=16, momo_prt.train.n=8, momo_prt.train.k=1, momo_prt.train.shard_size=4,
            momo_prt.train.workers=1, progress=false, save_images=false]
    report: table1.md
    figures: [table1.png]
  regression_cost:
    title: "Cost of the regression against a matmul over the same bytes"
    script: benchmark_regression
    quick: ["vertices=[300]", "params=[6]", "batch=[1]", repeats=2, warmup=1, min_time=0]
    report: benchmark_regression.md
    figures: [benchmark_regression.png]
  transfer_limit:
    title: "The transfer at its limit: compression and pruning"
    script: transfer_limit
    overrides: ["momo_prt.checkpoint={runs}/train/momoprt.safetensors"]
    quick: [model=ict, "+model.identities=3", "+model.expressions=3", "study.ranks=[1]", "study.tolerances=[0.05]",
            study.faces=1, study.width=32, "study.lights=[side]", study.bake_rays=16, study.reference_rays=32,
            study.prune_samples=4, study.repeats=2]
    report: transfer_limit.md
    figures: [transfer_limit.png]
  train_benchmark:
    title: "The reconstruction benchmark's checkpoint: every component drives the regression"
    script: train
    about: >-
      The MoMo-PRT regression of the reconstruction benchmark: all 100 identity modes and 57 blendshapes drive
      it, trained on 384 shapes of the whole head (face region baked, 512-ray matrix transfer) in which every
      component varies.
    overrides: [model=ict_head, dataset=quick, bake=quick, dataset.n=384, dataset.shard_size=16,
                dataset.random_shape=100, dataset.random_expression=100, regression.params=all, compare_adam=false,
                evaluation.image_size=0, "evaluation.distances=[1.0,2.0]", evaluation.per_distance=2,
                evaluation.num_rays=1024, "evaluation.lights=[side]", evaluation.other_sigma=1.0,
                regression.progress=false, workers=2]
    quick: [dataset.n=8, dataset.k=1, dataset.shard_size=4, bake.num_rays=16, evaluation.per_distance=1,
            "evaluation.distances=[1]", evaluation.num_rays=32, progress=false, workers=1, "+model.identities=3",
            "+model.expressions=3"]
    report: report.md
    figures: [error_vs_distance.png]
  reconstruction_validation:
    title: "Reconstruction on independent targets: validation split (settings chosen here)"
    script: reconstruction
    about: >-
      Mitsuba path-traced ICT-FaceKit targets (every identity mode N(0,1), 1-4 blendshapes, whole head, random
      albedo and light, yaw +-20 / pitch +-10 degrees), fitted from the image, 68 noisy landmarks and the
      intrinsics with estimated pose: landmarks only, then local, MoMo-PRT and full PRT (re-baked) from that
      fit. Seeds 1000-1009. Chosen here (docs/reconstruction.md): the landmark stage's shape prior 0.02 (near
      the MAP weight for 1 px landmark noise) over the former 0.5, the photometric stage's expression prior
      5e-3 over the former 5e-5, and a smooth albedo basis in the fits (benchmark.fit_albedo) over none.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors",
                progress=false]
    quick: [experiment=benchmark_tiny, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png, error_maps.png]
    summary:
      "reconstruction (validation): MoMo-PRT shape RMS, mm": means.momo_prt.shape
      "reconstruction (validation): local shape RMS, mm": means.local.shape
      "reconstruction (validation): landmarks-only shape RMS, mm": means.landmarks.shape
  reconstruction_strong_prior:
    title: "Reconstruction, validation split, the landmark stage's former shape prior"
    script: reconstruction
    about: >-
      The validation run with the former defaults: the photometric stage's expression prior at 5e-5 and the
      landmark stage's shape prior at 0.5 (fit.stages.0.weights.shape),
      25 x the MAP weight for 1 px landmark noise: the landmark fit shrinks large true coefficients, and every
      photometric fit starts from it. Steps 4-6 of docs/reconstruction.md (the leads below) change this run.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.expression=5e-5,
                fit.stages.0.weights.shape=0.5,
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png, error_maps.png]
    summary:
      "reconstruction (validation, landmark prior 0.5): MoMo-PRT shape RMS, mm": means.momo_prt.shape
      "reconstruction (validation, landmark prior 0.5): landmarks-only shape RMS, mm": means.landmarks.shape
  reconstruction_landmark_prior:
    title: "Reconstruction, validation split, the landmark stage's weak shape prior"
    script: reconstruction
    about: >-
      Step 7 of docs/reconstruction.md: the former validation run (the section above) with the landmark
      stage's shape prior at 0.02 instead of 0.5, near the MAP weight for 1 px landmark noise on 68 landmarks;
      kept. The photometric stage's expression prior at its former 5e-5, no albedo basis.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.expression=5e-5,
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png, error_maps.png]
  reconstruction_ablation:
    title: "Reconstruction, validation split, before the chosen settings"
    script: reconstruction
    about: >-
      The validation run again, one change back: no silhouette antialiasing and the image loss on the fit's
      own face region instead of a mask from the target's landmarks (the settings before the validation
      study), local and MoMo-PRT only. Compared with the former validation run above (landmark prior 0.5) it
      shows what the chosen settings gave.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.expression=5e-5,
                fit.stages.0.weights.shape=0.5,
                fitter.antialias=false, benchmark.loss_pixels=model,
                "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
    summary:
      "reconstruction (validation, before the chosen settings): MoMo-PRT shape RMS, mm": means.momo_prt.shape
      "reconstruction (validation, before the chosen settings): local shape RMS, mm": means.local.shape
  reconstruction_forehead:
    title: "Reconstruction, validation split, with the forehead in the image loss"
    script: reconstruction
    about: >-
      The former validation run (landmark prior 0.5) with one change, a lead for issue #11: the face mask of
      the image loss, built from the target's landmarks, reaches 0.3 x the brow-to-chin height above the brows
      (benchmark.forehead=0.3), so the fit sees the forehead, which the shape error counts but the default
      mask (up to the brows) leaves out; local and MoMo-PRT only. Validation only: the test split has not seen
      it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.expression=5e-5,
                fit.stages.0.weights.shape=0.5,
                benchmark.forehead=0.3, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            benchmark.loss_pixels=landmarks, benchmark.forehead=0.3,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png, error_maps.png]
  reconstruction_longer:
    title: "Reconstruction, validation split, a photometric stage twice as long"
    script: reconstruction
    about: >-
      The former validation run (landmark prior 0.5) with one change, a lead for issue #11: 600 photometric
      iterations instead of 300 (the step size decays over the longer stage), because half of the MoMo-PRT
      fits of the validation runs stop at the 300-iteration cap rather than by the early-stopping test; local
      and MoMo-PRT only. Validation only: the test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.expression=5e-5,
                fit.stages.0.weights.shape=0.5,
                fit.stages.1.iterations=600, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            fit.stages.1.iterations=120, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_pyramid:
    title: "Reconstruction, validation split, a coarse-to-fine image loss"
    script: reconstruction
    about: >-
      The former validation run (landmark prior 0.5) with one change, a lead for issue #11: the image loss
      summed over a three-level image pyramid (loss.image.levels=3: 128, 64 and 32 px, equal weights), so that
      coarse shading differences pull on the shape before the pixel-level ones; local and MoMo-PRT only.
      Validation only: the test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.expression=5e-5,
                fit.stages.0.weights.shape=0.5,
                loss.image.levels=3, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, loss.image.levels=2, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_anchor:
    title: "Reconstruction, validation split, a stronger landmark anchor in the photometric stage"
    script: reconstruction
    about: >-
      The validation run with the former photometric expression prior (5e-5) and one change, a lead for issue
      #11: the landmarks weigh 1e-2 instead of 1e-4 in
      the photometric stage (fit.stages.1.weights.landmarks), so the image term can move the shape only where
      the landmarks agree; the photometric stage of the validation run adds little shape to the landmark fit
      with MoMo-PRT and makes local's worse. Local and MoMo-PRT only. Validation only: the test split has not
      seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.expression=5e-5,
                fit.stages.1.weights.landmarks=1e-2,
                "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            fit.stages.1.weights.landmarks=1e-2, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_weak_prior:
    title: "Reconstruction, validation split, a weaker shape prior in the photometric stage"
    script: reconstruction
    about: >-
      The validation run with the former photometric expression prior (5e-5) and one change, a lead for issue
      #11: the photometric stage's shape prior at 5e-6
      instead of 5e-5 (fit.stages.1.weights.shape), so that the image can move the shape further from its
      landmark start (a 10 x stronger prior made MoMo-PRT's first fits worse). Local and MoMo-PRT only.
      Validation only: the test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.expression=5e-5,
                fit.stages.1.weights.shape=5e-6,
                "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            fit.stages.1.weights.shape=5e-6, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_expression_prior:
    title: "Reconstruction, validation split, a strong expression prior in the photometric stage"
    script: reconstruction
    about: >-
      The former validation run (step 7 of docs/reconstruction.md) with one change, a lead for issue #11: the
      photometric stage's expression prior at 5e-3 instead of 5e-5 (fit.stages.1.weights.expression), so
      that blendshapes (the targets show 1-4) cannot explain shading the identity shape or the shadows
      should. It gave the lowest MoMo-PRT shape error of the leads of its time and became the default (step
      12, with full PRT), the fits without an albedo basis (benchmark.fit_albedo=null).
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.expression=5e-3,
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            fit.stages.1.weights.expression=5e-3, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png, error_maps.png]
    summary:
      "reconstruction (validation, no albedo basis): MoMo-PRT shape RMS, mm": means.momo_prt.shape
      "reconstruction (validation, no albedo basis): local shape RMS, mm": means.local.shape
  reconstruction_photometric_priors:
    title: "Reconstruction, validation split, both photometric-stage priors changed"
    script: reconstruction
    about: >-
      The two photometric-stage leads above together (fit.stages.1.weights.shape=5e-6,
      fit.stages.1.weights.expression=5e-3), a candidate for the defaults (issue #11): the expression prior
      alone gave the lower MoMo-PRT shape error and became the default. Local and MoMo-PRT only. Validation
      only: the test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.shape=5e-6,
                fit.stages.1.weights.expression=5e-3,
                "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            fit.stages.1.weights.shape=5e-6, fit.stages.1.weights.expression=5e-3,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_smooth_albedo:
    title: "Reconstruction, validation split, a smooth albedo basis in the fits"
    script: reconstruction
    about: >-
      Step 12's validation run with one change, a lead for issue #11: the fits get a smooth albedo basis on
      the face (benchmark.fit_albedo: quadratic polynomials of the position per channel, a unit coefficient
      changing the albedo by 10 % RMS), because half of the targets have a smoothly varying skin albedo that
      the embedded model's albedo cannot express, so the image term would explain it by shape. Local and
      MoMo-PRT only. It lowered MoMo-PRT's shape error and became the default (step 13: the validation run
      above has the same local and MoMo-PRT fits).
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, "benchmark.fit_albedo={degree:2,std:0.1,regions:[face]}",
                "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            "benchmark.fit_albedo={degree:1,std:0.1,regions:[face]}",
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_stronger_expression_prior:
    title: "Reconstruction, validation split, a 10 x stronger photometric expression prior"
    script: reconstruction
    about: >-
      Step 12's validation run with one change, a lead for issue #11: the photometric stage's expression
      prior at 5e-2 instead of 5e-3 (fit.stages.1.weights.expression), the next point on the axis that gave
      step 12 (100 x the former 5e-5); no albedo basis (benchmark.fit_albedo=null). Local and MoMo-PRT only.
      Not kept; the test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, fit.stages.1.weights.expression=5e-2,
                "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            fit.stages.1.weights.expression=5e-2, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_longer_albedo:
    title: "Reconstruction, validation split, a photometric stage twice as long with the albedo basis"
    script: reconstruction
    about: >-
      The validation run (step 13 of docs/reconstruction.md, the smooth albedo basis) with one change, a lead
      for issue #11: 600 photometric iterations instead of 300 (fit.stages.1.iterations; the step size decays
      over the longer stage), because 7 of its 10 fits of each model stop at the 300-iteration cap. Local and
      MoMo-PRT only. Not kept; the test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, fit.stages.1.iterations=600, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            fit.stages.1.iterations=120, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_l2_image:
    title: "Reconstruction, validation split, an L2 image loss"
    script: reconstruction
    about: >-
      The validation run (step 13) with one change, a lead for issue #11: the image loss in L2
      (loss.image.robust=l2) instead of Charbonnier at scale 0.01, which is L1-like at the fits' residuals
      (about 0.03 linear): the targets' noise is path-tracing noise below 0.5 % of white, for which L2 is
      the maximum-likelihood loss, and the closed-form light is an L2 solve. Local and MoMo-PRT only. Not
      kept; the test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, loss.image.robust=l2, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, loss.image.robust=l2, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_sharper_loss:
    title: "Reconstruction, validation split, a sharper robust image loss"
    script: reconstruction
    about: >-
      The validation run (step 13) with one change, a lead for issue #11 after the L2 loss above made both
      fits worse: the Charbonnier image loss at scale 0.003 instead of 0.01 (loss.image.scale), closer to L1,
      so that residuals the models cannot explain (eyes, teeth, the mouth interior, unmodelled albedo) weigh
      less. Local and MoMo-PRT only. Not kept; the test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, loss.image.scale=0.003, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, loss.image.scale=0.003,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_photometric_step:
    title: "Reconstruction, validation split, twice the photometric step size"
    script: reconstruction
    about: >-
      The validation run (step 13) with one change, a lead for issue #11: the photometric stage at the
      schedule's full Adam step sizes (fit.stages.1.lr_scale=1.0 instead of 0.5), since 7 of its 10 fits of
      each model stop at the 300-iteration cap. Local and MoMo-PRT only. Not kept; the test split has not
      seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, fit.stages.1.lr_scale=1.0, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, fit.stages.1.lr_scale=1.0,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_photometric_small_step:
    title: "Reconstruction, validation split, half the photometric step size"
    script: reconstruction
    about: >-
      The validation run (step 13) with one change, a lead for issue #11 after twice the step size made the
      fits worse: the photometric stage at a quarter of the schedule's Adam step sizes
      (fit.stages.1.lr_scale=0.25 instead of 0.5), a smoother descent from the landmark fit. Local and
      MoMo-PRT only. The test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, fit.stages.1.lr_scale=0.25, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, fit.stages.1.lr_scale=0.25,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_constant_light:
    title: "Reconstruction, validation split, the closed-form light as a constant per step"
    script: reconstruction
    about: >-
      The validation run (step 13) with one change, a speed knob of issue #16 checked for issue #11: the
      closed-form light solved without autograd (fitter.illumination.differentiable=false), so the image
      loss's gradient ignores how the light follows the shape (exact for an L2 loss only); it saves the
      solve's backward. Local and MoMo-PRT only. Not kept: it costs shape; the test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, fitter.illumination.differentiable=false,
                "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, fitter.illumination.differentiable=false,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_transfer_rank32:
    title: "Reconstruction, validation split, MoMo-PRT with a rank-32 regression"
    script: reconstruction
    about: >-
      The validation run (step 13) with one change, a speed knob of issue #16 checked for issue #11: MoMo-PRT
      fits with the all-component regression (157 drivers, a 482 MB basis streamed twice per iteration)
      compressed to 32 shared transfer modes (benchmark.transfer_rank=32); its transfer error at the true
      shape is recomputed. The local fits are those of step 13 (same settings). The test split has not
      seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=32, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, benchmark.transfer_rank=1,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_transfer_rank16:
    title: "Reconstruction, validation split, MoMo-PRT with a rank-16 regression"
    script: reconstruction
    about: >-
      The validation run of step 14i with the regression compressed further, to 16 shared transfer modes
      (benchmark.transfer_rank=16): the next point of the knob's time against error. Local and MoMo-PRT only;
      the local fits are those of step 13. The test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=16, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, benchmark.transfer_rank=1,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_fit64:
    title: "Reconstruction, validation split, fits at 64 px"
    script: reconstruction
    about: >-
      The validation run of step 14j with the fits at half the targets' resolution (benchmark.fit_width=64:
      the 128 px targets box-filtered down, a quarter of the pixels), a speed knob of issue #16. Local and
      MoMo-PRT only. The test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.fit_width=64, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, benchmark.fit_width=32,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_weaker_shape_prior:
    title: "Reconstruction, validation split, a weaker photometric shape prior at the current defaults"
    script: reconstruction
    about: >-
      The validation run of step 14j with one change, a lead for issue #11: the photometric stage's shape
      prior at 5e-6 instead of 5e-5 (fit.stages.1.weights.shape), which step 9 tried before the strong
      expression prior, the albedo basis and the compressed regression. Local and MoMo-PRT only. The test
      split has not seen it.
    overrides: [experiment=benchmark_ict, fit.stages.1.weights.shape=5e-6, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, fit.stages.1.weights.shape=5e-6,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_from_truth:
    title: "Reconstruction, validation split, fits started at the truth (an oracle diagnostic)"
    script: reconstruction
    about: >-
      The validation run of step 14j with the photometric fits started from the true shape, expression and
      pose instead of the landmark fit (benchmark.init=truth), a diagnostic for issue #11: how far from the
      truth each model's objective lets a fit drift shows whether the shape error comes from the objective
      (its minimum is far from the truth) or from the optimiser's path from the landmark fit. Local and
      MoMo-PRT only; not a protocol a user can run. The test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.init=truth, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, benchmark.init=truth, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_photometric_restart:
    title: "Reconstruction, validation split, the photometric stage run twice (a warm restart)"
    script: reconstruction
    about: >-
      The validation run of step 14j with one change, a lead for issue #11 after step 15 found the fits
      ending short of better minima near the truth: a second photometric stage (300 iterations, the same
      weights and step size) after the first, so Adam's moments and the decaying step size start again from
      where the first stage ended (a warm restart), unlike step 14a's one longer stage. Local and MoMo-PRT
      only. The test split has not seen it.
    overrides: [experiment=benchmark_ict, "fit.stages=[{name:landmarks,iterations:150,optimise:[rotation,translation,shape,expression],weights:{image:0.0,landmarks:1.0,shape:0.02,expression:0.5,color:0.0}},{name:photometric,iterations:300,optimise:[rotation,translation,shape,expression,color,light],lr_scale:0.5,weights:{image:1.0,landmarks:1.0e-4,shape:5.0e-5,expression:5.0e-3,color:5.0e-5}},{name:photometric_restart,iterations:300,optimise:[rotation,translation,shape,expression,color,light],lr_scale:0.5,weights:{image:1.0,landmarks:1.0e-4,shape:5.0e-5,expression:5.0e-3,color:5.0e-5}}]",
                "benchmark.methods=[local,momo_prt]", "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors",
                progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, momo_prt.checkpoint=null,
            "fit.stages=[{name:landmarks,iterations:30,optimise:[rotation,translation,shape,expression],weights:{image:0.0,landmarks:1.0,shape:0.5,expression:0.5,color:0.0}},{name:photometric,iterations:30,optimise:[rotation,translation,shape,expression,color,light],lr_scale:0.5},{name:photometric_restart,iterations:30,optimise:[rotation,translation,shape,expression,color,light],lr_scale:0.5}]"]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_rerun:
    title: "Reconstruction, validation split, step 14j refitted from scratch (the fits' sensitivity to rounding)"
    script: reconstruction
    about: >-
      The validation run of step 14j (the current defaults) refitted from scratch, landmark fits included,
      with code whose landmark steps evaluate the 68 landmark vertices alone (issue #16): the same
      arithmetic in another order, so the landmark fits differ from step 14j's by float rounding and
      nothing else (their mean shape error is the same to the digits shown). The per-target changes against step 14j are the noise
      floor of a comparison of two validation runs. Local and MoMo-PRT only. The test split has not seen it.
    overrides: [experiment=benchmark_ict, "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_albedo_degree3:
    title: "Reconstruction, validation split, a cubic albedo basis"
    script: reconstruction
    about: >-
      The validation run (step 13) with one change, a lead for issue #11: the fits' smooth albedo basis of
      degree 3 instead of 2 (benchmark.fit_albedo.degree; 60 colour coefficients instead of 27), since the
      targets' albedo fields have wavelengths down to 60 mm, finer than a quadratic over the face. Local
      and MoMo-PRT only. The test split has not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, "benchmark.fit_albedo={degree:3,std:0.1,regions:[face]}",
                "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            "benchmark.fit_albedo={degree:3,std:0.1,regions:[face]}", momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_lbfgs:
    title: "Reconstruction, validation split, an L-BFGS photometric stage"
    script: reconstruction
    about: >-
      The validation run (step 13) with one change, the optimiser knob of issues #11 and #16: the
      photometric stage run by L-BFGS (fit.stages.1.optimizer=lbfgs; up to 4 evaluations per step, strong
      Wolfe line search) for 100 steps instead of Adam for 300, the landmark stage still Adam, since steps
      14a and 14d showed the fits ending where Adam's descent takes them. Local and MoMo-PRT only; its fit
      times are the knob's speed, its shape and image errors the knob's cost. Not kept; the test split has
      not seen it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, fit.stages.1.optimizer=lbfgs, fit.stages.1.iterations=100,
                "benchmark.methods=[local,momo_prt]",
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1, fit.stages.1.optimizer=lbfgs,
            fit.stages.1.iterations=20, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
  reconstruction_test:
    title: "Reconstruction on independent targets: test split (final numbers)"
    script: reconstruction
    about: >-
      The same protocol and settings on the test split (seeds 2000-2029), used for nothing but these numbers;
      full PRT on the first 10 targets. Its fifth run: the settings of step 14j (MoMo-PRT with the regression
      compressed to rank 16); the landmark, local and full-PRT fits are those of the third (step 13).
    overrides: [experiment=benchmark_ict, benchmark.split=test,
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.split=test, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png, error_maps.png]
    summary:
      "reconstruction (test): MoMo-PRT shape RMS, mm": means.momo_prt.shape
      "reconstruction (test): local shape RMS, mm": means.local.shape
      "reconstruction (test): mean-shape baseline, mm": means.mean_shape.shape
      "reconstruction (test): MoMo-PRT vs local shape, one-sided Wilcoxon p": tests.momo_prt_vs_local:shape.p_less
      "reconstruction (test): MoMo-PRT vs local shape, relative change of the means (goal -0.15)": tests.momo_prt_vs_local:shape.relative_change_of_means
      "reconstruction (test): MoMo-PRT shape / mean-shape baseline (goal 0.55)": goals.momo_prt_shape_relative_to_mean_shape
      "reconstruction (test, size aligned): MoMo-PRT vs local shape, relative change of the means": tests.momo_prt_vs_local:shape_similarity.relative_change_of_means
      "reconstruction (test, size aligned): MoMo-PRT shape / mean-shape baseline": goals.momo_prt_similarity_relative_to_mean_shape
  reconstruction_test_rank32:
    title: "Reconstruction, test split, the rank-32 regression"
    script: reconstruction
    about: >-
      The test split's fourth run, with the settings of step 14i of docs/reconstruction.md (MoMo-PRT with the
      regression compressed to rank 32), kept because the test split was run with them before step 14j
      compressed it to rank 16; nothing was chosen on it. Its landmark, local and full-PRT fits are those of
      the third run (step 13).
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=32, benchmark.split=test,
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.split=test, benchmark.num_targets=1, benchmark.transfer_rank=1,
            momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
    summary:
      "reconstruction (test, rank-32 regression): MoMo-PRT shape RMS, mm": means.momo_prt.shape
  reconstruction_test_uncompressed:
    title: "Reconstruction, test split, the uncompressed regression"
    script: reconstruction
    about: >-
      The test split's third run, with the settings of step 13 of docs/reconstruction.md (MoMo-PRT with the
      all-component regression as loaded, benchmark.transfer_rank=null), kept because the test split was run
      with them before step 14i compressed the regression; nothing was chosen on it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.split=test,
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.split=test, benchmark.num_targets=1, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
    summary:
      "reconstruction (test, uncompressed regression): MoMo-PRT shape RMS, mm": means.momo_prt.shape
      "reconstruction (test, uncompressed regression): local shape RMS, mm": means.local.shape
  reconstruction_test_no_albedo:
    title: "Reconstruction, test split, without the albedo basis"
    script: reconstruction
    about: >-
      The test split's second run, with the settings of step 12 of docs/reconstruction.md (no albedo basis in
      the fits, benchmark.fit_albedo=null), kept because the test split was run with them before step 13
      added the basis; nothing was chosen on it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, benchmark.split=test,
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            benchmark.split=test, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png, error_maps.png]
    summary:
      "reconstruction (test, no albedo basis): MoMo-PRT shape RMS, mm": means.momo_prt.shape
      "reconstruction (test, no albedo basis): local shape RMS, mm": means.local.shape
      "reconstruction (test, no albedo basis): MoMo-PRT vs local shape, relative change of the means": tests.momo_prt_vs_local:shape.relative_change_of_means
  reconstruction_test_former:
    title: "Reconstruction, test split, the former photometric expression prior"
    script: reconstruction
    about: >-
      The test split's first run, with the settings of step 7 of docs/reconstruction.md (the photometric
      stage's expression prior at its former 5e-5, no albedo basis), kept because the test split was run with
      them before steps 12 and 13 changed them; nothing was chosen on it.
    overrides: [experiment=benchmark_ict, benchmark.transfer_rank=null, benchmark.fit_albedo=null, benchmark.split=test,
                fit.stages.1.weights.expression=5e-5,
                "momo_prt.checkpoint={runs}/train_benchmark/momoprt.safetensors", progress=false]
    quick: [experiment=benchmark_tiny, benchmark.num_targets=1,
            benchmark.split=test, momo_prt.checkpoint=null]
    report: benchmark.md
    figures: [shape_scatter.png]
    summary:
      "reconstruction (test, former expression prior): MoMo-PRT shape RMS, mm": means.momo_prt.shape
      "reconstruction (test, former expression prior): local shape RMS, mm": means.local.shape
  same_renderer_ict:
    title: "Same-renderer Table 2 (favourable protocol, for reference only)"
    script: reconstruction
    about: >-
      The paper's Table 2 as first reproduced here: targets from our own full-PRT renderer, true pose held
      fixed, exact landmarks. Not an independent test; kept as a labelled row.
    overrides: [experiment=same_renderer_ict, progress=false]
    quick: [model=synthetic, model.resolution=24, same_renderer.num_faces=1, same_renderer.width=24, fit=fast,
            same_renderer.target_bake.num_rays=8, same_renderer.save_images=false,
            momo_prt.train.bake.num_rays=8, momo_prt.train.dataset.n=4, momo_prt.train.dataset.k=1,
            momo_prt.train.dataset.shard_size=2, "momo_prt.train.evaluation.distances=[1]",
            momo_prt.train.evaluation.per_distance=1, momo_prt.train.evaluation.num_rays=8,
            momo_prt.train.params=all]
    report: table2.md
    figures: [paired_errors.png]
  benchmark_render:
    title: "Rasterizer against embree's primary rays"
    script: benchmark_render
    quick: ["meshes=[synthetic]", "resolutions=[32]", "threads=[1]", repeats=1, "cull_backfaces=[true]",
            "transfer.kinds=[vector]"]
    report: benchmark_render.md
  astronaut:
    title: "A photograph: the astronaut fitted from detected landmarks"
    script: fit
    about: >-
      skimage's astronaut portrait, 68 landmarks detected by dlib ([photo] extra), fitted with the local model
      and MoMo-PRT (the main job's checkpoint); layers and the de-lit albedo of each fit.
    overrides: [experiment=astronaut, target.landmarks=null, "momo_prt.checkpoint={runs}/train/momoprt.safetensors",
                progress=false]
    quick: [width=32, fit=fast, layers.ao_rays=8, layers.texture_size=32, "shadings=[local]"]
    report: null
    figures: [comparison.png, layers.png]
  benchmark_fit:
    title: "The real fitting step and the whole fit"
    script: benchmark_fit
    overrides: ["momo_prt.checkpoint={runs}/train/momoprt.safetensors", progress=false]
    quick: [width=32, iterations=2, warmup=1, whole_fit=false, momo_prt.checkpoint=null, stand_in.num_rays=8,
            "stand_in.params=shape:0-1", model=synthetic, model.resolution=24, batch=2]
    report: fit_speed.md
    summary:
      "fitting iteration, MoMo-PRT, 256 px (ms)": iteration_ms/momo_prt
      "whole default fit, MoMo-PRT, 256 px (s)": fit_seconds/momo_prt
      "whole default fit, MoMo-PRT, memory added (MB, a lower bound: freed memory is reused)": fit_memory_mb/momo_prt
      "8 MoMo-PRT fits in one batch: throughput gain over one by one (x)": batch_throughput/momo_prt
  albedo_study:
    title: "De-lit albedo on targets with a known albedo"
    script: albedo
    about: >-
      ICT-FaceKit targets with a known smoothly varying albedo, fully baked (the AO is the shadow reference),
      de-lit with the local model, MoMo-PRT (the main job's checkpoint) and full PRT, with the true geometry
      and light (oracle) and from a fit: the albedo error and how much of the shadow is left in it.
    overrides: ["momo_prt.checkpoint={runs}/train/momoprt.safetensors", progress=false]
    quick: [model=synthetic, model.resolution=16, num_targets=1, width=32, target_rays=16, "modes=[oracle]",
            "shadings=[local,full_prt]", momo_prt.checkpoint=null]
    report: albedo_study.md
    figures: [albedo_study.png]
