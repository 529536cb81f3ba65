# The main job's default set (python scripts/train.py), sized for minutes on 2 cores: 128 shapes (the 64
# corners of the +/-2 sigma cube of 3 shape + 3 expression components, then 64 random ones).
defaults:
  - default
  - _self_
n: 128
shard_size: 16
