"""scripts/bake.py (Hydra): single run, joblib and submitit_local multiruns give the same bits, resume,
and the cache folder; configs/hydra/launcher/submitit_slurm.yaml composes."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from momoprt_torch.prt import TrainingSet

ROOT = Path(__file__).resolve().parents[1]
TINY = ["bake=fast", "bake.num_rays=32", "dataset=tiny", "model=synthetic", "model.resolution=12",
        "progress=false"]
# Multirun jobs may run with another thread count than the parent (joblib's loky limits BLAS/OpenMP
# threads), and the synthetic model build is not bit-stable across thread counts; pinning one thread
# keeps the model identical in every process so that the sets can be compared bit for bit.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}


def _run(*args, cwd=ROOT):
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "bake.py"), *args], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _same(a, b):
    x, y = TrainingSet(a).load_all(), TrainingSet(b).load_all()
    return all(torch.equal(x[k], y[k]) for k in x)


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("single")
    _run(*TINY, f"hydra.run.dir={tmp / 'run'}", f"out_dir={tmp / 'set'}")
    return tmp


def test_single_run_bakes_verifies_and_writes_metrics(single):
    metrics = json.loads((single / "run" / "bake_metrics.json").read_text())
    assert metrics["complete"] and metrics["verified"] and metrics["shards_baked"] == [0, 1, 2]
    ts = TrainingSet(single / "set")
    assert ts.complete and ts.num_samples == 6 and ts.settings["bake"]["num_rays"] == 32
    assert (single / "run" / ".hydra" / "config.yaml").exists()


def test_resume_skips_and_cache_dir_is_keyed(single, tmp_path):
    proc = _run(*TINY, f"hydra.run.dir={tmp_path / 'run'}", f"out_dir={single / 'set'}")
    metrics = json.loads((tmp_path / "run" / "bake_metrics.json").read_text())
    assert metrics["shards_baked"] == [] and metrics["shards_skipped"] == [0, 1, 2], proc.stderr[-2000:]
    _run(*TINY, f"hydra.run.dir={tmp_path / 'run2'}", f"paths.cache_dir={tmp_path / 'cache'}")
    metrics = json.loads((tmp_path / "run2" / "bake_metrics.json").read_text())
    folder = Path(metrics["out_dir"])
    assert folder.parent == tmp_path / "cache" and metrics["model_hash"] in folder.name
    assert folder.name.endswith(metrics["settings_hash"]) and _same(folder, single / "set")


@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_multirun_split_over_two_jobs_equals_the_single_bake(single, tmp_path, launcher):
    _run("-m", "worker.index=0,1", "worker.count=2", f"hydra/launcher={launcher}", *TINY,
         f"hydra.sweep.dir={tmp_path / 'sweep'}", f"out_dir={tmp_path / 'set'}")
    jobs = [json.loads(p.read_text()) for p in sorted((tmp_path / "sweep").glob("*/bake_metrics.json"))]
    assert len(jobs) == 2
    assert sorted(s for j in jobs for s in j["shards_baked"]) == [0, 1, 2]
    assert {tuple(j["shards_baked"]) for j in jobs} == {(0, 2), (1,)}
    assert any(j["verified"] for j in jobs)  # whichever job finished last verified the union
    assert _same(tmp_path / "set", single / "set")


def test_slurm_launcher_config_composes_with_overridable_keys():
    import warnings

    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"),
                               version_base="1.3"), warnings.catch_warnings():
        # our preset shadows the plugin's schema of the same name; Hydra notes that with a UserWarning
        warnings.simplefilter("ignore", UserWarning)
        cfg = compose("bake", overrides=["hydra/launcher=submitit_slurm", "hydra.launcher.partition=cpu",
                                         "hydra.launcher.timeout_min=30", "hydra.launcher.cpus_per_task=4",
                                         "hydra.launcher.mem_gb=8"], return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert (launcher.partition, launcher.timeout_min, launcher.cpus_per_task, launcher.mem_gb) == (
        "cpu",
        30,
        4,
        8,
    )
    assert cfg.bake.num_rays == 1024 and cfg.dataset.n == 600 and cfg.worker.count == 1
