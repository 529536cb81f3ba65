# The schedule of the Table 2 experiment: the fit starts at the known pose (paper Sec. 3.3: "properly
# initialized at the right face pose to focus on actual face reconstruction"), which stays fixed, and
# fits shape, expression and colour to the image with weak priors (the targets are model samples).
# It extends fit=default: the schedule presets default and fast are momoprt_torch.fitting.Schedule.default()
# / .fast(), stored as options of this group by momoprt_torch.config_store (their values, with what each
# option means, in the Schedule and Stage docstrings; `python scripts/fit.py --cfg job` prints them).
defaults:
  - default
  - _self_
stages:
  - name: photometric
    iterations: 300
    optimise: [shape, expression, color, light]
    lr_scale: 1.0      # the README's ICT-FaceKit numbers used 0.5 (fit.stages.0.lr_scale=0.5)
    weights: {image: 1.0, landmarks: 1.0e-4, shape: 2.0e-5, expression: 2.0e-5, color: 2.0e-5}
