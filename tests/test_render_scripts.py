"""The Hydra entry points ``scripts/render.py`` and ``scripts/benchmark_render.py`` with tiny settings."""

import json
import subprocess
import sys
from pathlib import Path

from momoprt_torch.io import read_image

ROOT = Path(__file__).resolve().parents[1]


def run(script, *overrides, cwd=ROOT):
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / script), *overrides], cwd=cwd, check=False,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_render_script_writes_every_mode_and_the_comparison(tmp_path):
    import torch

    from momoprt_torch.sh import lambert_coefficients, sh_basis
    from momoprt_torch.transfer import TransferRegression

    # a MoMo-PRT checkpoint covering the first 50 vertices (unshadowed, facing +z); the rest is local
    t0 = (sh_basis(torch.tensor([[0.0, 0.0, 1.0]]), 3) * lambert_coefficients(3)).expand(50, 9)
    ckpt = TransferRegression(50, bands=3, kind="vector", offset=t0, vertex_index=torch.arange(50)).save(
        tmp_path / "reg.safetensors")
    out = tmp_path / "run"
    run("render.py", f"hydra.run.dir={out}", "render.width=48", "full_prt.num_rays=16",
        "full_prt.progress=false", "coefficients.expression=[1.0]", "pose.axis_angle=[0.0,0.2,0.0]",
        f"momo_prt.checkpoint={ckpt}")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["rendered"] == ["local", "momo_prt", "full_prt"] and not metrics["skipped"]
    assert "momo_prt_vs_full_prt" in metrics
    tmp_path = out
    for name in ("local.png", "local.exr", "full_prt.png", "side_by_side.png", "comparison.png",
                 "difference.exr"):
        assert (tmp_path / name).exists(), name
    local = read_image(tmp_path / "local.exr")
    assert local.shape == (48, 48, 3) and float(local.max()) > 0.05
    assert read_image(tmp_path / "side_by_side.png").shape == (48, 144, 3)
    d = metrics["local_vs_full_prt"]
    assert 0.0 < d["rms_relative"] < 0.5 and d["max_norm"] <= 3**0.5


def test_benchmark_script_reports_ratios(tmp_path):
    run("benchmark_render.py", f"hydra.run.dir={tmp_path}", "meshes=[synthetic,nonexistent]",
        "resolutions=[32]", "threads=[1]", "repeats=1", "cull_backfaces=[true]", "transfer.kinds=[vector]")
    res = json.loads((tmp_path / "benchmark_render.json").read_text())
    (row,) = res["rows"]
    assert row["resolution"] == 32 and row["agreement_with_embree"] > 0.95
    assert row["rasterize_ids"]["ratio_to_embree"] > 0 and "nonexistent" in res["skipped"]
    assert "| synthetic" in (tmp_path / "benchmark_render.md").read_text()


def test_comparison_skips_momo_prt_without_checkpoint_and_full_prt_without_bake(tmp_path):
    import torch
    import trimesh

    from momoprt_torch.morphable import MorphableModel
    from momoprt_torch.rendering.compare import render_shading_comparison
    from momoprt_torch.sh import side_light

    m = trimesh.creation.icosphere(2, radius=80.0)
    v = torch.tensor(m.vertices, dtype=torch.float32)
    model = MorphableModel(v, torch.zeros(len(v), 3, 0), torch.zeros(len(v), 3, 0), torch.tensor(m.faces))

    metrics = render_shading_comparison(model, side_light(), tmp_path, width=32, modes=["local", "momo_prt"])
    assert metrics["rendered"] == ["local"] and "checkpoint" in metrics["skipped"]["momo_prt"]
    assert (tmp_path / "comparison.png").exists() and not (tmp_path / "difference.exr").exists()
    # a full-PRT bake of a convex shape equals local shading up to the sampling error
    from momoprt_torch.prt import bake_transfer

    both = render_shading_comparison(model, side_light(), tmp_path / "b", width=32,
                                     modes=["local", "full_prt"],
                                     full_prt={"num_rays": 64, "progress": False}, bake_fn=bake_transfer)
    assert both["local_vs_full_prt"]["rms_relative"] < 0.03
