# Gather every run of a sweep (or several run dirs, or a whole outputs/ tree) into one table: runs.csv
# (every run, every metric), runs.md (status, swept parameters, chosen metrics, and what is missing or
# failed), <metric>_vs_<x>.png plots, and metrics.json (the counts), in this job's run dir. A partial or
# failed sweep is reported (exit status 0) with a warning listing the runs that are not ok.
#
#   python scripts/collect.py root=outputs/multirun/train/<date>
#   python scripts/collect.py root=outputs/multirun/train/<date> x=dataset.n \
#       'metrics=[error_within_2sigma.momo_prt/side,error_within_2sigma.local/side]'
#   python scripts/collect.py 'root=[outputs/multirun/fit/<date1>,outputs/multirun/fit/<date2>]' job=fit
#   python scripts/collect.py                              # everything under outputs/ (this job's own dir is skipped)
defaults:
  - _self_
  - hydra: default
  - paths: default

root: ${paths.output_root}   # a multirun dir, a run dir, a folder of them, or a list; default: all of outputs/
metrics: null        # metric columns of runs.md and the plots: keys or globs (error_within_2sigma.*); null: errors / RMS / losses
x: null              # x axis of the plots: a swept parameter or a metric key; null: the first numeric swept parameter
job: null            # keep only runs of this Hydra job name (train, fit, reconstruction, ...)
max_list: 16         # metric lists up to this length get one column per element, longer ones len/mean/min/max
metrics_files: [metrics.json, bake_metrics.json, "{job}.json"]   # the first present in a run dir is read ({job}: the job name)
