"""Path-traced reference renderers behind one interface, as trimesh puts its ray backends behind one
``RayMeshIntersector``: a :class:`PathTracedScene` is built once from what our rasterizer takes (vertices,
faces, per-vertex albedo, an SH light in model space, a :class:`~momoprt_torch.rendering.Camera`), then
renders at any sample count, moves its mesh frame by frame and answers what its own rays see. The
reconstruction benchmark's targets and the path-tracer comparison use only this interface, so another
backend (a GPU path tracer, a future Mitsuba variant) plugs in with a name in :data:`BACKENDS`.

Backends are optional dependencies, imported when a scene is built:

* ``"mitsuba"``: Mitsuba 3's ``direct`` integrator on its CPU (LLVM) variant
  (:class:`momoprt_torch.rendering.mitsuba.MitsubaScene`; ``pip install "momoprt-torch[mitsuba]"`` and a
  recent LLVM).

Example:
    >>> sorted(BACKENDS)
    ['mitsuba']
    >>> ok, why = backend_available("mitsuba")
    >>> isinstance(ok, bool) and isinstance(why, str)
    True
    >>> path_traced_scene(None, None, None, None, None, backend="cycles")
    Traceback (most recent call last):
    ...
    ValueError: backend: expected one of ['mitsuba'], got 'cycles'
"""

from __future__ import annotations

import abc
import importlib

import torch

__all__ = ["BACKENDS", "PathTracedScene", "backend_available", "path_traced_scene"]

#: backend name -> ``"module:ClassName"`` of its :class:`PathTracedScene`
BACKENDS: dict[str, str] = {"mitsuba": "momoprt_torch.rendering.mitsuba:MitsubaScene"}


class PathTracedScene(abc.ABC):
    """One mesh under an SH light seen by one camera, rendered by a path tracer.

    Attributes:
        backend: the :data:`BACKENDS` name.
        height, width: image size (the camera's).
    """

    backend: str = ""
    height: int
    width: int

    @abc.abstractmethod
    def render(self, spp: int, seed: int = 0, *, pixel_sampling: str = "center", **options) -> torch.Tensor:
        """``(H, W, 3)`` float32 linear radiance with ``spp`` samples per pixel (black background);
        different seeds give independent noise. ``pixel_sampling``: ``"center"`` (primary rays through
        pixel centres, like our rasterizer) or ``"box"`` (anti-aliased); ``options``: the backend's own
        (Mitsuba: ``max_lanes``)."""

    @abc.abstractmethod
    def update(self, vertices: torch.Tensor, normals: torch.Tensor | None = None,
               albedo: torch.Tensor | None = None) -> None:
        """Move the mesh to new ``(V, 3)`` positions (normals computed from the faces when not given),
        optionally with a new ``(V, 3)`` albedo."""

    @abc.abstractmethod
    def coverage(self) -> torch.Tensor:
        """``(H, W)`` bool: whether the ray through each pixel centre hits the mesh."""

    @abc.abstractmethod
    def primitives(self) -> torch.Tensor:
        """``(H, W)`` int64: the triangle hit through each pixel centre, ``-1`` where the ray misses."""

    @abc.abstractmethod
    def visible(self, origin: torch.Tensor, points: torch.Tensor, tolerance: float = 1.0) -> torch.Tensor:
        """``(N,)`` bool: whether each of ``points`` is seen from ``origin`` (no surface on the segment
        except within ``tolerance`` of the point)."""


def _backend_class(backend: str) -> type[PathTracedScene]:
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {sorted(BACKENDS)}, got {backend!r}")
    module, name = BACKENDS[backend].split(":")
    return getattr(importlib.import_module(module), name)


def backend_available(backend: str = "mitsuba") -> tuple[bool, str]:
    """``(True, "")`` when ``backend`` can render here, else ``(False, why)`` (what to install)."""
    return _backend_class(backend).available()


def path_traced_scene(vertices, faces, albedo, camera, light, *, backend: str = "mitsuba",
                      **options) -> PathTracedScene:
    """Build a :class:`PathTracedScene` with ``backend`` from ``(V, 3)`` vertices (model space, the light's
    frame), ``(F, 3)`` faces, ``(V, 3)`` linear albedo, a camera and a ``(K, 3)`` SH light; ``options`` go
    to the backend (Mitsuba: ``normals``, ``envmap_size``, ``negative``, ``emitter_samples``,
    ``bsdf_samples``, ``camera_index``; see :func:`~momoprt_torch.rendering.mitsuba.mitsuba_scene`).

    Raises:
        ValueError: an unknown backend; the backend's own errors (e.g.
            :class:`~momoprt_torch.rendering.mitsuba.MitsubaUnavailableError` when it is not installed).
    """
    return _backend_class(backend)(vertices, faces, albedo, camera, light, **options)
