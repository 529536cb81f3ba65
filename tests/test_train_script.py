"""The main job end to end with tiny settings, as a user runs it (subprocess, Hydra run dir in tmp_path):
on the default model, the shipped ICT-FaceKit."""

import json
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
TINY = ["dataset.n=12", "dataset.k=1", "dataset.shard_size=4", "bake.num_rays=32",
        "evaluation.per_distance=1",
        "evaluation.distances=[1,3]", "evaluation.num_rays=64", "evaluation.image_size=32", "adam.epochs=2",
        "progress=false", "workers=1"]


def test_train_script_writes_checkpoint_metrics_report_and_plot(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), *TINY, "compare_adam=true",
           f"hydra.run.dir={run}", f"paths.cache_dir={tmp_path / 'cache'}"]
    out = subprocess.run(cmd, check=False, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((run / "metrics.json").read_text())
    assert set(metrics["error_within_2sigma"]) >= {
        "momo_prt/side",
        "local/side",
        "momo_prt/ambient",
        "local/ambient",
        "momo_prt_adam/side",
        "momo_prt_image/side",
        "local_image/side",
    }
    # MoMo-PRT is far closer to full PRT than the unshadowed local model, even from 12 shapes at 32 rays:
    # measured MoMo-PRT / local 0.13-0.28 on faces as they occur and 0.20-0.44 in the paper's setting
    # (per-vertex and image errors, both lights; seeded, so deterministic); Adam within 1.12x of ridge
    for setting, bound in (("faces", 0.4), ("paper", 0.6)):
        err = metrics["evaluations"][setting]["error_within_2sigma"]
        for key in ("", "_image"):
            for light in ("side", "ambient"):
                ratio = err[f"momo_prt{key}/{light}"] / err[f"local{key}/{light}"]
                assert ratio < bound, (setting, key, light, ratio)
    err = metrics["error_within_2sigma"]
    assert all(
        err[f"momo_prt_adam/{light}"] < 1.5 * err[f"momo_prt/{light}"] for light in ("side", "ambient")
    )
    # two held-out settings, each with its own table: faces as they occur (the main one) and the paper's
    assert metrics["main_setting"] == "faces" and set(metrics["evaluations"]) == {"faces", "paper"}
    assert metrics["evaluations"]["faces"]["error_within_2sigma"] == metrics["error_within_2sigma"]
    assert metrics["evaluations"]["paper"]["error_within_2sigma"] != metrics["error_within_2sigma"]
    report = (run / "report.md").read_text()
    assert "faces as they occur" in report and "the paper's setting" in report
    assert metrics["timings"]["cpu_self_s"] > 0 and metrics["basis_bytes"] > 0
    rows = json.loads((run / "per_shape_errors.json").read_text())
    assert {r["setting"] for r in rows} == {"faces", "paper"}
    assert (run / "report.md").read_text().startswith("# MoMo-PRT training report")
    assert (run / "error_vs_distance.png").stat().st_size > 1000
    # the checkpoint loads against the same model and is usable as a plain module
    from momoprt_torch import TransferRegression, load_model

    reg = TransferRegression.load(run / "momoprt.safetensors", model=load_model("ict"))  # the default model
    assert reg(torch.zeros(1, reg.num_params)).shape[1] == metrics["baked_vertices"]
    # artefacts only under the run dir and the cache: nothing else appeared in the working directory
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "run"]
    # a second run reuses the cached training set
    out2 = subprocess.run(
        cmd[:-2]
        + [
            "compare_adam=false",
            "evaluation.distances=[1]",
            "evaluation.image_size=0",
            f"hydra.run.dir={tmp_path / 'run2'}",
            f"paths.cache_dir={tmp_path / 'cache'}",
        ],
        check=False,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out2.returncode == 0, out2.stderr[-3000:]
    m2 = json.loads((tmp_path / "run2" / "metrics.json").read_text())
    assert m2["timings"]["bake_training_set_s"] < metrics["timings"]["bake_training_set_s"]
    assert m2["training_set"]["dir"] == metrics["training_set"]["dir"]
