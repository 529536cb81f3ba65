# Speed against error across the whole pipeline (issue 7, item 3): every knob varied from one baseline,
# timed (medians, round robin) and scored against ONE ground truth on the same held-out shapes.
#
#   python scripts/pareto.py experiment=pareto_synthetic      # ~15 min on 2 shared cores from an empty cache
#   python scripts/pareto.py experiment=pareto_ict            # ICT-FaceKit face region
#   python scripts/pareto.py knobs.resolutions=[128,256] recommend.frame_budget_ms=50
#
# Writes pareto.csv, pareto.md, pareto.png, recommendations.md and metrics.json to the Hydra run dir.
#
# The sections baseline, training, ground_truth, evaluation, camera, knobs, timing and recommend, with their
# defaults and what each option means, are the sections of momoprt_torch.experiments.pareto.ParetoSettings
# (stored as the schemas pareto/<section>; `python scripts/pareto.py --cfg job` prints them all). A value set here, in an
# experiment preset or on the command line is checked against its type; a misspelt key fails.
# Further training-set options of prt.bake_training_set go under training.options.
defaults:
  - pareto/baseline@baseline: default
  - pareto/training@training: default
  - pareto/ground_truth@ground_truth: default
  - pareto/evaluation@evaluation: default
  - pareto/camera@camera: default
  - pareto/knobs@knobs: default
  - pareto/timing@timing: default
  - pareto/recommend@recommend: default
  - _self_
  - hydra: default
  - paths: default
  - model: ict
  - experiment: null

threads: 1            # torch intra-op threads (1: the timings; two threads stall on a shared 2-core box)
workers: 2            # ray-casting processes for training sets and the ground truth (timed bakes use one)
progress: true
regions: [face]       # baked and regressed vertices; errors count the pixels of these triangles only
