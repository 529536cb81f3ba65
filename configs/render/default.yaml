# Renderer settings (momoprt_torch.rendering.render).
width: 256
height: null          # null = width
per_pixel: true       # interpolate normals/transfer and shade per pixel (the paper); false = Gouraud
antialias: false      # analytic silhouette antialiasing (outline gradients)
cull_backfaces: false
background: [0.0, 0.0, 0.0]   # linear RGB
# The shading mode for consumers that render one mode (e.g. fitting: local | momo_prt | full_prt);
# scripts/render.py renders every mode listed in its `modes`.
shading: momo_prt
