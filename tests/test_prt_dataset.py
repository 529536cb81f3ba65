"""Training-set generation: samples, shard contract, reader, resume after a kill, refusal to mix."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.morphable import MorphableModel
from momoprt_torch.prt import (
    TrainingSet,
    TrainingSetError,
    bake_training_set,
    training_coefficients,
    training_set_dir,
    training_set_settings,
)
from momoprt_torch.prt.dataset import (
    SAMPLE_CORNER,
    SAMPLE_GAUSSIAN,
    SAMPLE_UNIFORM,
    model_vertices,
    shard_name,
)

TINY = {"bands": 3, "kind": "matrix", "num_rays": 32, "n": 7, "k": 1, "seed": 0, "shard_size": 3}


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    # many small torch kernels (model building, coefficients): 1 thread is much faster on a busy 2-core box
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def model(_one_torch_thread):
    return load_model("synthetic", resolution=12)


@pytest.fixture(scope="module")
def other_model():
    return load_model("synthetic", resolution=12, seed=1)


def _blendshape_model(model):
    return MorphableModel(model.mean, model.shape_basis, model.expression_basis.abs() * 0.3, model.faces,
                          name="blend", expression_range=(0.0, 1.0))


def _same_sets(a: Path, b: Path) -> bool:
    x, y = TrainingSet(a).load_all(), TrainingSet(b).load_all()
    return x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)


# ------------------------------------------------------------------------------------------ samples
def test_hypercube_corners_then_random_samples(model):
    c = training_coefficients(model, n=80, k=3, seed=0)
    assert c["shape"].shape == (80, model.num_shape) and c["expression"].shape == (80, model.num_expression)
    assert c["shape"].dtype == torch.float32 and c["index"].tolist() == list(range(80))
    corners = c["sample_type"] == SAMPLE_CORNER
    assert int(corners.sum()) == 64 and bool(corners[:64].all())
    cs, ce = c["shape"][:64], c["expression"][:64]
    assert set(cs[:, :3].unique().tolist()) == {-2.0, 2.0} and bool((cs[:, 3:] == 0).all())
    assert set(ce[:, :3].unique().tolist()) == {-2.0, 2.0} and bool((ce[:, 3:] == 0).all())
    assert torch.unique(torch.cat([cs[:, :3], ce[:, :3]], 1), dim=0).shape[0] == 64  # all distinct corners
    rand = c["sample_type"][64:]
    assert set(rand.tolist()) <= {SAMPLE_GAUSSIAN, SAMPLE_UNIFORM}
    uni = c["sample_type"] == SAMPLE_UNIFORM
    assert bool((c["shape"][uni].abs() <= 2).all())
    assert bool((c["shape"][64:, 10:] == 0).all())  # random samples vary the first 10 components


def test_samples_are_deterministic_and_independent_of_which_are_computed(model):
    a = training_coefficients(model, n=200, k=2, seed=5)
    b = training_coefficients(model, n=200, k=2, seed=5, indices=[150, 3, 77])
    for key in ("shape", "expression", "sample_type"):
        assert torch.equal(b[key], a[key][[150, 3, 77]])
    c = training_coefficients(model, n=200, k=2, seed=6)
    assert torch.equal(c["shape"][:16], a["shape"][:16]) and not torch.equal(c["shape"][16:], a["shape"][16:])
    types = a["sample_type"][16:]
    assert 0.3 < float((types == SAMPLE_UNIFORM).double().mean()) < 0.7


def test_blendshape_models_use_corners_inside_the_weight_range(model):
    blend = _blendshape_model(model)
    c = training_coefficients(blend, n=120, k=3, seed=0)
    assert set(c["expression"][:64, :3].unique().tolist()) == {0.0, 1.0}
    assert set(c["shape"][:64, :3].unique().tolist()) == {-2.0, 2.0}
    assert bool(((c["expression"] >= 0) & (c["expression"] <= 1)).all())
    custom = training_coefficients(blend, n=64, k=3, expression_corners=(0.0, 0.6))
    assert custom["expression"][:, :3].unique().tolist() == pytest.approx([0.0, 0.6])


def test_bad_sample_options_raise(model):
    with pytest.raises(ValueError, match="n"):
        training_coefficients(model, n=0)
    with pytest.raises(ValueError, match="uniform_fraction"):
        training_coefficients(model, n=5, uniform_fraction=2.0)
    with pytest.raises(ValueError, match="indices"):
        training_coefficients(model, n=5, indices=[7])


def test_model_vertices_match_the_model(model):
    c = training_coefficients(model, n=70, k=3)
    v = model_vertices(model, c["shape"][69], c["expression"][69])
    torch.testing.assert_close(v.float(), model(c["shape"][69:70], c["expression"][69:70])[0], atol=1e-4,
                               rtol=0)


# ------------------------------------------------------------------------------------------ shards and reader
def test_shard_contract_and_reader(model, tmp_path):
    mask = model.region_mask(["face"])
    ts = bake_training_set(model, tmp_path / "set", vertex_mask=mask, progress=False, **TINY)
    assert isinstance(ts, TrainingSet) and ts.complete and ts.num_samples == 7 and ts.num_shards == 3
    assert [p.name for p in ts.shard_paths] == ["shard_00000.safetensors", "shard_00001.safetensors",
                                                "shard_00002.safetensors"]
    nv = int(mask.sum())
    assert ts.num_vertices == nv < model.num_vertices and ts.kind == "matrix" and ts.coeff_dim == 81
    manifest = json.loads((tmp_path / "set" / "manifest.json").read_text())
    assert (manifest["settings"] == ts.settings
            and [s["file"] for s in manifest["shards"]] == [p.name for p in ts.shard_paths])
    assert ts.settings["model"]["hash"] == model.model_hash()
    assert ts.settings["bake"]["num_rays"] == 32 and ts.settings["samples"]["seed"] == 0
    shards = ts.iter_shards()
    assert not isinstance(shards, (list, tuple))  # a generator: one shard at a time
    counts = []
    for i, s in enumerate(shards):
        n = len(ts.shard_range(i))
        counts.append(n)
        assert s["shape"].shape == (n, model.num_shape) and s["shape"].dtype == torch.float32
        assert s["expression"].shape == (n, model.num_expression)
        assert s["transfer"].shape == (n, nv, 81) and s["transfer"].dtype == torch.float32
        assert s["ao"].shape == (n, nv) and s["index"].dtype == torch.int64
        assert s["index"].tolist() == list(ts.shard_range(i))
        assert torch.equal(s["vertex_index"], torch.nonzero(mask).squeeze(1))
        assert bool(torch.isfinite(s["transfer"]).all())
    assert counts == [3, 3, 1]
    header = ts.read_header(1)
    assert header["shard"] == "1" and json.loads(header["settings"]) == ts.settings
    versions = json.loads(header["versions"])
    assert {"torch", "embreex", "numpy", "momoprt_torch"} <= set(versions)
    # the baked transfer of a sample is the single-shape bake of that sample
    from momoprt_torch.prt import bake_transfer
    from momoprt_torch.prt.sampling import sample_seed

    s1 = ts.load_shard(1)
    v = model_vertices(model, s1["shape"][2], s1["expression"][2])
    single = bake_transfer(v, model.faces, kind="matrix", num_rays=32,
                           vertex_mask=mask, seed=sample_seed(0, 5), progress=False)
    assert torch.equal(s1["transfer"][2], single.transfer.reshape(nv, 81)) and torch.equal(
        s1["ao"][2], single.ao
    )
    all_ = ts.load_all()
    assert all_["transfer"].shape == (7, nv, 81)
    assert ts.verify()["complete"]


def test_check_model_refuses_another_model(model, other_model, tmp_path):
    ts = bake_training_set(model, tmp_path / "set", progress=False, **TINY)
    ts.check_model(model)
    other = other_model
    with pytest.raises(TrainingSetError, match=f"hash {ts.model_hash}.*{other.model_hash()}"):
        ts.check_model(other)


def test_worker_split_union_is_bitwise_the_single_bake(model, tmp_path):
    bake_training_set(model, tmp_path / "one", progress=False, **TINY)
    first = bake_training_set(model, tmp_path / "split", progress=False, worker_index=1, worker_count=2,
                              **TINY)
    assert not first.complete and first.missing_shards() == [0, 2]
    with pytest.raises(TrainingSetError, match="incomplete.*0, 2"):
        list(first.iter_shards())
    assert len(list(first.iter_shards(allow_incomplete=True))) == 1
    second = bake_training_set(model, tmp_path / "split", progress=False, worker_index=0, worker_count=2,
                               **TINY)
    assert second.complete and first.complete  # a live view of the folder
    assert _same_sets(tmp_path / "one", tmp_path / "split")
    with pytest.raises(ValueError, match="worker_index"):
        bake_training_set(model, tmp_path / "x", worker_index=2, worker_count=2, **TINY)


def test_two_processes_bake_the_same_set_as_one(model, tmp_path):
    """With a pool every shape is split into >= 4 work items per process (more than the settings' chunk),
    which must not change a bit."""
    opts = dict(TINY, num_rays=16)  # few rays: the settings' chunk holds every vertex of a shape
    bake_training_set(model, tmp_path / "one", progress=False, **opts)
    bake_training_set(model, tmp_path / "two", progress=False, workers=2, **opts)
    assert _same_sets(tmp_path / "one", tmp_path / "two")


def test_vector_kind_and_bands_4_shards(model, tmp_path):
    ts = bake_training_set(model, tmp_path / "vec", progress=False,
                           **{**TINY, "kind": "vector", "bands": 4, "n": 2})
    s = ts.load_shard(0)
    assert s["transfer"].shape == (2, model.num_vertices, 16) and ts.coeff_dim == 16


def test_training_set_dir_keys_model_and_settings(model, other_model, tmp_path):
    a = training_set_dir(tmp_path, model, dict(TINY))
    assert a == training_set_dir(tmp_path, model, training_set_settings(model, **TINY))
    assert a.parent == tmp_path and model.model_hash() in a.name
    assert training_set_dir(tmp_path, model, {**TINY, "num_rays": 64}) != a
    assert training_set_dir(tmp_path, other_model, dict(TINY)) != a


# ------------------------------------------------------------------------------------------ resume
def test_resume_skips_finished_shards(model, tmp_path):
    out = tmp_path / "set"
    bake_training_set(model, out, progress=False, **TINY)
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("shard_*")}
    events = []
    bake_training_set(model, out, progress=False, callback=lambda e, **kw: events.append(e), **TINY)
    assert events == ["shard_skipped"] * 3
    assert stamps == {p.name: p.stat().st_mtime_ns for p in out.glob("shard_*")}


_KILL_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    from momoprt_torch import load_model
    from momoprt_torch.prt import bake_training_set
    out, event, shard, after = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    seen = []
    def hook(e, **info):
        if e == event and info.get("shard") == shard:
            seen.append(1)
            if len(seen) == after:
                os.kill(os.getpid(), signal.SIGKILL)  # a real crash: no cleanup, no finally blocks
    bake_training_set(load_model("synthetic", resolution=12), out, progress=False, callback=hook,
                      bands=3, kind="matrix", num_rays=32, n=7, k=1, seed=0, shard_size=3)
""")


def _run_and_kill(out, event, shard, after):
    proc = subprocess.run([sys.executable, "-c", _KILL_SCRIPT, str(out), event, str(shard), str(after)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == -signal.SIGKILL, proc.stderr


def test_killed_in_the_middle_of_a_shard_resumes_to_the_same_bits(model, tmp_path):
    ref = tmp_path / "ref"
    bake_training_set(model, ref, progress=False, **TINY)
    out = tmp_path / "killed"
    _run_and_kill(out, "sample_done", shard=1, after=2)  # 2 of the 3 samples of shard 1 baked
    assert (out / shard_name(0)).exists() and not (out / shard_name(1)).exists()
    assert not list(out.glob(".*tmp*")) and not (out / shard_name(2)).exists()
    stamp = (out / shard_name(0)).stat().st_mtime_ns
    events = []
    ts = bake_training_set(model, out, progress=False,
                           callback=lambda e, **kw: events.append((e, kw.get("shard"))), **TINY)
    assert ("shard_skipped", 0) in events and ("shard_done", 1) in events and ("shard_done", 2) in events
    assert (out / shard_name(0)).stat().st_mtime_ns == stamp
    assert ts.complete and _same_sets(ref, out)


def test_killed_between_write_and_rename_leaves_no_shard_and_resumes(model, tmp_path):
    ref = tmp_path / "ref"
    bake_training_set(model, ref, progress=False, **TINY)
    out = tmp_path / "killed"
    _run_and_kill(out, "shard_tmp_written", shard=0, after=1)
    assert not (out / shard_name(0)).exists()
    leftovers = list(out.glob(f".{shard_name(0)}.tmp.*"))
    assert len(leftovers) == 1  # the complete-but-unrenamed temporary
    ts = bake_training_set(model, out, progress=False, **TINY)
    assert not list(out.glob(".*tmp*")) and ts.complete and _same_sets(ref, out)


def test_a_live_writers_temporary_is_left_alone_a_dead_ones_removed(model, tmp_path):
    # two processes baking into one shared cache (reproduce jobs=2): the temporary file of one that is still
    # writing is not the leftover of a crash
    out = tmp_path / "shared"
    bake_training_set(model, out, progress=False, **TINY)
    live = out / f".{shard_name(0)}.tmp.{os.getppid()}.0123abcd"  # the parent process runs
    dead = out / f".{shard_name(0)}.tmp.999999999.0123abcd"
    live.write_bytes(b"being written")
    dead.write_bytes(b"partial")
    ts = bake_training_set(model, out, progress=False, **TINY)
    assert ts.complete and live.is_file() and not dead.exists()


def test_corrupt_or_truncated_shard_is_detected_and_rebaked(model, tmp_path):
    out = tmp_path / "set"
    bake_training_set(model, out, progress=False, **TINY)
    good = TrainingSet(out).load_shard(1)
    raw = (out / shard_name(1)).read_bytes()
    (out / shard_name(1)).write_bytes(raw[: len(raw) // 2])  # truncated
    data = bytearray((out / shard_name(2)).read_bytes())
    data[-5] ^= 0xFF  # one flipped byte in the tensor data
    (out / shard_name(2)).write_bytes(bytes(data))
    ts = TrainingSet(out)
    with pytest.raises(TrainingSetError, match="unreadable"):
        ts.load_shard(1)
    with pytest.raises(TrainingSetError, match="checksum"):
        ts.load_shard(2)
    with pytest.warns(UserWarning, match="baking it again"):
        bake_training_set(model, out, progress=False, **TINY)
    again = TrainingSet(out).load_shard(1)
    assert all(torch.equal(good[k], again[k]) for k in good)  # (header key order may differ, not the data)
    assert TrainingSet(out).verify()["complete"]


# ------------------------------------------------------------------------------------------ refusal
def test_mismatched_settings_or_model_are_refused(model, other_model, tmp_path):
    out = tmp_path / "set"
    bake_training_set(model, out, progress=False, worker_index=0, worker_count=3, **TINY)
    with pytest.raises(TrainingSetError, match=r"bake\.num_rays: 32 != 64"):
        bake_training_set(model, out, progress=False, **{**TINY, "num_rays": 64})
    with pytest.raises(TrainingSetError, match="model.hash"):
        bake_training_set(other_model, out, progress=False, **TINY)
    with pytest.raises(TrainingSetError, match="vertices"):
        bake_training_set(model, out, progress=False, vertex_mask=model.region_mask(["face"]), **TINY)
    # a shard from another set dropped into the folder is refused too, by the bake and by the reader
    other = tmp_path / "other"
    bake_training_set(model, other, progress=False, **{**TINY, "seed": 1})
    (out / shard_name(1)).write_bytes((other / shard_name(1)).read_bytes())
    with pytest.raises(TrainingSetError, match="samples.seed: 1 != 0"):
        bake_training_set(model, out, progress=False, **TINY)
    with pytest.raises(TrainingSetError, match="refusing to mix"):
        TrainingSet(out).load_shard(1)


def test_reader_errors_are_clear(tmp_path):
    with pytest.raises(TrainingSetError, match="not a training set"):
        TrainingSet(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(TrainingSetError, match="unreadable manifest"):
        TrainingSet(tmp_path)
