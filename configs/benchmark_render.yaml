# Rasterizer / renderer speed against embree's primary rays on the same camera (not a test).
#   python scripts/benchmark_render.py                      # ICT-FaceKit + synthetic, 256 and 512
#   python scripts/benchmark_render.py resolutions=[256] repeats=5 threads=[1,2]
defaults:
  - _self_
  - hydra: default
  - paths: default

meshes: [ict, synthetic]
ict_path: ${oc.env:MOMOPRT_ICT_PATH,null}   # null: the ICT-FaceKit model shipped with the package
resolutions: [256, 512]
threads: [1, 2]                 # torch intra-op threads; embree traces on one thread (embreex)
repeats: 15                     # timed runs per figure (median reported), after 2 warm-ups
transfer:
  params: 6                     # P driving coefficients (the paper's 3 shape + 3 expression)
  kinds: [vector, matrix]
  checkpoint: null              # optional trained TransferRegression; default a random one of that size
cull_backfaces: [false, true]
