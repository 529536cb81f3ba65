"""Differentiable CPU rendering: cameras, rasterization, interpolation, antialiasing and PRT shading.

The pipeline is ``camera -> rasterize -> interpolate -> shade -> (antialias) -> image``:

* :class:`Camera` (OpenCV pinhole or orthographic, batched, differentiable), :func:`face_camera`,
  :func:`look_at`, head pose with :meth:`Camera.with_pose` / :func:`apply_pose`;
* :func:`rasterize` -> :class:`Fragments` (triangle id, perspective-correct barycentrics, depth);
  :func:`rasterize_reference` is the slow obvious version it is tested against;
* :func:`interpolate` vertex attributes; :func:`antialias` silhouettes;
* shading (:mod:`.shading`): local SH, vector / matrix PRT transfer;
* :func:`render` and :class:`Renderer` compose everything;
* path-traced references behind one interface (:func:`path_traced_scene`, :class:`PathTracedScene`;
  the optional Mitsuba 3 backend in :mod:`.mitsuba`).
"""

from .antialias import antialias, edge_neighbours
from .camera import Camera, apply_pose, face_camera, framing_camera, look_at, pose_matrix
from .interpolation import interpolate, interpolate_pixels, interpolate_rows, scatter_pixels
from .path_tracing import BACKENDS, PathTracedScene, backend_available, path_traced_scene
from .rasterizer import SUBPIXEL_BITS, Fragments, pixel_barycentrics, rasterize, rasterize_triangle_ids
from .reference import rasterize_reference
from .renderer import Renderer, RenderOutput, expand_transfer, render, shade_fragments
from .shading import (
    SHADING_MODES,
    irradiance_from_transferred,
    lambertian,
    local_irradiance,
    resolve_transfer,
    transfer_kind,
    transferred_light,
    unshadowed_transfer,
    vertex_irradiance,
)

__all__ = [
    "BACKENDS",
    "SHADING_MODES",
    "SUBPIXEL_BITS",
    "Camera",
    "Fragments",
    "PathTracedScene",
    "RenderOutput",
    "Renderer",
    "antialias",
    "apply_pose",
    "backend_available",
    "edge_neighbours",
    "expand_transfer",
    "face_camera",
    "framing_camera",
    "interpolate",
    "interpolate_pixels",
    "interpolate_rows",
    "irradiance_from_transferred",
    "lambertian",
    "local_irradiance",
    "look_at",
    "path_traced_scene",
    "pixel_barycentrics",
    "pose_matrix",
    "rasterize",
    "rasterize_reference",
    "rasterize_triangle_ids",
    "render",
    "resolve_transfer",
    "scatter_pixels",
    "shade_fragments",
    "transfer_kind",
    "transferred_light",
    "unshadowed_transfer",
    "vertex_irradiance",
]

