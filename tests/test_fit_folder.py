"""Photo fits end to end: detected landmarks in scripts/fit.py, folder runs (batched fits, summary,
contact sheet, reruns, bad images), and the error paths."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from momoprt_torch.experiments.folder import item_names, list_images, run_folder, split_result
from momoprt_torch.experiments.photo import ASTRONAUT_LANDMARKS, astronaut_target
from momoprt_torch.fitting import default_camera, fit, read_landmarks, write_landmarks
from momoprt_torch.fitting.detect import photo_extra_available
from momoprt_torch.io import write_image

ROOT = Path(__file__).resolve().parents[1]
AVAILABLE, REASON = photo_extra_available()
needs_photo = pytest.mark.skipif(not AVAILABLE, reason=f"photo extra not installed: {REASON}")
TINY = ["model=synthetic", "model.resolution=24", "fit=fast", "width=32", "shadings=[local]",
        "progress=false",
        "layers.texture_size=32", "layers.ao_rays=16", "layers.envmap_height=8", "layers.sphere_size=16"]
FAST = {"schedule": "fast", "seed": 0}
LAYERS = {"texture_size": 32, "ao_rays": 16, "envmap_height": 8, "sphere_size": 16}

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """A folder: the astronaut (with its landmark file beside it), a shifted copy (shifted landmarks), a
    grey image without a landmark file (no face to detect) and a file that is not an image."""
    d = tmp_path_factory.mktemp("photos")
    t = astronaut_target()
    write_image(d / "astronaut.png", t["image"])
    write_landmarks(d / "astronaut.json", t["landmarks"])
    shifted = torch.zeros(512 + 10, 512 + 20, 3)
    shifted[10:, 20:] = t["image"]
    write_image(d / "shifted.png", shifted)
    write_landmarks(d / "shifted.pts", t["landmarks"] + torch.tensor([20.0, 10.0]))
    write_image(d / "grey.png", torch.full((40, 60, 3), 0.2))
    (d / "broken.jpg").write_text("not an image")
    return d


def test_list_images_and_unique_names(photos, tmp_path):
    files = list_images(photos)
    assert [f.name for f in files] == ["astronaut.png", "broken.jpg", "grey.png", "shifted.png"]
    assert list_images(str(photos / "*.png")) == [photos / "astronaut.png", photos / "grey.png",
                                                  photos / "shifted.png"]
    with pytest.raises(FileNotFoundError, match="no image matches"):
        list_images(str(tmp_path / "*.jpg"))
    assert item_names([Path("a/x.jpg"), Path("b/x.png"), Path("c/y.png")]) == ["x_jpg", "x_png", "y"]


def test_split_result_of_a_batched_fit_matches_its_rows(model):
    cam = default_camera(model, 24)
    target = torch.rand(2, 24, 24, 3, generator=torch.Generator().manual_seed(0)) * 0.3
    res = fit(target, model, cam, schedule="fast", progress=False)
    one = split_result(res, 1)
    assert one.image.shape == (1, 24, 24, 3) and one.vertices.shape[0] == 1 and one.camera.batch_size == 1
    assert torch.equal(one.shape[0], res.shape[1]) and torch.equal(one.camera.translation[0],
                                                                   res.camera.translation[1])


def test_folder_run_fits_reports_and_resumes(photos, tmp_path, model):
    out = tmp_path / "run"
    kw = {"target": {"images": str(photos)}, "shadings": ["local"], "width": 32, "fit_options": FAST,
          "layers": LAYERS, "progress": False, "batch_size": 4}
    summary = run_folder(model, out, tmp_path / "cache", **kw)
    assert (summary["images"], summary["ok"], summary["failed"], summary["skipped"]) == (4, 2, 2, 0)
    rows = {r["name"]: r for r in summary["rows"]}
    assert "OSError" in rows["broken"]["error"]
    # no landmark file and no face: NoFaceError with the extra, PhotoExtraMissing (what to install) without
    assert ("NoFaceError" in rows["grey"]["error"]) if AVAILABLE else ("photo" in rows["grey"]["error"])
    for name in ("astronaut", "shifted"):
        assert rows[name]["status"] == "ok" and rows[name]["local.landmark_error_px"] < 10
        for f in ("target.png", "comparison.png", "result.json", "local/mesh.obj", "local/mesh.ply",
                  "local/layers/shading.exr", "local/layers/albedo_delit.png",
                  "local/layers/light_envmap.exr"):
            assert (out / name / f).is_file(), f
    assert not (out / "grey").exists() and not (out / "broken").exists()        # nothing half-written
    # the two equal-sized crops were fitted as one batch: they share the batch's time and loss curve
    assert rows["astronaut"]["local.seconds"] == rows["shifted"]["local.seconds"]
    with open(out / "summary.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [r["status"] for r in table] == ["ok", "failed", "failed", "ok"]
    assert {"local.image_rms_fit_face", "local.landmark_error_px", "local.loss_total",
            "seconds"} <= set(table[0])
    assert json.loads((out / "summary.json").read_text())["failed"] == 2
    assert (out / "contact_sheet.png").stat().st_size > 0
    # a rerun skips the finished images and retries the failed ones
    again = run_folder(model, out, tmp_path / "cache", **kw)
    assert (again["ok"], again["skipped"], again["failed"]) == (0, 2, 2)


def _compose(overrides):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="fit", overrides=list(overrides))


def _fit_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_script_fit_photo", ROOT / "scripts" / "fit.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@needs_photo
def test_fit_script_detects_landmarks_and_fails_clearly_without_a_face(photos, tmp_path):
    from momoprt_torch.fitting import NoFaceError

    script = _fit_script()
    ok = tmp_path / "ok"
    m = script.run(_compose([*TINY, f"target.image={photos / 'astronaut.png'}", "target.landmarks=detect",
                             f"paths.output_dir={ok}"]))
    assert m["target"]["detected"] and m["target"]["crop"] is not None
    assert m["fits"]["local"]["landmark_error_px"] < 10 and (ok / "local" / "layers" / "render.png").is_file()
    bad = tmp_path / "bad"
    with pytest.raises(NoFaceError, match="no face found in the 60x40 image"):
        script.run(_compose([*TINY, f"target.image={photos / 'grey.png'}", f"paths.output_dir={bad}"]))
    assert not bad.exists()                       # nothing half-written (Hydra then exits with status 1)


def test_given_landmarks_win_over_detection(photos, tmp_path, model):
    """A landmark file is used as given (no detector needed): the fit's crop follows those points."""
    from momoprt_torch.experiments.photo import run_fit

    lm, _ = read_landmarks(ASTRONAUT_LANDMARKS)
    moved = lm + torch.tensor([40.0, 0.0])            # deliberately off the face: detection would differ
    write_landmarks(tmp_path / "moved.json", moved)
    m = run_fit(model, tmp_path / "run", tmp_path / "cache", shadings=["local"], width=32, schedule="fast",
                target={"image": str(photos / "astronaut.png"), "landmarks": str(tmp_path / "moved.json"),
                        "crop": "auto"}, layers={"enabled": False}, albedo={"delight": False}, progress=False)
    assert m["target"]["detected"] is False
    from momoprt_torch.experiments.photo import crop_box

    assert m["target"]["crop"] == list(crop_box(moved, (512, 512), 0.6))


def test_folder_script_exit_status_counts_failures(photos, tmp_path):
    folder = tmp_path / "two"
    folder.mkdir()
    for f in ("astronaut.png", "astronaut.json", "broken.jpg"):
        (folder / f).write_bytes((photos / f).read_bytes())
    out = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "scripts" / "fit.py"), *TINY, f"target.images={folder}",
           f"hydra.run.dir={out}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode != 0 and "1 of 2 images failed" in proc.stderr, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert (s["ok"], s["failed"]) == (1, 1)
    assert np.isfinite(s["rows"][0]["local.image_rms_fit_face"])


@pytest.mark.slow
@needs_photo
def test_folder_run_with_every_face(tmp_path, model):
    """target.face=all: each detected face of an image is its own item (<stem>_face<k>, largest first)."""
    from skimage import data

    a = data.astronaut()
    canvas = np.zeros((512, 512 + 256, 3), np.float32)
    canvas[:, :512] = a / 255.0
    canvas[:256, 512:] = a[::2, ::2] / 255.0
    from momoprt_torch.io import srgb_to_linear

    write_image(tmp_path / "two.png", srgb_to_linear(torch.from_numpy(canvas)))
    s = run_folder(model, tmp_path / "run", tmp_path / "cache", target={"images": str(tmp_path / "two.png"),
                   "face": "all"}, shadings=["local"], width=32, fit_options=FAST, layers=LAYERS,
                   albedo={"delight": False}, progress=False)
    names = [r["name"] for r in s["rows"]]
    assert s["failed"] == 0 and len(names) >= 2 and names[:2] == ["two_face0", "two_face1"]
    assert [r["face"] for r in s["rows"]][:2] == [0, 1]
