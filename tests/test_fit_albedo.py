"""De-lit albedo (momoprt_torch.fitting.albedo) and the local / MoMo-PRT / full-PRT study on synthetic
targets."""

import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.experiments.albedo import albedo_scores, albedo_target, run_albedo_study, smooth_albedo
from momoprt_torch.fitting import default_camera
from momoprt_torch.fitting.albedo import delit_albedo, mesh_laplacian, mirror_vertices
from momoprt_torch.rendering import render

pytestmark = pytest.mark.usefixtures("one_thread")


def test_laplacian_is_symmetric_with_zero_row_sums():
    m = load_model("synthetic", resolution=16)
    lap = mesh_laplacian(m.faces, m.num_vertices)
    assert abs(lap - lap.T).max() == 0
    assert abs(lap.sum(1)).max() < 1e-12
    assert (lap.diagonal() >= 2).all()


def test_mirror_vertices_of_a_symmetric_head_are_an_involution():
    m = load_model("synthetic", resolution=24)
    mir = mirror_vertices(m.mean)
    ok = mir >= 0
    assert float(ok.float().mean()) > 0.95
    back = mir[mir[ok]]
    assert float((back == torch.nonzero(ok).squeeze(1)).float().mean()) > 0.95
    x = m.mean[:, 0]
    assert torch.allclose(x[mir[ok]], -x[ok], atol=2.0)


def test_local_shading_recovers_a_locally_shaded_albedo():
    """Consistency: an image rendered with local shading, de-lit with the same shading and the true
    geometry and light, gives back the albedo up to the smoothing (measured RMS 0.006)."""
    m = load_model("synthetic", resolution=32)
    cam = default_camera(m, 96)
    alb = smooth_albedo(m.mean, seed=1)
    from momoprt_torch.sh import light_preset

    light = light_preset("side")
    img = render(m.mean, m.faces, alb, light, cam).image[0]
    face = m.region_mask(["face"]).float()
    r = delit_albedo(img, m.mean, m.faces, cam, light, None, vertex_weight=face, smoothness=0.05,
                     prior_weight=1e-3)
    seen = (r["confidence"] > 0.5) & (face > 0)
    assert int(seen.sum()) > 200
    rms = float((r["albedo"] - alb)[seen].square().mean().sqrt())
    assert rms < 0.012, rms
    with pytest.raises(ValueError, match="no usable pixel"):
        delit_albedo(img, m.mean, m.faces, cam, light, None, vertex_weight=torch.zeros(m.num_vertices))


@pytest.fixture(scope="module")
def ict_study(tmp_path_factory):
    """ICT-FaceKit, one full-PRT target (128 rays), 96 x 96, de-lit with the true geometry and light."""
    m = load_model("ict")
    out = tmp_path_factory.mktemp("albedo")
    return run_albedo_study(m, out, out / "cache", num_targets=1, width=96, target_rays=128,
                            shadings=["local", "full_prt"], modes=["oracle"], progress=False), out


def test_full_prt_takes_the_shadows_out_of_the_albedo_local_does_not(ict_study):
    """Measured (ICT, 96 px, 128-ray target): local: RMS 0.052, shadow correlation 0.56, slope 0.57;
    full PRT: RMS 0.018, correlation -0.18, slope -0.04. Bounds with margin."""
    metrics, out = ict_study
    loc, full = metrics["summary"]["oracle/local"], metrics["summary"]["oracle/full_prt"]
    print(loc, full)
    assert loc["shadow_corr"] > 0.4 and loc["shadow_slope"] > 0.35
    assert abs(full["shadow_corr"]) < 0.3 and abs(full["shadow_slope"]) < 0.15
    assert full["albedo_rms"] < 0.03 < loc["albedo_rms"]
    assert (out / "albedo_study.md").is_file() and (out / "albedo_study.png").is_file()


def test_albedo_scores_detect_baked_ao():
    g = torch.Generator().manual_seed(0)
    truth = 0.3 + 0.4 * torch.rand(500, 3, generator=g)
    ao = 0.3 + 0.7 * torch.rand(500, generator=g)
    mask = torch.ones(500, dtype=torch.bool)
    clean = albedo_scores(truth * 1.7, truth, ao, mask)
    baked = albedo_scores(truth * ao[:, None], truth, ao, mask)
    assert clean["albedo_rms_scaled"] < 1e-6 and abs(clean["shadow_slope"]) < 1e-6
    assert baked["shadow_corr"] > 0.99 and abs(baked["shadow_slope"] - 1 / float(ao.mean())) < 0.05


def test_albedo_target_keeps_the_truth():
    m = load_model("synthetic", resolution=16)
    cam = default_camera(m, 32)
    t = albedo_target(m, cam, seed=2, num_rays=32)
    assert t["image"].shape == (32, 32, 3) and t["truth"]["ao"].shape == (m.num_vertices,)
    assert float(t["truth"]["albedo"].std(0).min()) > 0.01       # it varies


def test_albedo_script_composes_and_runs(tmp_path):
    import importlib.util
    from pathlib import Path

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    root = Path(__file__).resolve().parents[1]
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(root / "configs"), version_base="1.3"):
        cfg = compose(config_name="albedo", overrides=[
            "model=synthetic", "model.resolution=16", "num_targets=1", "width=32", "target_rays=16",
            "modes=[oracle]", "shadings=[local,full_prt]", "progress=false", f"paths.output_dir={tmp_path}",
            f"figure={tmp_path / 'copy.png'}"])
    spec = importlib.util.spec_from_file_location("_script_albedo", root / "scripts" / "albedo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    m = mod.run(cfg)
    assert set(m["summary"]) == {"oracle/local", "oracle/full_prt"}
    assert (tmp_path / "albedo_study.md").is_file() and (tmp_path / "copy.png").is_file()
