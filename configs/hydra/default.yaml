# Shared Hydra settings: every run writes only under outputs/ (relative to the working directory).
run:
  dir: ${paths.output_root}/${hydra.job.name}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: ${paths.output_root}/multirun/${hydra.job.name}/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
callbacks:
  # job_status.json in every run dir (running / completed / failed + traceback), read by scripts/collect.py
  job_status:
    _target_: momoprt_torch.experiments.collect.JobStatusCallback
