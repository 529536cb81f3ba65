# MoMo-PRT training by mini-batch Adam over the same module (for comparison with the ridge solve);
# the shards are streamed again every epoch. Same call as regression/ridge.yaml.
_target_: momoprt_torch.regression.fit_from_training_set
_partial_: true
_convert_: all
method: adam
params: "shape:0-2,expression:0-2"
kind: null
holdout_fraction: 0.2
holdout_shards: null
adam:
  epochs: 30
  lr: 0.1
  final_lr_ratio: 0.01
  batch_size: 32
  weight_decay: 0.0
  seed: 0
  eval_every: 0
dtype: float32
device: cpu
progress: true
