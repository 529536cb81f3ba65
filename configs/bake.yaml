# Bake a MoMo-PRT training set: n shapes of the model, each ray traced with embree ("full PRT"),
# written as resumable safetensors shards (see momoprt_torch/prt/dataset.py for the format).
#
#   python scripts/bake.py                                   # ICT-FaceKit (model=ict), default settings
#   python scripts/bake.py vertex_regions=[face] bake=accurate
#   python scripts/bake.py model=synthetic dataset=tiny bake=fast                       # synthetic head, smoke test
#   python scripts/bake.py -m worker.index=0,1 worker.count=2 hydra/launcher=joblib      # 2 local jobs
#   python scripts/bake.py -m 'worker.index=range(16)' worker.count=16 workers=8 \
#       hydra/launcher=submitit_slurm hydra.launcher.partition=cpu hydra.launcher.cpus_per_task=8
#
# Every job bakes the shards i with i % worker.count == worker.index into the same folder; a killed job
# resumes where it stopped; the job that completes the set verifies every shard.
defaults:
  - _self_
  - hydra: default
  - paths: default
  - model: ict
  - bake: default
  - dataset: default

# Output folder of the set; null: ${paths.cache_dir}/<model name>-<model hash>-<settings hash>
# (relative paths are taken from the launch directory, so all jobs of a multirun agree).
out_dir: null
# Bake only the vertices of these model regions (e.g. [face]); null = all vertices. Every triangle still
# casts shadows.
vertex_regions: null
# This job's share of the shards.
worker:
  index: 0
  count: 1
# Processes per job for the ray casting (0 = all cores of the job).
workers: 1
progress: true
# Verify every shard (settings, shapes, checksums) once the set is complete.
verify: true

# scripts/benchmark_bake.py (same config): throughput vs raw embree, 1 -> N process scaling, error vs rays.
benchmark:
  kinds: [vector, matrix]
  num_rays: ${bake.num_rays}
  repeats: 3
  scaling_workers: 2
  wait_idle: 0        # seconds each scaling repeat may wait for an idle machine (shared machines)
  convergence: true   # false: timings only
  ray_counts: [128, 256, 512, 1024, 2048, 4096]
  reference_rays: 32768
