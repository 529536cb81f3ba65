"""scripts/fit.py end to end (subprocess and Hydra compose API) and its library side (experiments.photo)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.experiments.photo import (
    astronaut_target,
    crop_box,
    crop_target,
    load_photo,
    resize_target,
    synthetic_target,
)
from momoprt_torch.fitting import default_camera, read_landmarks, write_landmarks
from momoprt_torch.io import read_image, write_image

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
TINY = ["model=synthetic", "model.resolution=24", "fit=fast", "width=32", "target.num_rays=32",
        "fitter.full_prt.num_rays=16", "progress=false"]
PER_FIT = ["parameters.json", "reconstruction.png", "reconstruction.exr", "overlay.png", "error_map.png",
           "error_map.exr", "mesh.ply", "mesh.obj", "loss_curve.png", "albedo_mean_shape.png",
           "albedo_mean_shape.exr"]


pytestmark = pytest.mark.usefixtures("one_thread")




def _script(name):
    spec = importlib.util.spec_from_file_location(f"_script_{name}", ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _compose(name, overrides):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(config_name=name, overrides=list(overrides))


def _check_outputs(out: Path, shadings):
    for f in ("target.png", "target.exr", "comparison.png", "metrics.json"):
        assert (out / f).is_file(), f
    for s in shadings:
        for f in PER_FIT:
            assert (out / s / f).is_file() and (out / s / f).stat().st_size > 0, f"{s}/{f}"
    return json.loads((out / "metrics.json").read_text())


def test_fit_script_synthetic_target_subprocess(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "scripts" / "fit.py"), *TINY, "shadings=[local,full_prt]",
           f"hydra.run.dir={out}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = _check_outputs(out, ["local", "full_prt"])
    for s in ("local", "full_prt"):
        m = metrics["fits"][s]
        for key in ("shape_rms_mm", "texture_rms", "illumination_rms", "image_rms"):
            assert m[key] >= 0 and m[key] == m[key], key
        assert m["timings"]["iterations"] > 0
    params = json.loads((out / "local" / "parameters.json").read_text())
    assert len(params["coefficients"]["shape"][0]) == 24 and len(params["light"][0]) == 9
    import trimesh

    mesh = trimesh.load(out / "local" / "mesh.ply", process=False)
    assert mesh.vertices.shape == (load_model("synthetic", resolution=24).num_vertices, 3)
    assert (out / ".hydra" / "config.yaml").is_file()


def test_fit_script_image_and_pts_file_with_momo_prt(tmp_path, model, checkpoint):
    cam = default_camera(model, 40)
    tgt = synthetic_target(model, cam, seed=2, shading="local")
    write_image(tmp_path / "face.png", tgt["image"])
    write_landmarks(tmp_path / "face.pts", tgt["landmarks"])
    cfg = _compose("fit", [*TINY, "width=40", "shadings=[momo_prt]", f"momo_prt.checkpoint={checkpoint}",
                           f"target.image={tmp_path / 'face.png'}",
                           f"target.landmarks={tmp_path / 'face.pts'}",
                           "camera.field_of_view_mm=170", f"paths.output_dir={tmp_path / 'out'}"])
    threads = torch.get_num_threads()
    metrics = _script("fit").run(cfg)
    assert torch.get_num_threads() == threads  # the script restores the thread count
    _check_outputs(tmp_path / "out", ["momo_prt"])
    assert metrics["target"]["name"] == "face" and metrics["target"]["landmarks"] == 68
    assert metrics["fits"]["momo_prt"]["image_rms_fit_face"] < 0.2
    assert metrics["transfer"]["checkpoint"] == str(checkpoint)


def test_astronaut_preset(tmp_path):
    text = (CONFIGS / "experiment" / "astronaut.yaml").read_text()
    assert text.startswith("# @package _global_") and "# primary: fit" in text
    cfg = _compose("fit", ["experiment=astronaut", *TINY, "width=32", "shadings=[local]",
                           f"paths.output_dir={tmp_path}"])
    assert cfg.target.name == "astronaut" and cfg.target.crop == "auto"
    metrics = _script("fit").run(cfg)
    _check_outputs(tmp_path, ["local"])
    assert metrics["target"]["size"] == [32, 32] and metrics["target"]["landmarks"] == 68
    assert read_image(tmp_path / "target.png").shape == (32, 32, 3)
    ict = _compose("fit", ["experiment=astronaut_ict"])
    assert ict.model.name_or_path == "ict" and ict.target.name == "astronaut"
    assert "# primary: fit" in (CONFIGS / "experiment" / "astronaut_ict.yaml").read_text()


def test_astronaut_target_and_crop():
    t = astronaut_target()
    assert t["image"].shape == (512, 512,
                                3) and 0.0 <= float(t["image"].min()) and float(t["image"].max()) <= 1.0
    assert t["landmarks"].shape == (68, 2) and bool(torch.isfinite(t["landmarks"]).all())
    box = crop_box(t["landmarks"], (512, 512), 0.6)
    img, lm = crop_target(t["image"], t["landmarks"], box)
    assert img.shape[0] == img.shape[1] == box[2] - box[0]
    assert bool((lm > 0).all()) and bool((lm < img.shape[0]).all())
    small, lm2 = resize_target(img, lm, 64)
    assert small.shape == (64, 64, 3)
    assert torch.allclose(lm2, lm * 64 / img.shape[0])
    with pytest.raises(ValueError, match="crop box"):
        crop_target(t["image"], None, (0, 0, 600, 10))


def test_load_photo_reads_files(tmp_path):
    img = torch.rand(12, 16, 3)
    write_image(tmp_path / "a.exr", img)
    lm = torch.rand(68, 2) * 10
    write_landmarks(tmp_path / "a.json", lm)
    t = load_photo(tmp_path / "a.exr", tmp_path / "a.json")
    assert torch.allclose(t["image"], img, atol=1e-3) and torch.allclose(t["landmarks"], lm, atol=1e-4)
    p, _ = read_landmarks(tmp_path / "a.json")
    assert torch.allclose(p, lm, atol=1e-4)
    with pytest.raises(FileNotFoundError):
        load_photo(tmp_path / "missing.png")
