"""Faces as they occur (momoprt_torch.morphable.faces_as_they_occur): determinism, ranges, sparsity,
incompatible and required blendshapes, the distance knob; on the shipped ICT-FaceKit and the synthetic
head."""

import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.morphable import faces_as_they_occur
from momoprt_torch.morphable.ict import ICT_INCOMPATIBLE_EXPRESSIONS


@pytest.fixture(scope="module")
def ict():
    return load_model("ict")


@pytest.fixture(scope="module")
def faces(ict):
    return faces_as_they_occur(ict, 2000, seed=3)


def test_shapes_dtype_and_determinism(ict, faces):
    assert faces["shape"].shape == (2000, 100) and faces["expression"].shape == (2000, 57)
    assert faces["shape"].dtype == ict.dtype and faces["sigma"].shape == (2000,)
    again = faces_as_they_occur(ict, 2000, seed=3)
    assert all(torch.equal(faces[k], again[k]) for k in faces)
    other = faces_as_they_occur(ict, 2000, seed=4)
    assert not torch.equal(faces["shape"], other["shape"])
    # face i depends on (seed, i) only: any subset, in any order, gives the same rows
    part = faces_as_they_occur(ict, seed=3, indices=[1999, 7, 0])
    assert torch.equal(part["expression"], faces["expression"][[1999, 7, 0]])
    assert torch.equal(part["shape"], faces["shape"][[1999, 7, 0]])


def test_identity_is_standard_normal_in_every_component(faces):
    s = faces["shape"].double()
    assert abs(float(s.mean())) < 0.01
    std = s.std(0)  # each of the 100 modes, 2000 draws: std within ~5 standard errors of 1
    assert float(std.min()) > 0.9 and float(std.max()) < 1.1


def test_blendshapes_are_sparse_and_in_range(ict, faces):
    e = faces["expression"]
    active = (e > 0).sum(1)
    assert int(active.min()) == 1 and int(active.max()) == 4
    assert 2.2 < float(active.float().mean()) < 2.9  # uniform count 1-4 (2.5), plus the frequent jawOpen
    assert float(e.min()) == 0.0 and float(e.max()) <= 0.6
    assert float(e.max()) > 0.59
    jaw = (e[:, ict.expression_names.index("jawOpen")] > 0).float().mean()
    assert 0.28 < float(jaw) < 0.40  # 30 % by itself, plus its share of the uniform picks
    # every blendshape occurs (none is left out of the uniform draw)
    assert bool(((e > 0).sum(0) > 0).all())


def test_incompatible_pairs_never_together_and_requirements(ict, faces):
    e = faces["expression"] > 0
    names = ict.expression_names
    assert len(ict.metadata["expression_incompatibilities"]) >= len(ICT_INCOMPATIBLE_EXPRESSIONS)
    for a, b in ict.metadata["expression_incompatibilities"]:
        assert not bool((e[:, names.index(a)] & e[:, names.index(b)]).any()), (a, b)
    close, jaw = names.index("mouthClose"), names.index("jawOpen")
    assert bool(e[:, close].any()) and not bool((e[:, close] & ~e[:, jaw]).any())
    w = faces["expression"]
    assert bool((w[:, close] <= w[:, jaw]).all())  # the lips close an open jaw, never more
    # pairs are a choice of the caller: none given, and the pair eyeBlink_L / eyeWide_L does occur together
    free = faces_as_they_occur(ict, 3000, seed=3, incompatible=[], num_active=(4, 4)).get("expression") > 0
    assert bool((free[:, names.index("eyeBlink_L")] & free[:, names.index("eyeWide_L")]).any())


def test_distance_scales_identity_and_weights(ict):
    near = faces_as_they_occur(ict, 500, sigma=0.5, seed=1)
    far = faces_as_they_occur(ict, 500, sigma=2.0, seed=1)
    assert torch.allclose(far["shape"], 4 * near["shape"])
    assert torch.equal(far["expression"] > 0, near["expression"] > 0)  # same faces, further out
    assert float(near["expression"].max()) <= 0.3 and float(far["expression"].max()) <= 1.0
    assert float(far["expression"].max()) == 1.0  # 2 * 0.6 clipped to the blendshape range
    per_face = faces_as_they_occur(ict, 3, sigma=[0.0, 1.0, 2.0], seed=1)
    assert float(per_face["shape"][0].abs().max()) == 0.0 and torch.equal(per_face["sigma"],
                                                                           torch.tensor([0.0, 1.0, 2.0]))


def test_pca_expression_model_varies_every_component():
    model = load_model("synthetic", resolution=16)
    f = faces_as_they_occur(model, 400, seed=0)
    assert model.expression_range is None
    assert bool((f["expression"] != 0).all()) and 0.85 < float(f["expression"].std()) < 1.15


@pytest.mark.parametrize("kwargs, match", [
    ({"n": -1}, "n: expected"), ({"sigma": -1.0}, "sigma"), ({"sigma": [1.0, 2.0]}, "one value per face"),
    ({"num_active": (3, 1)}, "num_active"), ({"max_weight": 0.0}, "max_weight"), ({"seed": -2}, "seed"),
    ({"frequent": {"jawOpen": 1.5}}, "probability"), ({"incompatible": [("jawOpen",)]}, "pairs"),
])
def test_bad_input(ict, kwargs, match):
    args = {"n": 3, **kwargs}
    with pytest.raises(ValueError, match=match):
        faces_as_they_occur(ict, args.pop("n"), **args)


def test_training_sets_of_faces(ict):
    from momoprt_torch.prt.dataset import SAMPLE_FACE, training_coefficients, training_set_settings

    c = training_coefficients(ict, n=40, k=0, seed=2, faces_fraction=1.0, faces_sigma=(0.5, 2.0))
    assert int(c["sample_type"][0]) == 0 and bool((c["shape"][0] == 0).all())  # k = 0: one corner, the mean
    assert bool((c["sample_type"][1:] == SAMPLE_FACE).all())
    assert bool((c["shape"][1:] != 0).all())  # every identity mode varies
    rms = c["shape"][1:].pow(2).mean(1).sqrt()
    assert 0.3 < float(rms.min()) and float(rms.max()) < 2.6  # distances drawn from [0.5, 2]
    active = (c["expression"][1:] > 0).sum(1)
    assert int(active.min()) >= 1 and int(active.max()) <= 4
    part = training_coefficients(ict, n=40, k=0, seed=2, faces_fraction=1.0, faces_sigma=(0.5, 2.0),
                                 indices=[7])
    assert torch.equal(part["expression"][0], c["expression"][7])
    half = training_coefficients(ict, n=400, k=0, seed=2, faces_fraction=0.5)
    share = float((half["sample_type"] == SAMPLE_FACE).float().mean())
    assert 0.4 < share < 0.6
    # only sets that use faces record the sampler (older sets keep their cache keys)
    plain = training_set_settings(ict, n=8, k=1)["samples"]
    faces = training_set_settings(ict, n=8, k=0, faces_fraction=1.0)["samples"]
    assert (
        "faces_fraction" not in plain and faces["faces_version"] >= 1 and faces["faces_sigma"] == [0.0, 2.0]
    )
    with pytest.raises(ValueError, match="faces_fraction"):
        training_coefficients(ict, n=4, faces_fraction=2.0)
    with pytest.raises(ValueError, match="faces_sigma"):
        training_coefficients(ict, n=4, faces_fraction=1.0, faces_sigma=(2.0, 1.0))
