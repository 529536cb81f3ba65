import math
import time
import warnings

import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.checks import ShapeError
from momoprt_torch.morphable import MorphableModel
from momoprt_torch.morphable.synthetic import SYNTHETIC_REGIONS, synthetic_model


@pytest.fixture(scope="module")
def model():
    return load_model("synthetic")


def test_synthetic_sizes_and_determinism(model):
    assert model.num_vertices >= 10_000
    assert model.num_shape >= 20 and model.num_expression >= 5 and model.num_color >= 10
    assert int(model.landmark_mask.sum()) == 68
    assert set(SYNTHETIC_REGIONS) == set(model.region_names)
    again = load_model("synthetic")
    assert torch.equal(again.shape_basis, model.shape_basis)
    assert again.model_hash() == model.model_hash()
    assert synthetic_model(seed=1).model_hash() != model.model_hash()


def test_synthetic_builds_fast():
    synthetic_model()  # warm caches
    # CPU time of one thread: robust to other jobs sharing the cores (wall time is not, and idle OpenMP
    # threads spinning for a busy core inflate the process time of a multi-threaded run).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        t = time.process_time()
        synthetic_model(seed=3)
        assert time.process_time() - t < 3.0
    finally:
        torch.set_num_threads(threads)


def test_resolution_knob():
    small = synthetic_model(resolution=24)
    assert small.num_vertices == 24 * 32 + 2 and small.num_faces == 2 * 24 * 32


def test_units_and_orientation(model):
    v = model()[0]
    height = float(v[:, 1].max() - v[:, 1].min())
    assert 180 < height < 300  # millimetres
    n = model.vertex_normals(v)
    front = int(v[:, 2].argmax())
    assert n[front, 2] > 0.8  # the frontmost point (nose) faces +z
    assert model.region("nose")[front]
    assert v[model.landmarks[30], 2] > v[model.landmarks[36], 2] + 10
    c = v.mean(0)
    assert ((n * (v - c)).sum(-1) > 0).float().mean() > 0.98  # outward winding


def test_concavities_exist(model):
    # eye sockets lie behind the brow and the nose tip; the nasolabial region is behind the cheek
    v = model()[0]
    lm = model.landmarks
    eye_inner = v[lm[39], 2]
    assert v[lm[30], 2] - eye_inner > 15  # nose protrudes well beyond the inner eye corner
    assert v[lm[19], 2] > v[lm[37], 2]  # brow in front of the upper lid


def test_forward_shapes_partial_coefficients_and_batch(model):
    out = model(torch.zeros(3, 5), torch.zeros(3, 2))
    assert out.shape == (3, model.num_vertices, 3)
    torch.testing.assert_close(out[0], model.mean)
    s = torch.zeros(1, model.num_shape)
    s[0, 0] = 1.0
    torch.testing.assert_close(model(s)[0] - model.mean, model.shape_basis[..., 0])
    assert model(torch.zeros(4)).shape[0] == 1


def test_bases_are_pca_orthogonal_and_sorted_by_variance(model):
    # PCA bases scaled by their standard deviations: columns are mutually orthogonal (so coefficients are
    # uncorrelated over the population) and their norms (the stds) fall; measured off-diagonal cosines < 1e-6
    for basis in (model.shape_basis, model.expression_basis, model.albedo_basis):
        b = basis.flatten(0, 1).double()
        gram = b.T @ b
        norms = gram.diagonal().sqrt()
        cos = gram / (norms[:, None] * norms[None, :])
        off = cos - torch.eye(len(norms), dtype=cos.dtype)
        assert off.abs().max() < 1e-4, off.abs().max()
        assert (norms[:-1] >= norms[1:] * (1 - 1e-6)).all()  # sorted by variance


@pytest.mark.parametrize("sigma", [5.0, -5.0])
def test_extreme_coefficients_finite(model, sigma):
    s = torch.full((2, model.num_shape), sigma)
    e = torch.full((2, model.num_expression), sigma)
    v = model(s, e)
    n = model.vertex_normals(v)
    assert torch.isfinite(v).all() and torch.isfinite(n).all()
    a = model.albedo(torch.full((1, model.num_color), sigma))
    assert torch.isfinite(a).all()


def test_albedo_linear_rgb_and_sampling(model):
    a = model.albedo()
    assert a.shape == (1, model.num_vertices, 3)
    assert 0.1 < float(a.mean()) < 0.6  # linear skin is darker than its sRGB look
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    c1, c2 = model.sample(g1, batch=4, sigma=2.0), model.sample(g2, batch=4, sigma=2.0)
    assert all(torch.equal(c1[k], c2[k]) for k in c1)
    assert c1["shape"].shape == (4, model.num_shape)
    assert 1.2 < float(c1["shape"].std()) < 2.8
    limited = model.sample(torch.Generator().manual_seed(0), batch=2, num_shape=3)
    assert (limited["shape"][:, 3:] == 0).all()


def test_gradients_flow(model):
    s = torch.zeros(1, 4, requires_grad=True)
    model(s).sum().backward()
    assert s.grad is not None and torch.isfinite(s.grad).all()


def test_float64_and_state_dict(model):
    m64 = load_model("synthetic", dtype="float64")
    assert m64.mean.dtype == torch.float64 and m64.faces.dtype == torch.int64
    assert m64.model_hash() == model.model_hash()
    clone = MorphableModel(model.mean * 0, model.shape_basis * 0, model.expression_basis * 0, model.faces,
                           albedo_mean=model.albedo_mean * 0, albedo_basis=model.albedo_basis * 0,
                           regions={n: model.region(n) for n in model.region_names})
    clone.load_state_dict(model.state_dict())
    assert torch.equal(clone.mean, model.mean) and torch.equal(clone.landmarks, model.landmarks)


def test_subset_reindexes_faces_and_reports_landmarks(model):
    face = model.subset(regions=["face"])
    assert face.num_vertices < model.num_vertices
    assert int(face.faces.max()) < face.num_vertices
    src = torch.tensor(face.metadata["source_vertices"])
    torch.testing.assert_close(face.mean, model.mean[src])
    ok = face.landmarks >= 0
    torch.testing.assert_close(face.mean[face.landmarks[ok]], model.mean[model.landmarks[ok]])
    with pytest.warns(UserWarning, match="landmarks"):
        nose = model.subset(regions=["nose"])
    assert int(nose.landmark_mask.sum()) < 68
    mask = torch.zeros(model.num_vertices, dtype=torch.bool)
    mask[:100] = True
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tiny = model.subset(vertices=mask)
    assert tiny.num_vertices <= 100
    with pytest.raises(KeyError, match="expected one of"):
        model.subset(regions=["ears"])


def test_bad_input(model):
    with pytest.raises(ShapeError, match="at most"):
        model(torch.zeros(1, model.num_shape + 1))
    with pytest.raises(ValueError, match="finite"):
        model(torch.tensor([[float("nan")]]))
    with pytest.raises(ShapeError, match="batch size"):
        model(torch.zeros(2, 3), torch.zeros(3, 3))
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_model("/nonexistent/model.h5")
    with pytest.raises(ValueError, match="needs a path"):
        load_model("bfm2017")
    with pytest.raises(ValueError, match="num_shape"):
        synthetic_model(num_shape=500)


def test_summary(model):
    s = model.summary()
    assert s["vertices"] == model.num_vertices and len(s["hash"]) == 16
    assert math.isfinite(sum(s["extent_mm"]))


def test_synthetic_hash_does_not_depend_on_thread_count():
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = synthetic_model(resolution=96).model_hash()
        torch.set_num_threads(2)
        two = synthetic_model(resolution=96).model_hash()
    finally:
        torch.set_num_threads(threads)
    assert one == two
