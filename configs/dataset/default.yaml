# Training shapes (momoprt_torch.prt.training_coefficients), as in the paper: the hypercube corners at
# +/- corner_sigma of the first k shape and k expression components (k = 3: 64 corners; blendshape
# models such as ICT use the ends of the weight range, expression_corners, instead), then random shapes
# (Gaussian, or uniform inside the cube) up to n.
n: 600
k: 3
seed: 0
shard_size: 8
k_shape: null            # override k for the shape part
k_expression: null       # override k for the expression part
corner_sigma: 2.0
expression_corners: null # blendshape corner values; null = the model's expression_range
random_shape: 10         # components varied by the random samples (null = k)
random_expression: 10
gaussian_sigma: 1.0
uniform_fraction: 0.5    # share of random samples drawn uniformly inside the cube
active_expressions: null # random samples move only this many expression components (null = all at once)
faces_fraction: 0.0      # share of random samples drawn as faces as they occur (every component varies)
faces_sigma: [0.0, 2.0]  # their distance (sigma), uniform in this range
