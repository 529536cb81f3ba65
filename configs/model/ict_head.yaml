# ICT-FaceKit, the whole opaque head: skin, eye sockets and eyeballs, and the mouth interior (mouth socket,
# gums and tongue, teeth) that an open mouth shows and that shadows the lips and chin. Only ICT's
# alpha-blended cards (eyelashes, eye_blend, eye_occlusion, lacrimal_fluid) are left out: they would cast
# wrong shadows. The reconstruction benchmark renders its targets and fits with this geometry.
defaults:
  - ict
  - _self_
regions: [face, head_and_neck, mouth_socket, eye_socket_left, eye_socket_right, gums_and_tongue, teeth,
          eyeball_left, eyeball_right]
