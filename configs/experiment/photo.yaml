# @package _global_
# primary: fit
# Fitting settings for portrait photographs (any image, a folder, detected or given landmarks): a portrait
# lens, the skin without forehead and hair in the image loss, plausible coefficients, and a landmark stage
# before the photometric one. experiment=astronaut adds the astronaut target to these.
#
#   python scripts/fit.py experiment=photo target.image=face.jpg [momo_prt.checkpoint=...]
#   python scripts/fit.py experiment=photo target.images='photos/*.jpg'
shadings: [local, momo_prt]
width: 256
camera:
  fov_degrees: 15.0    # a portrait lens; the head's distance follows from the landmarks' scale
fitter:
  image_regions: [narrow_face]   # skin without forehead / hair
  coefficient_bound: 3.0         # a real face is not a model sample: keep the coefficients plausible
fit:
  stages:
    - name: landmarks
      iterations: 150
      optimise: [rotation, translation, shape, expression]
      # detected landmarks are off by pixels, not 1 px: the shape keeps the strong prior (default: 0.02)
      weights: {image: 0.0, landmarks: 1.0, shape: 0.5, expression: 0.5, color: 0.0}
    - name: photometric
      iterations: 300
      optimise: [rotation, translation, shape, expression, color, light]
      lr_scale: 0.5
      weights: {image: 1.0, landmarks: 1.0e-3, shape: 2.0e-4, expression: 2.0e-4, color: 2.0e-4}
