"""The Table 2 reconstruction experiment (momoprt_torch.experiments.reconstruction,
scripts/reconstruction.py)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch

from momoprt_torch.experiments.reconstruction import (
    METRICS,
    albedo_error,
    ensure_transfer,
    run_reconstruction,
    shape_error,
    sphere_image,
    sphere_light_error,
    table_markdown,
    wilcoxon_tests,
)
from momoprt_torch.fitting import Schedule, Stage
from momoprt_torch.metrics import masked_rms
from momoprt_torch.sh import ambient_light, side_light

ROOT = Path(__file__).resolve().parents[1]
TINY = Schedule(stages=[Stage("photometric", 10, ("shape", "expression", "color"), {"image": 1.0})])


pytestmark = pytest.mark.usefixtures("one_thread")




def test_error_metrics_known_values():
    v = torch.zeros(4, 3)
    w = v.clone()
    w[:, 0] = torch.tensor([3.0, 4.0, 0.0, 0.0])
    assert shape_error(w, v) == pytest.approx(math.sqrt((9 + 16) / 4))
    assert shape_error(w, v, torch.tensor([True, True, False, False])) == pytest.approx(math.sqrt(12.5))
    a = torch.full((4, 3), 0.5)
    assert albedo_error(a + 0.1, a) == pytest.approx(0.1, abs=1e-6)
    img, mask = sphere_image(ambient_light(3, 0.7), 32)
    # ambient: radiance = albedo x 0.7
    assert torch.allclose(img[mask], torch.full_like(img[mask], 0.7), atol=1e-9)
    assert not bool(mask[0, 0]) and bool(mask[16, 16])
    assert sphere_light_error(ambient_light(3, 0.7), ambient_light(3, 0.5)) == pytest.approx(0.2, abs=1e-6)
    assert sphere_light_error(side_light(3), side_light(3)) == 0.0
    # the side light comes from the subject's left (+x): brighter on the right half of a frontal view
    side, _ = sphere_image(side_light(3), 32)
    assert float(side[:, 24:].mean()) > float(side[:, :8].mean())
    m = torch.zeros(2, 2, dtype=torch.bool)
    m[0, 0] = True
    assert masked_rms(torch.ones(2, 2, 3), torch.zeros(2, 2, 3), m) == pytest.approx(1.0)


def test_wilcoxon_tests():
    local = [2.0, 2.5, 3.0, 2.2, 2.8, 3.1, 2.4, 2.9]
    better = [x * 0.8 for x in local]
    t = wilcoxon_tests(local, better)
    assert t["wins"] == 8 and t["p_less"] < 0.01 and t["p_two_sided"] < 0.02
    assert t["relative_change_of_means"] == pytest.approx(-0.2)
    worse = wilcoxon_tests(local, [x * 1.1 for x in local])
    assert worse["p_less"] > 0.9
    same = wilcoxon_tests([1.0, 2.0], [1.0, 2.0])
    assert math.isnan(same["p_less"]) and same["wins"] == 0
    rows = [{"local": {m: 1.0 for m in METRICS}, "momo_prt": {m: 0.5 for m in METRICS}}]
    table = table_markdown(rows, {m: t for m in METRICS})
    assert table.count("\n") == 2 + len(METRICS) and "*" in table


def test_run_reconstruction_tiny(model, checkpoint, tmp_path):
    from momoprt_torch.transfer import TransferRegression

    reg = TransferRegression.load(checkpoint, model=model)
    metrics = run_reconstruction(model, tmp_path, tmp_path / "cache", num_faces=2, width=24, transfer=reg,
                                 target_bake={"num_rays": 32}, schedule=TINY, progress=False)
    for m in METRICS:
        t = metrics["tests"][m]
        assert t["n"] == 2 and math.isfinite(t["mean_local"]) and math.isfinite(t["mean_momo_prt"])
    assert set(metrics["goals"]) == {"shape_significant", "image_significant",
                                     "shape_at_least_15_percent_lower"}
    for f in ("table2.md", "metrics.json", "per_face.json", "paired_errors.png", "faces/face00_target.png",
              "faces/face01_momo_prt.png", "faces/face01_local.png"):
        assert (tmp_path / f).is_file(), f
    rows = json.loads((tmp_path / "per_face.json").read_text())
    assert len(rows) == 2 and rows[0]["local"]["shape"] > 0 and rows[1]["momo_prt"]["image"] > 0
    # same seed, same faces: the fits are reproducible
    again = run_reconstruction(model, tmp_path / "again", tmp_path / "cache", num_faces=1, width=24,
                               transfer=reg,
                               target_bake={"num_rays": 32}, schedule=TINY, progress=False, save_images=False)
    assert again["tests"]["shape"]["mean_local"] == pytest.approx(rows[0]["local"]["shape"], rel=1e-6)


def test_reconstruction_script(model, checkpoint, tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="reconstruction", overrides=[
            "protocol=same_renderer", "model=synthetic", "model.resolution=24", "same_renderer.num_faces=2",
            "same_renderer.width=24", "fit=fast", "same_renderer.target_bake.num_rays=32", "progress=false",
            "same_renderer.save_images=false", f"momo_prt.checkpoint={checkpoint}",
            f"paths.output_dir={tmp_path}"])
    spec = importlib.util.spec_from_file_location("_script_reconstruction",
                                                  ROOT / "scripts" / "reconstruction.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.run(cfg)
    assert set(out["means"]) == set(METRICS)
    assert (tmp_path / "table2.md").read_text().startswith("# Table 2 reproduction, same-renderer protocol")


def test_ensure_transfer(model, checkpoint, tmp_path):
    reg, info = ensure_transfer(model, checkpoint, tmp_path, tmp_path)
    assert info == {"checkpoint": str(checkpoint), "trained": False} and reg.num_params == 2
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ensure_transfer(model, tmp_path / "nope.safetensors", tmp_path, tmp_path)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_ensure_transfer_trains_in_process(model, tmp_path):
    reg, info = ensure_transfer(model, None, tmp_path, tmp_path / "cache", {
        "params": "all", "bake": {"num_rays": 16}, "dataset": {"n": 4, "k": 1, "shard_size": 2},
        "evaluation": {"distances": [1.0], "per_distance": 1, "num_rays": 32, "lights": ["side"]}},
        progress=False)
    assert info["trained"] and reg.num_params == model.num_shape + model.num_expression
    assert Path(info["checkpoint"]).is_file()
