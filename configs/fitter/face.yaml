# The fitter of a face image: the image loss and the closed-form light see only the model's face region
# (the other options at the defaults of momoprt_torch.fitting.FitterOptions, the `default` option).
defaults:
  - default
  - _self_
image_regions: [face]   # model regions whose pixels enter the image loss and the light solve
