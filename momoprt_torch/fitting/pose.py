"""Camera and head-pose set-up of a fit: :func:`default_camera` frames the model's mean shape,
:func:`pose_from_landmarks` solves the head pose from 2D-3D landmark pairs (POSIT)."""

from __future__ import annotations

import math

import torch
from kornia.geometry.conversions import rotation_matrix_to_axis_angle

from ..checks import ShapeError, check_tensor
from ..rendering import Camera, framing_camera
from .landmarks import LandmarkError, check_landmarks, landmarks_in_image

__all__ = ["default_camera", "pose_from_landmarks"]


def default_camera(
    model,
    width: int,
    height: int | None = None,
    distance: float = 600.0,
    field_of_view_mm: float | None = None,
    fov_degrees: float | None = None,
) -> Camera:
    """A frontal :func:`~momoprt_torch.rendering.face_camera` aimed at the centre of the model's mean shape.

    ``field_of_view_mm`` defaults to 1.1 x the larger of the mean shape's width and height, so the whole
    model fits the image.
    """
    return framing_camera(
        model.mean,
        width,
        height,
        margin=1.1,
        distance=distance,
        field_of_view_mm=field_of_view_mm,
        fov_degrees=fov_degrees,
    )


def pose_from_landmarks(
    model_points: torch.Tensor,
    image_points: torch.Tensor,
    camera: Camera,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Head pose from 2D-3D landmark pairs (POSIT), expressed relative to ``camera``.

    Fits ``u (1 + eps) ~ s [r1; r2] X + u_0`` in normalised image coordinates by least squares, projects
    the 2 x 3 matrix to scaled orthonormal rows (SVD), completes the rotation with ``r3 = r1 x r2``, puts
    the landmark centroid at depth ``1 / s``, and iterates with the perspective correction ``eps`` of
    every point (DeMenthon & Davis' POSIT). The pose is returned as the model-to-world pose of
    :meth:`Camera.with_pose`. A good start for the landmark stage.

    Args:
        model_points: ``(N, 3)`` model-space landmark positions (mm).
        image_points: ``(N, 2)`` pixel positions (package convention).
        camera: one camera (``B = 1``).
        valid: ``(N,)`` bool rows to use (default: rows without NaN); needs at least 4.

    Returns:
        ``axis_angle (3,)``, ``translation (3,)``.

    Raises:
        ValueError: fewer than 4 rows are usable (e.g. the model has too few landmarks, or the points lie
            outside the image).
        LandmarkError: the usable image points are collapsed (:func:`check_landmarks`), or the solve does
            not put the face at a finite depth in front of the camera.
    """
    check_tensor(model_points, ("N", 3), "model_points", finite=False)
    check_tensor(image_points, ("N", 2), "image_points", {"N": model_points.shape[0]}, finite=False)
    if camera.batch_size != 1:
        raise ShapeError(f"camera: expected a single camera, got a batch of {camera.batch_size}")
    dt = torch.float64
    x3 = model_points.detach().to(dt)
    x2 = image_points.detach().to(dt)
    # Points outside the image are ignored, as the landmark loss ignores them.
    ok = torch.isfinite(x3).all(-1) & landmarks_in_image(x2, camera.image_size)
    if valid is not None:
        ok = ok & valid.to(ok.device).bool()
    if int(ok.sum()) < 4:  # e.g. a model with few landmarks: fit(init_pose="auto") warns and goes on
        h, w = camera.image_size
        raise ValueError(
            "pose_from_landmarks: need at least 4 valid landmarks (finite, on the "
            "model, visible, "
            f"inside the {w}x{h} image), got {int(ok.sum())}"
        )
    check_landmarks(x2, camera.image_size, ok, "image_points")  # collapsed points: LandmarkError
    x3, x2 = x3[ok], x2[ok]
    f = camera.focal[0].detach().to(dt)
    c = camera.principal[0].detach().to(dt)
    u = (x2 - c) / f
    x3m = x3.mean(0)
    a = x3 - x3m
    eps = torch.zeros(a.shape[0], dtype=dt)
    rc = camera.rotation[0].detach().to(dt)
    tc = camera.translation[0].detach().to(dt)
    # POSIT (DeMenthon & Davis): weak perspective on image points corrected by (1 + eps_i), where
    # eps_i = r3 . (X_i - X_mean) / z0 is each point's relative depth offset; a few rounds converge to
    # the perspective pose. u_i (1 + eps_i) = u_0 + (1 / z0) [r1; r2] (X_i - X_mean) exactly.
    for _ in range(1 if camera.orthographic else 30):
        uc = u * (1 + eps).unsqueeze(-1)
        um = uc.mean(0)
        m = torch.linalg.lstsq(a, uc - um).solution.T  # (2, 3)
        uu, s, vh = torch.linalg.svd(m, full_matrices=False)
        rows = uu @ vh
        r3 = torch.linalg.cross(rows[0], rows[1])
        scale = float(s.mean())
        eps = (a @ r3) * scale
    r_cam = torch.stack([rows[0], rows[1], r3])
    if camera.orthographic:
        # Orthographic: the scale is fixed by the focal length; keep the centroid's current depth.
        depth = float((rc @ x3m + tc)[2])
        centre = torch.stack([um[0], um[1], torch.tensor(depth, dtype=dt)])
    else:
        depth = 1.0 / max(scale, 1e-12)
        centre = torch.stack([um[0] * depth, um[1] * depth, torch.tensor(depth, dtype=dt)])
    if not (
        math.isfinite(depth)
        and depth > (0.0 if camera.orthographic else camera.near)
        and bool(torch.isfinite(r_cam).all())
    ):
        raise LandmarkError(
            f"pose_from_landmarks: the landmarks give no pose in front of the camera (depth "
            f"{depth:.4g}, near {camera.near:g}); check the landmarks against the image"
        )
    t_cam = centre - r_cam @ x3m
    r_p = rc.T @ r_cam
    t_p = rc.T @ (t_cam - tc)
    aa = rotation_matrix_to_axis_angle(r_p.unsqueeze(0))[0]
    out_dt = model_points.dtype
    return aa.to(out_dt), t_p.to(out_dt)
