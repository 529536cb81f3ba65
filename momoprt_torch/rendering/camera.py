"""Batched pinhole / orthographic cameras (OpenCV convention) and head pose.

Conventions:

* World-to-camera ``x_c = R x_w + t``; camera axes ``x`` right, ``y`` down, ``z`` forward (OpenCV).
* Perspective: pixel ``u = fx * x_c / z_c + cx``, ``v = fy * y_c / z_c + cy``. Orthographic:
  ``u = fx * x_c + cx``, ``v = fy * y_c + cy`` (``fx, fy`` in pixels per world unit).
* Pixel ``(u, v)`` (column, row) has its centre at ``(u + 0.5, v + 0.5)``; the origin is the top-left
  corner of the image.
* Only points with ``z_c >= near`` are visible (``near > 0`` for perspective, ``>= 0`` orthographic).

Model space is millimetres, ``y`` up, the face looking along ``+z``: a frontal camera sits at ``+z``
looking toward ``-z``, with image ``y`` down = model ``-y`` (see :func:`look_at` and :func:`face_camera`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from ..checks import ShapeError, check_finite, check_shape, check_tensor

__all__ = ["ROTATION_TOLERANCE", "Camera", "apply_pose", "face_camera", "framing_camera", "look_at",
           "pose_matrix"]

#: Largest ``|R R^T - I|`` entry a camera rotation may have (loose enough for float16 cameras).
ROTATION_TOLERANCE = 1e-2


def _as_tensor(x, batch: int | None, shape: tuple[int, ...], name: str, dtype, device) -> torch.Tensor:
    t = torch.as_tensor(x, dtype=dtype, device=device) if not isinstance(x, torch.Tensor) else x
    if not t.is_floating_point():
        t = t.to(dtype)
    if t.dim() == len(shape):
        t = t.unsqueeze(0)
    check_shape(t, (None, *shape), name)
    if batch is not None and t.shape[0] not in (1, batch):
        raise ShapeError(f"{name}: expected batch size 1 or {batch}, got {tuple(t.shape)}")
    return t


def _as_vector(x, name: str, dtype, device) -> torch.Tensor:
    """A scalar or ``(B,)`` camera parameter as a ``(B,)`` tensor of ``dtype``."""
    t = torch.as_tensor(x, dtype=dtype, device=device) if not isinstance(x, torch.Tensor) else x.to(dtype)
    if t.dim() == 0:
        t = t.reshape(1)
    check_shape(t, (None,), name)
    return t


def _expand_batch(x: torch.Tensor, n: int, name: str) -> torch.Tensor:
    if x.shape[0] not in (1, n):
        raise ShapeError(f"{name}: expected batch size 1 or {n}, got {tuple(x.shape)}")
    return x.expand(n, *x.shape[1:])


@dataclass(frozen=True)
class Camera:
    """A batch of ``B`` cameras sharing one image size.

    Fields are tensors with a leading batch dimension, so a camera is differentiable in every
    parameter (build it from tensors that require grad, e.g. a pose being fitted).

    Attributes:
        focal: ``(B, 2)`` ``fx, fy`` in pixels (perspective) or pixels per unit (orthographic); positive.
        principal: ``(B, 2)`` ``cx, cy`` in pixels.
        rotation: ``(B, 3, 3)`` world-to-camera rotation ``R``.
        translation: ``(B, 3)`` world-to-camera translation ``t``.
        width, height: image size in pixels.
        orthographic: orthographic projection instead of perspective.
        near: near clipping distance along camera ``z`` (world units).

    Example:
        >>> cam = Camera.create(fx=500.0, fy=500.0, cx=128.0, cy=128.0, width=256, height=256)
        >>> cam.project(torch.tensor([[[0.0, 0.0, 10.0]]])).tolist()
        [[[128.0, 128.0]]]
    """

    focal: torch.Tensor
    principal: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor
    width: int
    height: int
    orthographic: bool = False
    near: float = 1.0

    def __post_init__(self) -> None:
        sizes = check_tensor(self.focal, ("B", 2), "focal", finite=False)
        check_tensor(self.principal, ("B", 2), "principal", sizes, finite=False)
        check_tensor(self.rotation, ("B", 3, 3), "rotation", sizes, finite=False)
        check_tensor(self.translation, ("B", 3), "translation", sizes, finite=False)
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"width, height: expected positive image size, got {self.width}x{self.height}")
        if not (math.isfinite(self.near) and self.near >= 0 and (self.orthographic or self.near > 0)):
            raise ValueError("near: expected a finite value > 0 (perspective) or >= 0 (orthographic), got "
                             f"{self.near}")
        # NaN or degenerate parameters would render an all-background image without complaint. Every camera
        # of a fit passes here (with_pose), so the value checks are fused into one host sync; the detailed
        # checks below run only to word the error.
        if self.focal.is_meta:
            return
        with torch.no_grad():
            r = self.rotation
            err = (r @ r.transpose(-1, -2) - torch.eye(3, dtype=r.dtype, device=r.device)).abs().amax()
            det = (torch.linalg.cross(r[..., 0, :], r[..., 1, :], dim=-1) * r[..., 2, :]).sum(-1).amin()
            total = self.focal.sum() + self.principal.sum() + r.sum() + self.translation.sum()
            if bool(torch.isfinite(total) & (err <= ROTATION_TOLERANCE) & (det > 0) & (self.focal > 0).all()):
                return
            for name in ("focal", "principal", "rotation", "translation"):
                check_finite(getattr(self, name), name)
            if not bool((self.focal > 0).all()):
                raise ValueError("focal: expected positive fx, fy (mirror the image afterwards if needed)")
            raise ValueError("rotation: expected proper rotation matrices (R R^T = I within "
                             f"{ROTATION_TOLERANCE:g}, "
                             f"det R = +1), got max |R R^T - I| = {float(err):.3g}, min det R = "
                             f"{float(det):.3g}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        fx,
        fy=None,
        cx=None,
        cy=None,
        rotation=None,
        translation=None,
        *,
        width: int,
        height: int,
        orthographic: bool = False,
        near: float | None = None,
        batch: int | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> Camera:
        """Build a camera from floats or tensors, broadcasting scalars and batch-1 values to ``batch``.

        Args:
            fx, fy: focal lengths (``fy`` defaults to ``fx``), scalars or ``(B,)``.
            cx, cy: principal point (default the image centre), scalars or ``(B,)``.
            rotation: ``(3, 3)`` or ``(B, 3, 3)`` (default identity).
            translation: ``(3,)`` or ``(B, 3)`` (default zero).
            width, height: image size.
            orthographic: projection kind.
            near: near plane (default 1.0 perspective, 0.0 orthographic).
            batch: number of cameras (default: the largest batch among the inputs).
        """
        tensors = [x for x in (fx, fy, cx, cy, rotation, translation) if isinstance(x, torch.Tensor)]
        if dtype is None:
            dtype = next((x.dtype for x in tensors if x.is_floating_point()), torch.get_default_dtype())
        if device is None:
            device = tensors[0].device if tensors else None
        fy = fx if fy is None else fy
        cx = width / 2.0 if cx is None else cx
        cy = height / 2.0 if cy is None else cy

        f = [_as_vector(fx, "fx", dtype, device), _as_vector(fy, "fy", dtype, device)]
        c = [_as_vector(cx, "cx", dtype, device), _as_vector(cy, "cy", dtype, device)]
        rot = torch.eye(3, dtype=dtype, device=device) if rotation is None else rotation
        tr = torch.zeros(3, dtype=dtype, device=device) if translation is None else translation
        rot = _as_tensor(rot, None, (3, 3), "rotation", dtype, device).to(dtype)
        tr = _as_tensor(tr, None, (3,), "translation", dtype, device).to(dtype)
        n = max([batch or 1, *(x.shape[0] for x in (*f, *c, rot, tr))])
        focal = torch.stack([_expand_batch(f[0], n, "fx"), _expand_batch(f[1], n, "fy")], -1)
        principal = torch.stack([_expand_batch(c[0], n, "cx"), _expand_batch(c[1], n, "cy")], -1)
        if near is None:
            near = 0.0 if orthographic else 1.0
        return cls(focal, principal, _expand_batch(rot, n, "rotation"), _expand_batch(tr, n, "translation"),
                   int(width), int(height), bool(orthographic), float(near))

    # ------------------------------------------------------------------ properties
    @property
    def batch_size(self) -> int:
        return self.focal.shape[0]

    @property
    def dtype(self) -> torch.dtype:
        return self.focal.dtype

    @property
    def device(self) -> torch.device:
        return self.focal.device

    @property
    def image_size(self) -> tuple[int, int]:
        """``(height, width)``."""
        return self.height, self.width

    @property
    def center(self) -> torch.Tensor:
        """Camera centre in world coordinates ``(B, 3)`` (``-R^T t``)."""
        return -(self.rotation.transpose(-1, -2) @ self.translation.unsqueeze(-1)).squeeze(-1)

    def intrinsics(self) -> torch.Tensor:
        """``(B, 3, 3)`` matrix ``K``."""
        fx, fy = self.focal.unbind(-1)
        cx, cy = self.principal.unbind(-1)
        zero, one = torch.zeros_like(fx), torch.ones_like(fx)
        return torch.stack([fx, zero, cx, zero, fy, cy, zero, zero, one], -1).reshape(-1, 3, 3)

    # ------------------------------------------------------------------ transforms
    def to(self, device=None, dtype: torch.dtype | None = None) -> Camera:
        conv = lambda x: x.to(device=device, dtype=dtype)
        return replace(self, focal=conv(self.focal), principal=conv(self.principal),
                       rotation=conv(self.rotation), translation=conv(self.translation))

    def detach(self) -> Camera:
        return replace(self, focal=self.focal.detach(), principal=self.principal.detach(),
                       rotation=self.rotation.detach(), translation=self.translation.detach())

    def expand(self, batch: int) -> Camera:
        """Repeat a single camera to ``batch`` cameras (a no-op when already of that size)."""
        if self.batch_size == batch:
            return self
        if self.batch_size != 1:
            raise ShapeError(f"camera: cannot expand a batch of {self.batch_size} cameras to {batch}")
        e = lambda x: x.expand(batch, *x.shape[1:])
        return replace(self, focal=e(self.focal), principal=e(self.principal), rotation=e(self.rotation),
                       translation=e(self.translation))

    def with_resolution(self, width: int, height: int) -> Camera:
        """The same view at another image size (intrinsics scaled)."""
        s = torch.tensor([width / self.width, height / self.height], dtype=self.dtype, device=self.device)
        return replace(self, focal=self.focal * s, principal=self.principal * s, width=int(width),
                       height=int(height))

    def with_pose(self, axis_angle: torch.Tensor, translation: torch.Tensor) -> Camera:
        """Compose a model-to-world pose ``x_w = R_p x_m + t_p`` into the camera, so the returned camera
        maps model coordinates straight to camera coordinates (``R = R_c R_p``, ``t = R_c t_p + t_c``).

        Args:
            axis_angle: ``(B, 3)`` or ``(3,)`` rotation vector (radians).
            translation: ``(B, 3)`` or ``(3,)``.
        """
        rp, tp = pose_matrix(axis_angle, translation)
        n = max(self.batch_size, rp.shape[0])
        cam = self.expand(n) if self.batch_size != n else self
        rp = rp.expand(n, 3, 3)
        tp = tp.expand(n, 3)
        rot = cam.rotation @ rp
        tr = (cam.rotation @ tp.unsqueeze(-1)).squeeze(-1) + cam.translation
        return replace(cam, rotation=rot, translation=tr)

    def world_to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, 3)`` or ``(N, 3)`` world points to ``(B, N, 3)`` camera coordinates."""
        check_shape(points, ("...", None, 3), "points")
        if points.dim() == 2:
            points = points.unsqueeze(0)
        if points.dim() != 3:
            raise ShapeError(f"points: expected shape (B, N, 3) or (N, 3), got {tuple(points.shape)}")
        b = max(points.shape[0], self.batch_size)
        if points.shape[0] not in (1, b) or self.batch_size not in (1, b):
            raise ShapeError(f"points: batch {points.shape[0]} does not match {self.batch_size} cameras")
        rot = self.rotation.to(points.dtype)
        return points @ rot.transpose(-1, -2) + self.translation.to(points.dtype).unsqueeze(-2)

    def project(self, points_camera: torch.Tensor) -> torch.Tensor:
        """Camera-space points ``(B, N, 3)`` to pixel coordinates ``(B, N, 2)`` (no clipping)."""
        check_shape(points_camera, (None, None, 3), "points_camera")
        f = self.focal.to(points_camera.dtype).unsqueeze(-2)
        c = self.principal.to(points_camera.dtype).unsqueeze(-2)
        xy = points_camera[..., :2]
        if not self.orthographic:
            xy = xy / points_camera[..., 2:3]
        return xy * f + c

    def project_points(self, points: torch.Tensor) -> torch.Tensor:
        """World points ``(B, N, 3)`` to pixels ``(B, N, 2)``."""
        return self.project(self.world_to_camera(points))

    def pixel_rays(self, world: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Rays through every pixel centre: ``origins, directions`` each ``(B, H, W, 3)``.

        Perspective rays start at the camera centre with unit directions; orthographic rays start on the
        ``z_c = 0`` plane along the optical axis. ``world=False`` returns them in camera coordinates.
        """
        dt, dev = self.dtype, self.device
        v, u = torch.meshgrid(torch.arange(self.height, dtype=dt, device=dev) + 0.5,
                              torch.arange(self.width, dtype=dt, device=dev) + 0.5, indexing="ij")
        fx, fy = self.focal[:, 0, None, None], self.focal[:, 1, None, None]
        cx, cy = self.principal[:, 0, None, None], self.principal[:, 1, None, None]
        x = (u - cx) / fx
        y = (v - cy) / fy
        ones = torch.ones_like(x)
        if self.orthographic:
            origins = torch.stack([x, y, torch.zeros_like(x)], -1)
            dirs = torch.stack([torch.zeros_like(x), torch.zeros_like(x), ones], -1)
        else:
            dirs = torch.stack([x, y, ones], -1)
            dirs = dirs / dirs.norm(dim=-1, keepdim=True)
            origins = torch.zeros_like(dirs)
        if world:
            rt = self.rotation.transpose(-1, -2)[:, None, None]  # (B,1,1,3,3)
            dirs = (rt @ dirs.unsqueeze(-1)).squeeze(-1)
            origins = (rt @ (origins - self.translation[:, None, None]).unsqueeze(-1)).squeeze(-1)
        return origins, dirs


def pose_matrix(axis_angle: torch.Tensor, translation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Axis-angle + translation to ``(R (B, 3, 3), t (B, 3))`` with kornia's conversion (differentiable,
    also at zero angle)."""
    aa = axis_angle.unsqueeze(0) if axis_angle.dim() == 1 else axis_angle
    tr = translation.unsqueeze(0) if translation.dim() == 1 else translation
    check_tensor(aa, ("B", 3), "axis_angle")
    check_tensor(tr, (None, 3), "translation")
    return axis_angle_to_rotation_matrix(aa), tr.to(aa.dtype)


def apply_pose(vertices: torch.Tensor, axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """``x' = R(axis_angle) x + t`` for vertices ``(B, V, 3)`` or ``(V, 3)``; returns ``(B, V, 3)``."""
    rot, tr = pose_matrix(axis_angle, translation)
    if vertices.dim() == 2:
        vertices = vertices.unsqueeze(0)
    check_shape(vertices, (None, None, 3), "vertices")
    return vertices @ rot.transpose(-1, -2).to(vertices.dtype) + tr.to(vertices.dtype).unsqueeze(-2)


def look_at(
    eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), dtype=None, device=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-to-camera ``(R, t)`` of an OpenCV camera at ``eye`` looking at ``target``.

    The camera's ``z`` points at the target and its image ``y`` (down) is opposite to ``up``.
    Inputs ``(3,)`` or ``(B, 3)``; returns ``R (B, 3, 3)``, ``t (B, 3)``.
    """
    dtype = dtype or (eye.dtype if isinstance(eye, torch.Tensor) else torch.get_default_dtype())
    eye = torch.as_tensor(eye, dtype=dtype, device=device).reshape(-1, 3)
    target = torch.as_tensor(target, dtype=dtype, device=eye.device).reshape(-1, 3)
    up = torch.as_tensor(up, dtype=dtype, device=eye.device).reshape(-1, 3)
    z = target - eye
    z = z / z.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x = torch.cross(-up.expand_as(z), z, dim=-1)  # right = down x forward (x = y x z)
    nx = x.norm(dim=-1, keepdim=True)
    if bool((nx < 1e-9).any()):
        raise ValueError("look_at: up is parallel to the viewing direction; pass another up vector")
    x = x / nx
    y = torch.cross(z, x, dim=-1)
    rot = torch.stack([x, y, z], dim=-2)
    t = -(rot @ eye.unsqueeze(-1)).squeeze(-1)
    return rot, t


def face_camera(
    width: int = 256,
    height: int | None = None,
    *,
    distance: float = 600.0,
    fov_degrees: float | None = None,
    field_of_view_mm: float = 260.0,
    target=(0.0, 0.0, 0.0),
    yaw_degrees: float = 0.0,
    pitch_degrees: float = 0.0,
    orthographic: bool = False,
    near: float | None = None,
    batch: int = 1,
    dtype: torch.dtype | None = None,
    device=None,
) -> Camera:
    """A camera looking at a face in model space (mm, ``y`` up, face looking along ``+z``).

    The camera sits at ``target + distance * d`` where ``d`` is ``+z`` turned by ``yaw`` (about model
    ``y``, positive toward model ``+x``) and ``pitch`` (positive from above), looking at ``target``, with
    image ``y`` down = model ``-y``. The focal length is set so that ``field_of_view_mm`` (at the target
    distance) spans the smaller image side, or from ``fov_degrees`` if given. ``orthographic=True``
    keeps the same scale at the target.

    Example:
        >>> cam = face_camera(256)
        >>> cam.project_points(torch.zeros(1, 1, 3)).tolist()
        [[[128.0, 128.0]]]
    """
    height = width if height is None else height
    dtype = dtype or torch.get_default_dtype()
    side = min(width, height)
    if fov_degrees is not None:
        f = 0.5 * side / math.tan(math.radians(fov_degrees) / 2)
    else:
        f = side * distance / field_of_view_mm
    yaw, pitch = math.radians(yaw_degrees), math.radians(pitch_degrees)
    d = torch.tensor([math.sin(yaw) * math.cos(pitch), math.sin(pitch), math.cos(yaw) * math.cos(pitch)],
                     dtype=dtype)
    tgt = torch.as_tensor(target, dtype=dtype).reshape(3)
    rot, t = look_at(tgt + distance * d, tgt, (0.0, 1.0, 0.0), dtype=dtype)
    if orthographic:
        f = f / distance
    cam = Camera.create(f, f, width / 2.0, height / 2.0, rot, t, width=width, height=height,
                        orthographic=orthographic, near=near, batch=batch, dtype=dtype)
    return cam.to(device=device) if device is not None else cam


def framing_camera(vertices: torch.Tensor, width: int, height: int | None = None, *,
                   margin: float | None = None, **camera_kwargs) -> Camera:
    """:func:`face_camera` aimed at the centre of the bounding box of the ``(..., 3)`` vertices (unless a
    ``target`` is given), in their dtype.

    With ``margin`` (and neither ``field_of_view_mm`` nor ``fov_degrees`` given), the field of view is
    ``margin`` x the larger of the box's width and height, so that the whole mesh fits the image.

    Example:
        >>> v = torch.tensor([[-50.0, -80.0, 0.0], [50.0, 100.0, 20.0]])
        >>> cam = framing_camera(v, 64, margin=1.1)  # aimed at (0, 10, 10), 198 mm across
        >>> cam.project_points(torch.tensor([[[0.0, 10.0, 10.0]]])).tolist()
        [[[32.0, 32.0]]]
    """
    kw = {k: val for k, val in camera_kwargs.items()
          if not (k in ("field_of_view_mm", "fov_degrees") and val is None)}
    fit_view = margin is not None and "field_of_view_mm" not in kw and "fov_degrees" not in kw
    if kw.get("target") is None or fit_view:
        v = vertices.detach().reshape(-1, 3)
        lo, hi = v.amin(0), v.amax(0)
        if kw.get("target") is None:
            kw["target"] = ((lo + hi) / 2).tolist()
        if fit_view:
            kw["field_of_view_mm"] = float(margin) * float((hi - lo)[:2].max())
    return face_camera(width, height, dtype=vertices.dtype, **kw)

