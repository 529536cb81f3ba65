# Against the path tracer a user would otherwise pick: one shadowed face rendered by Mitsuba 3 (CPU LLVM
# variant, `direct` integrator: direct light only, emitter + BSDF sampling with MIS, env map from the SH
# light) at several spp, by MoMo-PRT, by full PRT at several ray counts and by the local model, all with
# the same camera and light. Time per frame against error (ground truth: Mitsuba at reference_spp).
# Writes pathtracer.csv/.md/.json/.png, metrics.json, comparison.png, difference.png and images/ to the
# Hydra run dir. Mitsuba is optional: pip install "momoprt-torch[mitsuba]" and apt install libllvm19
# (DRJIT_LIBLLVM_PATH is pointed at libLLVM-19/18/17 when unset).
#
#   python scripts/mitsuba_compare.py                                  # synthetic head (= experiment=mitsuba_synthetic)
#   python scripts/mitsuba_compare.py experiment=mitsuba_ict           # ICT-FaceKit
#   python scripts/mitsuba_compare.py mitsuba.threads=2 width=128 mitsuba.reference_spp=1024
#   python scripts/mitsuba_compare.py light.name=side negative=clamp   # the side preset, clamped at 0
# full_prt, mitsuba and timing: the dataclasses FullPRTSweepSettings, MitsubaSettings and FrameTimingSettings
# of momoprt_torch.experiments.mitsuba_compare hold their options, defaults and meanings (ConfigStore schemas
# mitsuba_compare/*; `python scripts/mitsuba_compare.py --cfg job` prints them).
defaults:
  - momo_prt/source@momo_prt: default       # momo_prt.checkpoint, or momo_prt.train (in-process training)
  - bake@momo_prt.train.bake: quick
  - camera: frontal                         # momoprt_torch.rendering.face_camera options (target: the face)
  - mitsuba_compare/full_prt@full_prt: default   # a bake of the exact shape per frame, at several ray counts
  - mitsuba_compare/mitsuba@mitsuba: default     # spp, reference_spp, threads, variant, env map, sampling
  - mitsuba_compare/timing@timing: default       # repeats, budget_s, clock
  - _self_
  - hydra: default
  - paths: default
  - model: ict
  - experiment: null

threads: 1            # torch intra-op threads (1 is fastest on a busy 2-core box)
bands: 3
width: 256            # square images
# The light, in model space. `lobe` (momoprt_torch.rendering.mitsuba.lobe_light) is non-negative and
# exactly band-limited, so Mitsuba's env map and the SH renderers see the same light; any
# momoprt_torch.sh.light_preset name works too (side/directional go negative: set `negative`).
light:
  _target_: momoprt_torch.rendering.mitsuba.comparison_light
  name: lobe
  bands: ${bands}
negative: error       # error | clamp (SH side shaded with the projection of the clamped map) | allow
face:                 # momoprt_torch.experiments.mitsuba_compare.face_coefficients
  seed: 0
  sigma: 1.0          # 0 = the mean face
  num_shape: null     # only the first n shape / expression components (null = all)
  num_expression: null
  color_sigma: null
regions: [face]       # baked / regressed vertices; the error is over their pixels
momo_prt:
  # without a checkpoint a small regression is trained in-process (momo_prt/source, bakes of the bake/
  # group, cached under paths.cache_dir): 128 shapes varying every coefficient; all coefficients drive it,
  # as the synthetic head's shadows depend on more than the paper's first 3 shape + 3 expression ones.
  train:
    regions: ${regions}
    bake: {bands: "${bands}"}
    dataset: {n: 128}
progress: true
