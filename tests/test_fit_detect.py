"""Landmark detection with the real dlib models (the ``photo`` extra): pixel convention, face selection,
errors, and the detector against the hand-placed astronaut landmarks."""

import os

import numpy as np
import pytest
import torch

from momoprt_torch.experiments.photo import ASTRONAUT_LANDMARKS
from momoprt_torch.fitting import NoFaceError, detect_landmarks, read_landmarks
from momoprt_torch.fitting.detect import (
    INSTALL_HINT,
    PhotoExtraMissing,
    detector_files,
    image_to_srgb8,
    photo_extra_available,
    predict_landmarks,
    select_faces,
)

AVAILABLE, REASON = photo_extra_available()
needs_photo = pytest.mark.skipif(not AVAILABLE, reason=f"photo extra not installed: {REASON}")


def test_photo_extra_is_installed_where_required():
    """CI sets MOMOPRT_REQUIRE_PHOTO=1 (.ci/run installs the extra): there the detector tests must run."""
    if os.environ.get("MOMOPRT_REQUIRE_PHOTO") == "1":
        assert AVAILABLE, REASON


def test_missing_extra_message_says_what_to_install(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "face_recognition_models" else real(name, *a))
    with pytest.raises(PhotoExtraMissing, match=r"momoprt-torch\[photo\]"):
        detector_files()
    assert "dlib-bin face-recognition-models" in INSTALL_HINT


def test_select_faces_largest_index_all():
    boxes = torch.tensor([[0, 0, 10, 10], [0, 0, 30, 30], [5, 5, 25, 25], [0, 0, 30, 30.0]])
    scores = torch.tensor([0.9, 0.2, 0.5, 0.7])
    assert select_faces(boxes, scores).tolist() == [3]          # largest, tie broken by score
    assert select_faces(boxes, scores, "all").tolist() == [3, 1, 2, 0]
    assert select_faces(boxes, scores, 2).tolist() == [2]
    with pytest.raises(NoFaceError, match="4 detected face"):
        select_faces(boxes, scores, 4)
    with pytest.raises(ValueError, match="index, 'largest' or 'all'"):
        select_faces(boxes, scores, "biggest")


def test_image_to_srgb8_round_trips_linear_floats():
    rng = np.random.default_rng(0)
    srgb = rng.integers(0, 256, (7, 5, 3), dtype=np.uint8)
    from momoprt_torch.io import srgb_to_linear

    lin = srgb_to_linear(torch.from_numpy(srgb).float() / 255)
    assert np.array_equal(image_to_srgb8(lin), srgb)
    assert np.array_equal(image_to_srgb8(srgb), srgb)
    assert image_to_srgb8(np.zeros((4, 4))).shape == (4, 4, 3)
    with pytest.raises(ValueError, match=r"expected \(H, W, 3\)"):
        image_to_srgb8(np.zeros((4, 4, 2)))


@pytest.fixture(scope="module")
def astronaut():
    data = pytest.importorskip("skimage.data")
    return data.astronaut()


@needs_photo
def test_astronaut_detection_against_hand_placed_landmarks(astronaut):
    """Measured: mean 2.79 px, median 2.42 px, max 7.8 px on the 512 x 512 image (the detector box is
    91 px wide); bounds with a ~25 % margin."""
    points, visible, boxes = detect_landmarks(astronaut)
    assert points.shape == (1, 68, 2) and visible.shape == (1, 68) and boxes.shape == (1, 4)
    assert points.dtype == torch.float32 and visible.all()
    hand, _ = read_landmarks(ASTRONAUT_LANDMARKS)
    d = (points[0] - hand).norm(dim=-1)
    print(f"detector vs hand-placed astronaut landmarks: mean {d.mean():.2f} px, median {d.median():.2f}, "
          f"max {d.max():.2f}")
    assert float(d.mean()) < 3.5
    assert float(d.median()) < 3.0
    assert float(d.max()) < 10.0
    # the detector's box holds the inner face
    x0, y0, x1, _ = boxes[0].tolist()
    inner = hand[17:]
    assert (inner[:, 0] > x0).all() and (inner[:, 0] < x1).all() and (inner[:, 1] > y0).all()


@needs_photo
def test_pixel_convention_is_exact_under_integer_upscaling(astronaut):
    """Pixel replication by an odd s maps our continuous coordinates to s x them exactly, whereas dlib's
    pixel indices i map to s i + (s - 1) / 2. The predictor's box, with corners at pixel indices, is
    mapped the same way (dlib rectangle (s l + 2, ..., s r + 2) for s = 5), so the predictor samples the
    same pixels in normalised box coordinates and only its integer rounding differs: per point at most
    (s + 1) / 2 = 3 px in the big image. A missing or doubled +0.5 would shift every point by
    -+(s - 1) / 2 = 2 px; measured mean offset (0.28, 0.00) px, max 2 px."""
    s = 5
    _, _, boxes = detect_landmarks(astronaut)
    small = predict_landmarks(astronaut, boxes)[0]
    big_img = np.repeat(np.repeat(astronaut, s, 0), s, 1)
    h = (s - 1) / 2
    big = predict_landmarks(big_img, boxes * s + torch.tensor([h, h, -h, -h]))[0]
    offset = big - s * small
    print(f"mean offset after x{s} upscaling: {offset.mean(0).tolist()} px, max {offset.abs().max():.2f}")
    assert offset.abs().max() <= (s + 1) / 2
    assert offset.mean(0).abs().max() < 1.0
    # a shift by whole pixels shifts the points by exactly that much
    shifted = np.zeros((512 + 13, 512 + 7, 3), np.uint8)
    shifted[13:, 7:] = astronaut
    moved = predict_landmarks(shifted, boxes + torch.tensor([7.0, 13.0, 7.0, 13.0]))[0]
    assert torch.equal(moved - torch.tensor([7.0, 13.0]), small)


@needs_photo
def test_no_face_is_a_clear_error():
    with pytest.raises(NoFaceError, match="no face found in the 64x48 image"):
        detect_landmarks(np.full((48, 64, 3), 128, np.uint8))


@needs_photo
def test_two_faces_largest_first(astronaut):
    """The astronaut next to a half-size copy: 'largest' is the original, 'all' gives both, largest first."""
    half = astronaut[::2, ::2]
    canvas = np.zeros((512, 512 + 256, 3), np.uint8)
    canvas[:, :512] = astronaut
    canvas[:256, 512:] = half
    p_all, v_all, b_all = detect_landmarks(canvas, face="all", upsample=2)
    assert p_all.shape[0] >= 2 and v_all.shape == p_all.shape[:2]
    areas = (b_all[:, 2] - b_all[:, 0]) * (b_all[:, 3] - b_all[:, 1])
    assert (areas[:-1] >= areas[1:]).all()
    _, _, b0 = detect_landmarks(canvas, upsample=2)
    assert torch.equal(b0[0], b_all[0]) and b0[0, 2] <= 512            # the full-size face
    centres = (b_all[:, :2] + b_all[:, 2:]) / 2
    assert ((centres[:, 0] > 512) & (centres[:, 1] < 256)).any()       # the half-size copy is found too
    _, _, b1 = detect_landmarks(canvas, face=1, upsample=2)
    assert torch.equal(b1[0], b_all[1])
