"""Bad inputs found by the probe of issue #15 (item 4) and #14 (item 6): each gets a clear, early error
naming the argument, or a correct result. ``docs/robustness.md`` lists every case with its test here."""

import contextlib
import copy
import dataclasses
import importlib.util
import json
import os
import pwd
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import SafetensorError

from momoprt_torch.checks import ShapeError
from momoprt_torch.fitting import (
    FitError,
    Fitter,
    LandmarkError,
    Schedule,
    Stage,
    default_camera,
    fit,
    pose_from_landmarks,
    write_landmarks,
)
from momoprt_torch.io import write_image
from momoprt_torch.mesh import vertex_normals
from momoprt_torch.prt import TrainingSetError, bake_training_set, bake_transfer
from momoprt_torch.rendering import Camera, render
from momoprt_torch.sh import side_light
from momoprt_torch.transfer import CheckpointError, TransferRegression

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------------------------ half precision
def test_fp16_vertex_normals_match_float32(model):
    n32 = vertex_normals(model.mean, model.faces)
    n16 = vertex_normals(model.mean.half(), model.faces)
    assert n16.dtype == torch.float16
    # fp16 squares of mm lengths overflow: the fallback +z came back for most vertices before the fix
    assert float((n16.float() - n32).norm(dim=-1).max()) < 1e-2


def test_fp16_render_matches_float32(model):
    cam = default_camera(model, 32)
    ref = render(model.mean, model.faces, model.albedo(), side_light(), cam).image
    half = render(model.mean.half(), model.faces, model.albedo().half(), side_light().half(),
                  cam.to(dtype=torch.float16)).image
    assert half.dtype == torch.float16 and float((half.float() - ref).abs().max()) < 1e-2


def test_fit_refuses_a_half_precision_model(model):
    with pytest.raises(TypeError, match="model: fitting needs a float32 or float64 model, got torch.float16"):
        Fitter(copy.deepcopy(model).half(), default_camera(model, 16))


# ------------------------------------------------------------------------------------------ fitter options
@pytest.mark.parametrize("options, match", [
    ({"illumination": {"max_pixels": 0}}, r"illumination.max_pixels: expected an int >= 9"),
    ({"illumination": {"max_pixel": 100}}, r"illumination: unknown option\(s\) \['max_pixel'\]"),
    ({"illumination": {"prior_weight": -1.0}}, r"illumination.prior_weight: expected a number >= 0"),
    ({"illumination": {"saturation": float("nan")}}, r"illumination.saturation"),
    ({"full_prt": {"num_ray": 16}}, r"full_prt: unknown option\(s\) \['num_ray'\]"),
    ({"full_prt": {"rebake_every": 0}}, r"full_prt.rebake_every: expected an int >= 1"),
    ({"full_prt": {"regions": []}}, r"full_prt.regions: expected region names"),
    ({"coefficient_bound": -1.0}, r"coefficient_bound: expected a number > 0"),
    ({"coefficient_bound": float("nan")}, r"coefficient_bound"),
    ({"image_regions": []}, r"image_regions: expected region names"),
    ({"batch_size": 0}, r"batch_size: expected an int >= 1"),
])
def test_fitter_options_are_validated_up_front(model, options, match):
    with pytest.raises(ValueError, match=match):
        Fitter(model, default_camera(model, 16), **options)


@pytest.mark.parametrize("kwargs, match", [
    ({"lr": {"shape": float("nan")}}, r"lr.shape: expected a number > 0, got nan"),
    ({"lr": {"translation": -1.0}}, r"lr.translation: expected a number > 0"),
    ({"lr_decay": 0.0}, r"lr_decay"),
    ({"window": 0}, r"window: expected an int >= 1"),
    ({"stages": [{"name": "a", "lr_scale": float("nan")}]}, r"stage 'a': lr_scale: expected a number > 0"),
    ({"stages": [{"name": "a", "iterations": -1}]}, r"stage 'a': iterations: expected an int >= 0"),
    ({"lbfgs": {"lr": float("nan")}}, r"lbfgs.lr"),
])
def test_schedule_options_are_validated(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Schedule(**{"stages": [], **kwargs})


# ------------------------------------------------------------------------------------------ landmarks (#14.6)
@pytest.fixture(scope="module")
def scene(model):
    cam = default_camera(model, 32)
    c = model.sample(torch.Generator().manual_seed(0), sigma=0.5)
    verts = model(c["shape"], c["expression"])
    target = render(verts, model.faces, model.albedo(c["color"]), side_light(), cam).image
    lm = cam.project_points(verts[:, model.landmarks])[0]
    return {"camera": cam, "target": target, "landmarks": lm}


@pytest.mark.parametrize("case, match", [
    ("zeros", "collapsed landmarks"),
    ("point", "collapsed landmarks"),
    ("outside", r"0 of the 68 given points lie inside the 32x32 image"),
])
def test_failed_detector_landmarks_are_refused_before_fitting(model, scene, case, match):
    lm = {"zeros": torch.zeros(68, 2), "point": torch.full((68, 2), 16.0),
          "outside": scene["landmarks"] + 1000.0}[case]
    # before the fix: POSIT put the face at a depth of 1e12 mm and the fit returned a black image
    with pytest.raises(LandmarkError, match=match):
        fit(scene["target"], model, scene["camera"], lm, schedule="fast", progress=False)
    with pytest.raises(LandmarkError, match=match):
        fit(scene["target"], model, scene["camera"], lm, schedule="fast", init_pose="none", progress=False)
    # the pose solve alone: collapsed points are a LandmarkError, points outside the image are not usable
    with pytest.raises(ValueError, match="collapsed landmarks" if case != "outside" else
                       r"need at least 4 valid landmarks \(finite, on the model, visible, inside the "
                       r"32x32 image\)"):
        pose_from_landmarks(model.mean[model.landmarks], lm, scene["camera"])


def test_pose_behind_the_camera_is_refused(model, scene):
    # an orthographic camera keeps the current depth: here the head is 1 m behind it
    ortho = Camera.create(0.12, translation=[0.0, 0.0, -1000.0], width=32, height=32, orthographic=True)
    pts = model.mean[model.landmarks]
    with pytest.raises(LandmarkError, match="no pose in front of the camera"):
        pose_from_landmarks(pts, scene["landmarks"], ortho)


def test_wrong_number_of_visibility_flags(model, scene):
    with pytest.raises(ShapeError, match=r"landmarks_visible: expected shape \(\.\.\., 68\), got \(67,\)"):
        fit(scene["target"], model, scene["camera"], scene["landmarks"], torch.ones(67, dtype=torch.bool),
            schedule="fast", progress=False)


def test_all_missing_landmarks_still_mean_no_landmarks(model, scene):
    with pytest.warns(UserWarning, match="no pose from the landmarks"):
        res = fit(scene["target"], model, scene["camera"], torch.full((68, 2), float("nan")),
                  schedule=Schedule(stages=[Stage("p", 2, ("color",), {"image": 1.0})]), progress=False)
    res.check()


def test_a_model_with_too_few_landmarks_still_only_warns(model, scene):
    few = copy.deepcopy(model)
    few.landmarks[3:] = -1  # three landmarks on the model: no pose, but the targets are fine
    with pytest.warns(UserWarning, match=r"need at least 4 valid landmarks \(.*\), got 3"):
        fit(scene["target"], few, scene["camera"], scene["landmarks"],
            schedule=Schedule(stages=[Stage("p", 1, ("color",), {"image": 1.0})]), progress=False)


def test_a_fit_that_loses_the_face_raises(model, scene):
    res = fit(scene["target"], model, scene["camera"], init={"translation": [5000.0, 0.0, 0.0]},
              init_pose="none", schedule=Schedule(stages=[Stage("p", 1, ("color",), {"image": 1.0})]),
              progress=False)
    assert int(res.mask.sum()) == 0  # the face is out of view: a black image
    with pytest.raises(FitError, match=r"no face pixel left in the fitted image of batch element\(s\) \[0\]"):
        res.check()
    bad = dataclasses.replace(res, translation=torch.full_like(res.translation, float("nan")))
    with pytest.raises(FitError, match=r"non-finite parameters \['translation'\]"):
        bad.check(require_face=False)


def _fit_config(tmp_path, *overrides):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="fit",
                       overrides=["model=synthetic", "model.resolution=24", "fit=fast", "target.num_rays=32",
                                                     "progress=false", f"paths.output_dir={tmp_path}",
                                                     *overrides])


def _fit_script():
    spec = importlib.util.spec_from_file_location("_fit_script", ROOT / "scripts" / "fit.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fit_script_refuses_width_0(tmp_path):
    with pytest.raises(ValueError, match="width: expected an int >= 1 or None, got 0"):
        _fit_script().run(_fit_config(tmp_path, "width=0", "shadings=[local]"))
    assert not (tmp_path / "local").exists()


def test_fit_script_refuses_collapsed_landmarks_before_any_work(tmp_path, scene):
    write_image(tmp_path / "photo.png", scene["target"][0])
    write_landmarks(tmp_path / "photo.json", torch.zeros(68, 2))
    # the missing checkpoint would fail first if the landmarks were checked after loading the transfer
    cfg = _fit_config(tmp_path / "out", "width=32", "shadings=[momo_prt]",
                      f"target.image={tmp_path / 'photo.png'}",
                      f"target.landmarks={tmp_path / 'photo.json'}",
                      f"momo_prt.checkpoint={tmp_path / 'none.st'}")
    with pytest.raises(LandmarkError, match="collapsed landmarks"):
        _fit_script().run(cfg)
    assert not (tmp_path / "out" / "momo_prt").exists()


# ------------------------------------------------------------------------------------ NaN / degenerate inputs
@pytest.fixture(scope="module")
def regression(model):
    g = torch.Generator().manual_seed(0)
    basis = 0.01 * torch.randn(3, model.num_vertices, 81, generator=g)
    basis[-1] += torch.eye(9).reshape(81)
    return TransferRegression(model.num_vertices, 3, "matrix", [("shape", 0), ("expression", 0)], basis=basis)


def _with(x, index, value):
    x = x.clone()
    x[index] = value
    return x


NAN = float("nan")


def test_transfer_regression_refuses_nan_theta_normals_and_light(model, regression):
    n = model.vertex_normals(model.mean).unsqueeze(0)
    ok = torch.zeros(1, 2)
    light = side_light()
    with pytest.raises(ValueError, match="theta: expected finite values, found 1 NaN/inf"):
        regression(torch.tensor([[NAN, 0.0]]))
    with pytest.raises(ValueError, match="theta: expected finite values"):
        regression.irradiance(torch.tensor([[0.0, NAN]]), light, n)
    with pytest.raises(ValueError, match=r"normals: expected unit vectors, found 1 .*1 NaN/inf"):
        regression.irradiance(ok, light, _with(n, (0, 5, 1), NAN))
    # zero normals shaded every vertex with the same constant before
    with pytest.raises(ValueError,
                       match=rf"normals: expected unit vectors, found {model.num_vertices} .*zero"):
        regression.irradiance(ok, light, torch.zeros_like(n))
    with pytest.raises(ValueError, match="light: expected finite values"):
        regression.irradiance(ok, _with(light, (4, 0), NAN), n)
    with pytest.raises(ShapeError, match=r"theta: expected shape \(B, 2\) with B >= 1"):
        regression(torch.zeros(0, 2))


def test_render_refuses_nan_transfer_and_bad_normals(model, regression):
    cam = default_camera(model, 24)
    alb = model.albedo()
    t = regression(torch.zeros(1, 2)).detach()
    with pytest.raises(ValueError, match="transfer: expected finite values"):
        render(model.mean, model.faces, alb, side_light(), cam, shading="full_prt",
               transfer=_with(t, (0, 0), NAN))
    with pytest.raises(ValueError, match="theta: expected finite values"):
        render(model.mean, model.faces, alb, side_light(), cam, shading="momo_prt", transfer=regression,
               theta=torch.tensor([[NAN, 0.0]]))
    n = model.vertex_normals(model.mean)
    for bad in (torch.zeros_like(n), _with(n, (3, 0), NAN)):  # silently shaded as +z before
        with pytest.raises(ValueError, match="normals: expected unit vectors"):
            render(model.mean, model.faces, alb, side_light(), cam, normals=bad)


@pytest.mark.parametrize("field, value, match", [
    ("translation", torch.full((1, 3), NAN), "translation: expected finite values"),
    ("rotation", torch.zeros(1, 3, 3), r"rotation: expected proper rotation matrices"),
    ("rotation", torch.diag(torch.tensor([1.0, 1.0, -1.0])).unsqueeze(0),
     r"rotation: expected proper rotation"),
    ("focal", torch.full((1, 2), NAN), "focal: expected finite values"),
    ("near", NAN, r"near: expected a finite value > 0"),
])
def test_degenerate_cameras_are_refused(model, field, value, match):
    cam = default_camera(model, 16)  # each of these rendered an all-black image before
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(cam, **{field: value})


def test_render_batch_mismatches(model, regression):
    cam = default_camera(model, 16)
    with pytest.raises(ShapeError,
                       match=r"transfer: got a batch of 2 transfers \(e.g. 2 thetas\) for 1 mesh"):
        render(model.mean, model.faces, model.albedo(), side_light(), cam, shading="momo_prt",
               transfer=regression, theta=torch.zeros(2, 2))
    with pytest.raises(ShapeError, match=r"vertices: expected at least one mesh \(B >= 1\)"):
        render(model.mean.expand(0, -1, -1), model.faces, model.albedo(), side_light(), cam)
    with pytest.raises(ShapeError, match=r"transfer_vertices: expected mesh vertex ids in \[0, "):
        render(model.mean, model.faces, model.albedo(), side_light(), cam, shading="full_prt",
               transfer=torch.eye(9).expand(2, 9, 9), transfer_vertices=torch.tensor([-1, 0]))


def test_model_sample_and_coefficient_types(model):
    for kw, match in (({"sigma": NAN}, "sigma: expected a number >= 0, got nan"), ({"sigma": -1.0}, "sigma"),
                      ({"batch": 0}, "batch: expected an int >= 1, got 0")):
        with pytest.raises(ValueError, match=match):
            model.sample(torch.Generator().manual_seed(0), **kw)
    # lists and numpy arrays are converted (they raised AttributeError: 'list' object has no attribute 'dim')
    ref = model(torch.tensor([[0.5, -0.2]]), torch.tensor([[0.3]]))
    assert torch.equal(model([0.5, -0.2], np.array([0.3])), ref)
    assert torch.equal(model.albedo([0.1, 0.2]), model.albedo(torch.tensor([[0.1, 0.2]])))
    with pytest.raises(TypeError, match="shape: expected a torch.Tensor"):
        model("0.5")


def test_regression_coefficient_types_and_negative_vertex_index(model, regression):
    assert torch.equal(regression([0.1, 0.2]), regression(torch.tensor([[0.1, 0.2]])))
    assert torch.equal(regression.theta_from_coefficients([0.1], np.array([0.2])), torch.tensor([[0.1, 0.2]]))
    with pytest.raises(ValueError, match=r"vertex_index: expected model vertex ids >= 0, got 1 negative"):
        TransferRegression(3, 3, "vector", vertex_index=torch.tensor([4, -1, 2]))
    with pytest.raises(ShapeError, match=r"vertices: expected indices in \[0, "):
        model.subset(vertices=torch.tensor([-1, 0, 1]))  # -1 silently meant the last vertex


# ------------------------------------------------------------------------------------------ checkpoints
def test_checkpoint_bit_flip_is_detected_and_old_checkpoints_warn(checkpoint, model, tmp_path):
    from safetensors import safe_open
    from safetensors.torch import save_file

    reg = TransferRegression.load(checkpoint, model=model)  # a fresh checkpoint verifies silently
    data = bytearray(checkpoint.read_bytes())
    n = int.from_bytes(data[:8], "little")  # safetensors: header length, JSON header, then the tensor bytes
    start = 8 + n + json.loads(data[8:8 + n])["basis"]["data_offsets"][0]
    data[start + 1001] ^= 0x10  # one bit of one basis weight: it loaded as a wrong weight before
    bad = tmp_path / "flipped.safetensors"
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"flipped.safetensors: checksum mismatch"):
        TransferRegression.load(bad, model=model)
    with safe_open(str(checkpoint), "pt") as f:
        header = {k: v for k, v in f.metadata().items() if k != "checksum"}
    old = tmp_path / "old.safetensors"
    save_file({"basis": reg.basis.detach(), "vertex_index": reg.vertex_index}, str(old), metadata=header)
    with pytest.warns(UserWarning, match=r"old.safetensors: checkpoint has no checksum"):
        again = TransferRegression.load(old, model=model)
    assert torch.equal(again.basis, reg.basis)
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(checkpoint.read_bytes()[:200])
    with pytest.raises(CheckpointError, match=r"truncated.safetensors: unreadable checkpoint"):
        TransferRegression.load(truncated)


# ------------------------------------------------------------------------------------------ bake
def test_bake_refuses_zero_or_nan_normals(model):  # already handled before this change
    n = model.vertex_normals(model.mean)
    cases = ((_with(n, 7, 0.0),
              r"normals: expected non-zero vectors, found 1 zero normals \(first at vertex 7\)"),
             (_with(n, (7, 0), NAN), "normals: expected finite values"))
    for bad, match in cases:
        with pytest.raises(ValueError, match=match):
            bake_transfer(model.mean, model.faces, normals=bad, num_rays=8, progress=False)


def test_stray_unreferenced_vertex_does_not_change_the_bake(model):
    face = torch.nonzero(model.region_mask(["face"])).squeeze(1)
    clean = bake_transfer(model.mean, model.faces, num_rays=64, vertex_mask=face, progress=False)
    stray = torch.cat([model.mean, torch.tensor([[1e7, 0.0, 0.0]])])  # in no triangle
    res = bake_transfer(stray, model.faces, num_rays=64, vertex_mask=face, progress=False)
    assert float(clean.ao.min()) < 0.95  # the face is shadowed somewhere: the offset matters
    # before: the 1e7 bounding box moved every ray origin 1 m off the surface (the AO of a far point)
    assert res.settings.offset == clean.settings.offset
    assert torch.equal(res.ao, clean.ao) and torch.equal(res.transfer, clean.transfer)


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"  # zombies are dead
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_bake_workers_exit_when_the_parent_is_killed(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent("""
        import time

        if __name__ == "__main__":  # the imports inside: spawned workers re-run this file without torch
            import torch
            import trimesh
            from momoprt_torch.prt.bake import BakePool, bake_transfer

            s = trimesh.creation.icosphere(subdivisions=4)
            v = torch.tensor(s.vertices) * torch.tensor([1.0, 1.0, 0.2])  # a flat, self-shadowing shape
            with BakePool(2) as pool:
                print("ready", flush=True)
                # seconds of work in chunks of ~82 KB of results, more than a pipe holds: a worker
                # of a dead parent blocked on writing one forever
                bake_transfer(v, torch.tensor(s.faces), kind="matrix", num_rays=1 << 13, chunk_size=256,
                              pool=pool, progress=False)
    """))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        assert parent.stdout.readline().strip() == "ready"
        workers = _children(parent.pid)
        assert len(workers) >= 2  # the two bake workers (and multiprocessing's resource tracker)
        time.sleep(0.5)  # killed while the workers are tracing
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [p for p in workers if _alive(p)]
        for p in left:  # orphans before the fix: clean them up, then fail
            os.kill(p, signal.SIGKILL)
        assert not left, f"bake workers {left} outlived their SIGKILLed parent"
    finally:
        parent.kill()


def test_workers_from_stdin_script_fail_with_what_to_do(tmp_path):
    code = textwrap.dedent("""
        import torch
        from momoprt_torch import bake_transfer
        v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
        f = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
        bake_transfer(v, f, num_rays=8, workers=2, chunk_size=1, progress=False)
    """)
    proc = subprocess.run([sys.executable, "-"], input=code, capture_output=True, text=True, cwd=tmp_path,
                          timeout=120, check=False)
    assert proc.returncode != 0
    assert "BrokenProcessPool" not in proc.stderr  # what it failed with before
    assert "cannot be re-imported" in proc.stderr and "workers=1" in proc.stderr


# ------------------------------------------------------------------------------------------ training sets
TINY_SET = {"kind": "vector", "num_rays": 16, "n": 2, "k": 0, "shard_size": 1, "progress": False}


@contextlib.contextmanager
def _read_only(folder: Path):
    """``folder`` read-only for this process: its mode, and as root (which ignores modes) the effective
    user of a shared cache's reader, nobody."""
    mode = folder.stat().st_mode
    folder.chmod(0o555)
    try:
        if os.geteuid() == 0:
            os.seteuid(pwd.getpwnam("nobody").pw_uid)
            try:
                yield
            finally:
                os.seteuid(0)
        else:
            yield
    finally:
        folder.chmod(mode)


@pytest.fixture
def shared_dir():
    """A folder others may read (pytest's tmp_path is private to its user)."""
    d = Path(tempfile.mkdtemp(prefix="momoprt-shared-"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.mark.skipif(not hasattr(os, "geteuid"), reason="POSIX permissions")
def test_complete_read_only_set_with_a_stale_temporary_is_reused(model, shared_dir):
    out = shared_dir / "set"
    bake_training_set(model, out, **TINY_SET)
    (out / ".shard_00000.safetensors.tmp.999999999.deadbeef").write_bytes(b"partial")  # a crash left it
    for f in out.iterdir():
        f.chmod(0o644)
    with _read_only(out), pytest.warns(UserWarning, match=r"cannot remove this stale temporary file"):
        ts = bake_training_set(model, out, **TINY_SET)  # PermissionError before
    assert ts.complete and len(ts) == 2
    (out / "shard_00001.safetensors").unlink()
    with _read_only(out), pytest.warns(UserWarning, match="cannot remove"), pytest.raises(
            TrainingSetError, match=r"shards 1 of 2 are missing or corrupt but the folder is not writable"):
        bake_training_set(model, out, **TINY_SET)  # before baking it, not at the write


@contextlib.contextmanager
def _file_size_limit(nbytes: int):
    """Writes past ``nbytes`` fail with EFBIG, as on a full disk (SIGXFSZ ignored so the process lives)."""
    old_limit = resource.getrlimit(resource.RLIMIT_FSIZE)
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, old_limit[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old_limit)
        signal.signal(signal.SIGXFSZ, old_handler)


def test_failed_writes_leave_no_temporary(model, tmp_path):
    with _file_size_limit(64), pytest.raises(OSError):
        bake_training_set(model, tmp_path / "a", **TINY_SET)  # the manifest does not fit
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == []  # a 0-byte .manifest.json.tmp before

    limit = contextlib.ExitStack()

    def fill_disk(event, **info):  # the disk fills up while the first shard is written
        if event == "sample_done":
            limit.enter_context(_file_size_limit(4096))

    with limit, pytest.raises(SafetensorError, match="File too large"):
        bake_training_set(model, tmp_path / "b", callback=fill_disk, **TINY_SET)
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["manifest.json"]


@pytest.mark.parametrize("kw, match", [({"n": -1}, r"n: expected an int >= 1, got -1"),
                                       ({"n": 0}, r"n: expected an int >= 1"),
                                       ({"k": -1}, r"k: expected an int >= 0")])
def test_training_set_sizes_are_checked_before_baking(model, tmp_path, kw, match):
    with pytest.raises(ValueError, match=match):
        bake_training_set(model, tmp_path / "set", **{**TINY_SET, **kw})
    assert not (tmp_path / "set").exists()


# ------------------------------------------------------------------------------------------ training job
@pytest.mark.parametrize("kw, match", [
    ({"evaluation": {"distances": []}}, r"evaluation.distances: expected a non-empty list"),
    ({"evaluation": {"distances": [1.0, NAN]}}, r"evaluation.distances\[1\]: expected a number >= 0"),
    ({"evaluation": {"per_distance": 0}}, r"evaluation.per_distance: expected an int >= 1"),
    ({"evaluation": {"lights": ["sun"]}}, r"sun"),
    ({"evaluation": {"distance": [1.0]}}, r"evaluation: unknown option\(s\) \['distance'\]"),
    ({"regions": []}, r"regions: expected one or more names, got an empty list"),
    ({"dataset": {"n": -3}}, r"n: expected an int >= 1, got -3"),
])
def test_training_job_options_fail_before_baking(model, tmp_path, kw, match):
    from momoprt_torch.experiments.training import run_training

    with pytest.raises(ValueError, match=match):  # evaluation.distances=[] failed only after training
        run_training(model, tmp_path / "out", tmp_path / "cache", **{
            "bake": {"num_rays": 16}, "dataset": {"n": 2, "k": 0}, "compare_adam": False, "progress": False,
            **kw})
    assert not (tmp_path / "cache").exists()


def test_train_script_passes_empty_regions_through(tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="train",
                      overrides=["regions=[]", "model=synthetic", "model.resolution=12", "progress=false",
                                                      f"paths.output_dir={tmp_path}",
                                                      f"paths.cache_dir={tmp_path}/c"])
    spec = importlib.util.spec_from_file_location("_train_script", ROOT / "scripts" / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    # silently every vertex before
    with pytest.raises(ValueError, match="regions: expected one or more names"):
        mod.main(cfg)


# ------------------------------------------------------------------------------------------ model files
def test_negative_bfm_variances_are_refused(tmp_path):
    from _bfm_files import bfm2009_arrays, tiny_model, write_bfm2009, write_bfm2017

    from momoprt_torch.morphable.bfm import load_bfm2009, load_bfm2017

    truth = tiny_model()
    truth.shape_var[2] = -5.0  # clipped to 0 before: a component that silently vanished
    with pytest.raises(ValueError,
                       match=r"m.h5: shape/model/pcaVariance: expected finite variances >= 0, found 1 "
                                         r"negative \(components \[2\]"):
        load_bfm2017(write_bfm2017(tmp_path / "m.h5", truth))
    truth.shape_var[2] = -1e-9  # PCA round-off is still clipped
    assert load_bfm2017(write_bfm2017(tmp_path / "ok.h5", truth)).num_shape == truth.shape_var.size
    ev = bfm2009_arrays(tiny_model())["shapeEV"].copy()
    ev[1] = -3.0
    with pytest.raises(ValueError,
                       match=r"shapeEV: expected finite standard deviations >= 0, found 1 .*\[1\]"):
        load_bfm2009(write_bfm2009(tmp_path / "m.mat", tiny_model(), shapeEV=ev))
