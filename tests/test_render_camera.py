"""Camera conventions, pose, construction errors and differentiability."""

import math

import pytest
import torch

from momoprt_torch.checks import ShapeError
from momoprt_torch.rendering import Camera, apply_pose, face_camera, look_at, pose_matrix


def test_project_pixel_centre_convention():
    cam = Camera.create(100.0, 200.0, 10.0, 20.0, width=32, height=64)
    p = torch.tensor([[[0.0, 0.0, 5.0], [1.0, 2.0, 5.0]]])
    uv = cam.project_points(p)
    assert uv[0, 0].tolist() == [10.0, 20.0]
    assert torch.allclose(uv[0, 1], torch.tensor([10.0 + 100 / 5, 20.0 + 400 / 5]))
    # the ray through pixel (u, v) passes through its centre (u + 0.5, v + 0.5)
    o, d = cam.pixel_rays()
    hit = o[0, 3, 7] + d[0, 3, 7] * (5.0 / d[0, 3, 7, 2])
    assert torch.allclose(cam.project_points(hit.view(1, 1, 3))[0, 0], torch.tensor([7.5, 3.5]), atol=1e-5)


def test_face_camera_frontal_orientation():
    cam = face_camera(100, distance=500.0, field_of_view_mm=200.0)
    assert torch.allclose(torch.linalg.det(cam.rotation), torch.ones(1))
    uv = cam.project_points(torch.tensor([[[0.0, 0.0, 0.0], [0.0, 50.0, 0.0], [50.0, 0.0, 0.0]]]))[0]
    assert uv[0].tolist() == [50.0, 50.0]
    assert uv[1, 1] < 50.0  # model +y (up) appears higher in the image (smaller v)
    assert uv[2, 0] > 50.0  # model +x appears on the right
    # the camera sits at +z looking toward -z: a point nearer the camera has smaller depth
    zc = cam.world_to_camera(torch.tensor([[0.0, 0, 10.0], [0.0, 0, -10.0]]))[0, :, 2]
    assert zc[0] < zc[1]
    assert torch.allclose(cam.center[0], torch.tensor([0.0, 0.0, 500.0]))


def test_look_at_matches_face_camera_and_yaw():
    rot, t = look_at((0.0, 0.0, 300.0))
    cam = face_camera(64, distance=300.0)
    assert torch.allclose(rot, cam.rotation) and torch.allclose(t, cam.translation)
    side = face_camera(64, distance=300.0, yaw_degrees=90.0)
    assert torch.allclose(side.center[0], torch.tensor([300.0, 0.0, 0.0]), atol=1e-4)
    with pytest.raises(ValueError, match="parallel"):
        look_at((0.0, 300.0, 0.0))


def test_with_pose_equals_posed_vertices():
    g = torch.Generator().manual_seed(0)
    v = torch.randn(2, 20, 3, generator=g, dtype=torch.float64) * 50
    aa = torch.randn(2, 3, generator=g, dtype=torch.float64) * 0.5
    tr = torch.randn(2, 3, generator=g, dtype=torch.float64) * 10
    cam = face_camera(64, dtype=torch.float64)
    a = cam.with_pose(aa, tr).world_to_camera(v)
    b = cam.world_to_camera(apply_pose(v, aa, tr))
    assert torch.allclose(a, b, atol=1e-9)
    r, _ = pose_matrix(aa, tr)
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(2, 3, 3),
                          atol=1e-12)


def test_batched_create_broadcasts_and_expands():
    cam = Camera.create(torch.tensor([100.0, 200.0]), width=16, height=8)
    assert cam.batch_size == 2
    assert cam.principal.tolist() == [[8.0, 4.0], [8.0, 4.0]]
    assert Camera.create(50.0, width=4, height=4).expand(3).batch_size == 3
    with pytest.raises(ShapeError):
        cam.expand(3)


def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match="focal"):
        Camera.create(-1.0, width=8, height=8)
    with pytest.raises(ValueError, match="near"):
        Camera.create(1.0, width=8, height=8, near=0.0)
    with pytest.raises(ValueError, match="image size"):
        Camera.create(1.0, width=0, height=8)
    with pytest.raises(ShapeError, match="rotation"):
        Camera.create(1.0, rotation=torch.eye(4), width=8, height=8)
    with pytest.raises(ShapeError, match="points"):
        face_camera(8).world_to_camera(torch.zeros(5, 2))


def test_orthographic_projection_scale():
    cam = face_camera(100, distance=500.0, field_of_view_mm=200.0, orthographic=True)
    uv = cam.project_points(torch.tensor([[[100.0, 0.0, 0.0], [100.0, 0.0, 80.0]]]))[0]
    assert torch.allclose(uv[0], uv[1])  # depth does not change the image position
    assert math.isclose(float(uv[0, 0]), 100.0, rel_tol=1e-5)


def test_projection_gradcheck_in_camera_parameters():
    pts = torch.tensor([[[1.0, -2.0, 30.0], [3.0, 1.0, 25.0]]], dtype=torch.float64)

    def f(focal, principal, aa, tr):
        cam = Camera(focal, principal, torch.eye(3, dtype=torch.float64).unsqueeze(0),
                     torch.zeros(1, 3, dtype=torch.float64), 16, 16)
        return cam.with_pose(aa, tr).project_points(pts)

    args = (
        torch.tensor([[40.0, 45.0]], dtype=torch.float64, requires_grad=True),
        torch.tensor([[8.0, 7.0]], dtype=torch.float64, requires_grad=True),
        torch.tensor([[0.1, -0.2, 0.05]], dtype=torch.float64, requires_grad=True),
        torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64, requires_grad=True),
    )
    assert torch.autograd.gradcheck(f, args)
