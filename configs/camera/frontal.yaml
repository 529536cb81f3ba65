# momoprt_torch.rendering.face_camera arguments: a camera on the model's +z axis looking at the face.
distance: 600.0           # mm from the target
field_of_view_mm: 260.0   # extent at the target spanned by the smaller image side
fov_degrees: null         # alternatively the angle spanned by the smaller side
yaw_degrees: 0.0
pitch_degrees: 0.0
orthographic: false
target: null              # null = centre of the shape's bounding box
