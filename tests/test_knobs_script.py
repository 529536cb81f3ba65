"""The knob sweep (speed against error) end to end with tiny settings."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_knob_sweep_writes_table_and_pareto_plot(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "scripts" / "knobs.py"), "model=synthetic", "dataset.n=10",
           "dataset.k=1", "dataset.shard_size=5",
           "bake.num_rays=16", "evaluation.per_distance=1", "evaluation.distances=[1,2]",
           "evaluation.num_rays=32",
           "knobs.sample_counts=[6,10]", "knobs.ray_counts=[16]", "knobs.ridges=[0,1]", "progress=false",
           "workers=1", f"hydra.run.dir={run}", f"paths.cache_dir={tmp_path / 'cache'}"]
    out = subprocess.run(cmd, check=False, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = json.loads((run / "knobs.json").read_text())
    knobs = {r["knob"] for r in rows}
    assert knobs == {"training shapes", "driving coefficients", "ridge weight", "transfer kind", "bake rays"}
    assert all(r["time_s"] > 0 and 0 <= r["error_side"] < 100 for r in rows)
    assert (run / "pareto.png").stat().st_size > 1000
    assert "| knob |" in (run / "knobs.md").read_text()
