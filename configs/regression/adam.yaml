# MoMo-PRT training by mini-batch Adam over the same module (for comparison with the ridge solve);
# the shards are streamed again every epoch. Same call and driving coefficients as regression/ridge.yaml
# (inherited from it; the ridge-only keys are ignored by the Adam fit).
defaults:
  - ridge
  - _self_
method: adam
adam:
  epochs: 30
  lr: 0.1
  final_lr_ratio: 0.01
  batch_size: 32
  weight_decay: 0.0
  seed: 0
  eval_every: 0
