# ICT-FaceKit (USC ICT, MIT license), the default model. path: null loads the copy shipped with the
# package (all 100 identity modes and 57 expressions); a folder (FaceXModel/, or the compact
# ict_facekit_vertices.npz re-encoding) loads a user's copy. Centimetres on disk, millimetres here.
_target_: momoprt_torch.load_model
name_or_path: ict
path: ${oc.env:MOMOPRT_ICT_PATH,null}
# Regions kept for shading (see momoprt_torch/morphable/ict.py for all names).
regions: [face, head_and_neck, eye_socket_left, eye_socket_right, eyeball_left, eyeball_right]
dtype: float32
