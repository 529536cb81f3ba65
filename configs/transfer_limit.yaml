# The transfer at its limit (momoprt_torch.experiments.transfer_limit): time against error of a compressed
# (rank) and pruned (tolerance) MoMo-PRT regression, beside the local model's frame and an embree bake.
#
#   python scripts/train.py regression.params=all ...            # an all-component checkpoint first
#   python scripts/transfer_limit.py momo_prt.checkpoint=outputs/train/<date>/momoprt.safetensors
#
# Writes transfer_limit.{json,md,png} and metrics.json to the Hydra run dir.
defaults:
  - _self_
  - hydra: default
  - paths: default
  - model: ict

momo_prt:
  checkpoint: ???      # a matrix TransferRegression .safetensors of this model
study:
  _target_: momoprt_torch.experiments.transfer_limit.TransferLimitSettings
  ranks: [4, 8, 16, 32]
  tolerances: [0.005, 0.01, 0.02, 0.05]
  prune_samples: 64    # faces (seeded apart from the evaluation faces) the pruning deviation is measured on
  reference_rays: 512  # full-PRT bakes of the evaluation faces
  faces: 4             # held-out faces (every component varying) for the image errors
  seed: 100
  width: 256
  lights: [side, ambient]
  bake_rays: 128       # rays of the embree bake that meets the 1 % goal on the ICT face (Table 1)
  repeats: 15
  goals: {regression_ms: 2.0, error_percent: 0.05, frame_ratio: 1.15, bake_ratio: 500.0}
