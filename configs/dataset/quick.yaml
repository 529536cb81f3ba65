# A small set (the main job, scripts/train.py, uses dataset=faces), sized for minutes on 2 cores: 128 shapes
# (the 64 corners of the +/-2 sigma cube of 3 shape + 3 expression components, then 64 random ones).
defaults:
  - default
  - _self_
n: 128
shard_size: 16
