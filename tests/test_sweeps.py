"""Experiment presets (configs/experiment/*.yaml) and real multiruns of their sweeps, collected.

Every preset composes with its script's primary config; the sweep presets define their multirun in
``hydra.sweeper.params`` and launch with joblib (submitit on Slurm from the command line); tiny real
multiruns of train.py and fit.py (joblib, and submitit's local executor) are gathered by the collector.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from momoprt_torch.experiments.collect import collect_runs, expected_sweep_jobs, write_collection

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
PRESETS = sorted(p.stem for p in (CONFIGS / "experiment").glob("*.yaml"))
# preset name prefix -> primary config, when the preset has no "# primary: <name>" line
PREFIX_PRIMARY = [("fig3_", "train"), ("sweep_fit", "fit"), ("sweep_", "train"), ("astronaut", "fit"),
                  ("table1_", "table1"), ("same_renderer_", "reconstruction"),
                  ("benchmark_", "reconstruction"), ("pareto_", "pareto"), ("mitsuba_", "mitsuba_compare")]
TINY_TRAIN = ["model=synthetic", "model.resolution=24", "dataset.k=1", "dataset.shard_size=4",
              "bake.num_rays=16",
              "evaluation.per_distance=1", "evaluation.distances=[1,2]", "evaluation.num_rays=16",
              "evaluation.image_size=0", "progress=false", "regression.progress=false"]
# The default drivers (regression.params) rank ICT components the synthetic head does not have (it has 8
# expression components); the sweeps that keep the default drive the synthetic head with the paper's set.
SYNTHETIC_DRIVERS = "regression.params='shape:0-2,expression:0-2'"
TINY_FIT = ["model=synthetic", "model.resolution=24", "fit=fast", "width=32", "target.num_rays=32",
            "fitter.full_prt.num_rays=16", "progress=false"]
TINY_TRAINING_IN_PROCESS = ["momo_prt.train.bake.num_rays=8", "momo_prt.train.dataset.n=4",
                            "momo_prt.train.dataset.k=1", "momo_prt.train.dataset.shard_size=2",
                            "momo_prt.train.evaluation.distances=[1]",
                            "momo_prt.train.evaluation.per_distance=1",
                            "momo_prt.train.evaluation.num_rays=8"]
TINY_RECONSTRUCTION = ["same_renderer.num_faces=1", "same_renderer.width=24", "fit=fast",
                       "same_renderer.target_bake.num_rays=8", "progress=false",
                       "same_renderer.save_images=false", *TINY_TRAINING_IN_PROCESS]
# One thread everywhere: fast on a shared 2-core machine, and the same synthetic model hash in every process.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1",
       "PYTHONPATH": os.pathsep.join(p for p in [str(ROOT), os.environ.get("PYTHONPATH", "")] if p)}


pytestmark = pytest.mark.usefixtures("one_thread")


def primary_of(name: str) -> str:
    for line in (CONFIGS / "experiment" / f"{name}.yaml").read_text().splitlines():
        if line.startswith("# primary:"):
            return line.split(":", 1)[1].strip()
    for prefix, primary in PREFIX_PRIMARY:
        if name.startswith(prefix):
            return primary
    raise AssertionError(f"configs/experiment/{name}.yaml: no '# primary: <config>' line and no known prefix")


def _compose(primary, overrides=(), hydra=True):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # our launcher presets shadow the plugins' schemas
        return compose(config_name=primary, overrides=list(overrides), return_hydra_config=hydra)


def _script(name):
    spec = importlib.util.spec_from_file_location(f"_sweeps_script_{name}", ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _multirun(script, *args, cwd, ok=True):
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / f"{script}.py"), "-m", *args], cwd=cwd,
                          env=ENV, capture_output=True, text=True, timeout=300, check=False)
    if ok:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _skip_without_primary(primary):
    if not (CONFIGS / f"{primary}.yaml").is_file():
        pytest.skip(f"configs/{primary}.yaml does not exist yet (its script is being written)")


# ------------------------------------------------------------------------------------------ composition
@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_composes_with_its_primary_config(name):
    primary = primary_of(name)
    _skip_without_primary(primary)
    text = (CONFIGS / "experiment" / f"{name}.yaml").read_text()
    assert text.startswith("# @package _global_"), "presets set keys of the primary config: package _global_"
    cfg = _compose(primary, [f"experiment={name}"])
    assert cfg.hydra.runtime.choices.experiment == name and cfg.hydra.job.chdir is False
    for key in cfg:
        if key not in ("hydra", "paths") and OmegaConf.is_config(cfg[key]):
            OmegaConf.to_container(cfg[key], resolve=True)
    jobs, note = expected_sweep_jobs(cfg)
    assert jobs is not None, note
    if name.startswith(("sweep_", "same_renderer_", "benchmark_")):
        assert f"# primary: {primary}" in text
    if name.startswith("sweep_"):
        assert len(jobs) > 1 and cfg.hydra.sweeper.params
        assert cfg.hydra.launcher._target_.endswith("JoblibLauncher")
        assert cfg.hydra.callbacks.job_status._target_.endswith("JobStatusCallback")


EXPECTED_SWEEPS = {  # preset -> primary, swept values (written out: a changed preset shows here), jobs,
    # and a command-line value that replaces one swept key, with the job count it leaves
    "sweep_training_size": ("train", {"dataset.n": ["32", "64", "128", "256"]}, 4, "dataset.n=7", 1),
    "sweep_bake_rays": ("train", {"bake.num_rays": ["128", "256", "512", "1024"]}, 4, "bake.num_rays=7", 1),
    "sweep_coefficients": ("train", {"regression.params": None}, 3, "regression.params=[shape:0]", 1),
    "sweep_fit_shading": ("fit", {"shadings": ["[local]", "[momo_prt]"], "target.seed": ["1", "2", "3", "4"]},
                          8, "target.seed=7", 2),
}


@pytest.mark.parametrize("name", sorted(EXPECTED_SWEEPS))
def test_sweep_preset_job_lists_and_slurm_launcher(name):
    primary, swept, count, replace, remaining = EXPECTED_SWEEPS[name]
    cfg = _compose(primary, [f"experiment={name}"])
    jobs, _ = expected_sweep_jobs(cfg)
    assert len(jobs) == count and all(f"experiment={name}" in job for job in jobs)
    for key, values in swept.items():
        seen = list(dict.fromkeys(o.split("=", 1)[1] for job in jobs for o in job if o.startswith(key + "=")))
        assert len(seen) > 1 and (values is None or seen == values), seen
    # the command line replaces a preset's values and its launcher
    cfg = _compose(primary, [f"experiment={name}", replace, "hydra/launcher=submitit_slurm",
                             "hydra.launcher.partition=cpu", "hydra.launcher.timeout_min=30"])
    jobs, _ = expected_sweep_jobs(cfg)
    assert len(jobs) == remaining and all(replace in [o.replace("\\", "") for o in job] for job in jobs)
    launcher = OmegaConf.to_container(cfg.hydra.launcher, resolve=False)
    assert launcher["_target_"].endswith("SlurmLauncher") and launcher["partition"] == "cpu"
    # every key must be one submitit accepts (the plugin prefixes non-generic keys with "slurm_")
    from hydra_plugins.hydra_submitit_launcher.config import BaseQueueConf
    from submitit.slurm.slurm import SlurmExecutor

    generic = set(OmegaConf.structured(BaseQueueConf).keys()) | {"max_num_timeout", "_target_"}
    unknown = [k for k in launcher if k not in generic and k not in SlurmExecutor._valid_parameters()]
    assert unknown == [], f"launcher keys submitit would refuse: {unknown}"


def test_same_renderer_presets_pin_the_readme_settings():
    syn = _compose("reconstruction", ["experiment=same_renderer_synthetic"], hydra=False)
    ict = _compose("reconstruction", ["experiment=same_renderer_ict"], hydra=False)
    for cfg in (syn, ict):
        sr = cfg.same_renderer
        assert cfg.protocol == "same_renderer"
        assert (sr.num_faces, sr.width, sr.light, sr.target_bake.num_rays, sr.target_bake.kind) == \
            (20, 128, "side", 1024, "matrix")
        assert cfg.fit.stages[0].iterations == 300 and sr.target_bake.regions is None
    assert syn.model.name_or_path == "synthetic" and syn.momo_prt.train.params == "all"
    assert ict.model.name_or_path == "ict" and ict.fit.stages[0].lr_scale == 0.5
    assert list(ict.momo_prt.train.params) == ["shape:0", "shape:1", "shape:2", "expression:0",
                                               "expression:1", "expression:2"]


# ------------------------------------------------------------------------------------------ single runs
def test_presets_run_in_process_with_tiny_overrides(tmp_path):
    """fig3_synthetic (train.py) and same_renderer_synthetic (reconstruction.py) run end to end."""
    cfg = _compose("train", ["experiment=fig3_synthetic", *TINY_TRAIN, "dataset.n=6", "compare_adam=false",
                             "workers=1", f"paths.output_dir={tmp_path / 'fig3'}",
                             f"paths.cache_dir={tmp_path / 'cache'}"], hydra=False)
    assert cfg.bake.kind == "matrix" and cfg.evaluation.num_rays == 16  # preset, then the tiny overrides
    err = _script("train").main(cfg)
    fig3 = json.loads((tmp_path / "fig3" / "metrics.json").read_text())["error_within_2sigma"]
    # the job returns its headline number; 6 training shapes of the synthetic head (which barely
    # self-shadows) already help under ambient light (measured MoMo-PRT / local 0.78) and stay about
    # level under the side light (1.04); deterministic (seeded bakes)
    assert err == pytest.approx(fig3["momo_prt/side"])
    assert fig3["momo_prt/ambient"] < 0.9 * fig3["local/ambient"], fig3
    assert fig3["momo_prt/side"] < 1.2 * fig3["local/side"], fig3
    cfg = _compose(
        "reconstruction",
        [
            "experiment=same_renderer_synthetic",
            "model=synthetic",
            "model.resolution=24",
            *TINY_RECONSTRUCTION,
            f"paths.output_dir={tmp_path / 't2'}",
            f"paths.cache_dir={tmp_path / 'cache'}",
        ],
        hydra=False,
    )
    out = _script("reconstruction").run(cfg)
    assert set(out) == {"means", "goals", "tests"}
    metrics = json.loads((tmp_path / "t2" / "metrics.json").read_text())
    # tiny, preset's light
    assert (metrics["num_faces"], metrics["width"], metrics["light"]) == (1, 24, "side")
    assert metrics["transfer"]["trained"]  # no checkpoint given: trained in-process with the preset's params


@pytest.mark.slow
@pytest.mark.parametrize("name", ["fig3_ict", "same_renderer_ict"])
def test_ict_presets_run_with_tiny_overrides(name, tmp_path):
    common = [f"paths.output_dir={tmp_path / 'run'}", f"paths.cache_dir={tmp_path / 'cache'}"]
    if name == "fig3_ict":
        cfg = _compose(
            "train",
            [
                f"experiment={name}",
                *TINY_TRAIN[2:],
                "dataset.n=8",
                "compare_adam=false",
                "workers=1",
                *common,
            ],
            hydra=False,
        )
        err = _script("train").main(cfg)
        fig3 = json.loads((tmp_path / "run" / "metrics.json").read_text())["error_within_2sigma"]
        assert err == pytest.approx(fig3["momo_prt/side"]) and err < fig3["local/side"], fig3
    else:
        cfg = _compose("reconstruction", [f"experiment={name}", *TINY_RECONSTRUCTION, *common], hydra=False)
        assert _script("reconstruction").run(cfg)["means"]
    assert (tmp_path / "run" / "metrics.json").is_file()


# ------------------------------------------------------------------------------------------ real multiruns
def test_train_multirun_partial_sweep_is_collected(tmp_path):
    """Two jobs (the command line replaces the preset's dataset.n values and its launcher: Hydra's basic
    launcher runs them in the one process, cheaper than spawning workers); one fails. Collected as an ok row
    and a failed row whose reason is the job's exception, logged by the job_status callback."""
    sweep = tmp_path / "sweep"
    proc = _multirun(
        "train",
        "experiment=sweep_training_size",
        "dataset.n=6,0",
        *TINY_TRAIN,
        SYNTHETIC_DRIVERS,
        "hydra/launcher=basic",
        f"hydra.sweep.dir={sweep}",
        f"paths.cache_dir={tmp_path / 'cache'}",
        cwd=tmp_path,
        ok=False,
    )
    # dataset.n=0 fails before baking; Hydra re-raises the failure
    assert proc.returncode != 0 and "n: expected an int >= 1, got 0" in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "sweep"]  # nothing else written
    c = collect_runs(sweep)
    assert [(r.num, r.status) for r in c.runs] == [(0, "ok"), (1, "failed")]
    assert c.sweeps[0].expected_count == 2 and c.parameters == ["dataset.n"]
    ok, failed = c.runs
    assert ok.params["dataset.n"] == "6" and ok.metrics["training_set.samples"] == 6
    assert ok.experiment == "sweep_training_size" and ok.name == "train"
    assert failed.reason == "ValueError: n: expected an int >= 1, got 0"
    assert "Traceback" in (sweep / "1" / "train.log").read_text()  # the callback logged it in the job's log
    assert json.loads((sweep / "0" / "job_status.json").read_text())["status"] == "completed"
    out = write_collection(c, tmp_path / "report", y=["error_within_2sigma.momo_prt/side"])
    assert out["x"] == "dataset.n" and [p.name for p in out["plots"]] == [
        "error_within_2sigma.momo_prt_side_vs_dataset.n.png"
    ]
    md = out["markdown"].read_text()
    assert (
        md.count("| ok |") == 1
        and "sweep/1 [failed] dataset.n=0: ValueError: n: expected an int >= 1, got 0" in md
    )


def test_train_multirun_joblib_runs_the_presets_own_job_list(tmp_path):
    """sweep_coefficients with no sweep on the command line: its hydra.sweeper.params give 3 joblib jobs
    (1+1, 3+3, 6+6 driving coefficients), all from the one training set baked beforehand by a single run
    of the same preset."""
    tiny = [*TINY_TRAIN, "dataset.n=8", f"paths.cache_dir={tmp_path / 'cache'}"]
    single = _compose(
        "train",
        [
            "experiment=sweep_coefficients",
            *tiny,
            SYNTHETIC_DRIVERS,
            f"paths.output_dir={tmp_path / 'single'}",
        ],
        hydra=False,
    )
    _script("train").main(single)  # bakes the shared set (the preset's documented first step)
    sweep = tmp_path / "sweep"
    _multirun(
        "train",
        "experiment=sweep_coefficients",
        *tiny,
        "hydra.launcher.n_jobs=2",
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )
    c = collect_runs(sweep)
    assert [r.status for r in c.runs] == ["ok"] * 3 and c.sweeps[0].expected_count == 3
    assert [sum(k.startswith("coefficients.") for k in r.metrics) for r in c.runs] == [2, 6, 12]
    assert len({r.metrics["training_set.dir"] for r in c.runs}) == 1  # one shared training set
    assert c.runs[0].params["regression.params"] == "[shape:0,expression:0]"  # Hydra's escapes removed


def test_fit_multirun_joblib_is_collected(tmp_path):
    """fit.py's sweep preset, 2 jobs through the joblib launcher. n_jobs=1 runs them one after the other in
    the launching process: parallel worker processes (tested above with train.py) would each spend more
    time importing torch and the renderer than fitting these tiny targets."""
    sweep = tmp_path / "sweep"
    _multirun(
        "fit",
        "experiment=sweep_fit_shading",
        "shadings=[local]",
        "target.seed=1,2",
        *TINY_FIT,
        "hydra.launcher.n_jobs=1",
        f"hydra.sweep.dir={sweep}",
        f"paths.cache_dir={tmp_path / 'cache'}",
        cwd=tmp_path,
    )
    c = collect_runs(sweep)
    assert [r.status for r in c.runs] == ["ok", "ok"] and c.parameters == ["target.seed"]
    a, b = c.runs
    assert (a.params["target.seed"], b.params["target.seed"]) == ("1", "2")
    assert (
        a.metrics["fits.local.shape_rms_mm"] > 0
        and a.metrics["fits.local.shape_rms_mm"] != b.metrics["fits.local.shape_rms_mm"]
    )
    out = write_collection(c, tmp_path / "report", y=["fits.*.shape_rms_mm"])
    assert out["metrics"] == ["fits.local.shape_rms_mm"] and len(out["plots"]) == 1


@pytest.mark.slow
def test_train_job_through_submitit_local(tmp_path):
    """The submitit code path (as on Slurm) with its local executor: one job, collected as ok."""
    sweep = tmp_path / "sweep"
    _multirun(
        "train",
        "experiment=sweep_training_size",
        "dataset.n=6",
        *TINY_TRAIN,
        "hydra/launcher=submitit_local",
        f"hydra.sweep.dir={sweep}",
        f"paths.cache_dir={tmp_path / 'cache'}",
        cwd=tmp_path,
    )
    c = collect_runs(sweep)
    assert [r.status for r in c.runs] == ["ok"] and c.sweeps[0].expected_count == 1
    assert (sweep / ".submitit").is_dir() and c.runs[0].metrics["training_set.samples"] == 6
