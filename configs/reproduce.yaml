# Regenerate every published result (momoprt_torch.experiments.reproduce): run each experiment below as its
# own script, then write docs/results.md, docs/figures/ and the README's results block from the runs.
#
#   python scripts/reproduce.py                     # everything (hours); resumes: finished runs are kept
#   python scripts/reproduce.py only=[table1_ict]   # one experiment again (the documents are rewritten whole)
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
      "main job: MoMo-PRT image error within 2 sigma, side light (% of white)": error_within_2sigma.momo_prt_image/side
      "main job: local model, side light": error_within_2sigma.local_image/side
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
      "Fig. 3 (paper's setting): MoMo-PRT image error within 2 sigma, side": error_within_2sigma.momo_prt_image/side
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
