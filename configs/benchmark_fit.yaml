# The real fitting step (momoprt_torch.experiments.benchmark_fit.benchmark_fit_step): the default photometric
# iteration timed as fit runs it, stage by stage, and the whole default fit, local beside MoMo-PRT, on a
# 256 x 256 ICT-FaceKit target. The model, fitter options and schedule are those of fit.yaml (composed
# below), so the benchmark times what users run.
#
#   python scripts/benchmark_fit.py
#   python scripts/benchmark_fit.py momo_prt.checkpoint=outputs/train/<date_time>/momoprt.safetensors
#
# Writes fit_speed.{json,md} and metrics.json to the Hydra run dir: per-iteration and whole-fit times, the
# memory a fit adds, and the throughput of a batch of fits.
defaults:
  - fit
  - regression: ridge   # its params: the default drivers (one source)
  - _self_

width: 256
iterations: 20         # timed photometric iterations, after warmup
warmup: 3
shadings: [local, momo_prt]
whole_fit: true        # also the whole default fit (landmark stage, photometric stage with early stopping)
batch: 8               # also this many targets fitted in one batch against one by one (0: skip)
threads: 1
momo_prt:
  checkpoint: null     # null: a stand-in of the default drivers' size (timing depends on sizes, not weights)
stand_in:              # the stand-in regression without a checkpoint
  params: ${regression.params}
  num_rays: 64
