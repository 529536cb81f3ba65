import gc
import math
import subprocess
import sys
import time

import pytest

from momoprt_torch.timing import TimingStats, gc_paused, time_once, time_round_robin


def test_round_robin_orders_and_warms_up():
    calls = {"fast": 0, "slow": 0}

    def fast():
        calls["fast"] += 1

    def slow():
        calls["slow"] += 1
        time.sleep(0.004)

    stats = time_round_robin({"fast": fast, "slow": slow}, repeats=5, warmup=2)
    # Two warm-up rounds are not timed; every function runs once per round.
    assert calls == {"fast": 7, "slow": 7}
    assert stats["slow"].repeats == 5 and len(stats["slow"].samples) == 5
    assert stats["slow"].median >= 0.004 > stats["fast"].median
    assert stats["slow"].q1 <= stats["slow"].median <= stats["slow"].q3


def test_timed_rounds_run_with_the_garbage_collector_paused_and_restore_it():
    seen = []
    stats = time_round_robin({"f": lambda: seen.append(gc.isenabled())}, repeats=3, warmup=1)
    # the warm-up round runs as the caller left it; the timed rounds with collection off
    assert seen == [True, False, False, False] and stats["f"].repeats == 3 and gc.isenabled()
    gc.disable()
    try:
        with gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()  # a caller's disabled collector stays disabled
    finally:
        gc.enable()
    with pytest.raises(RuntimeError), gc_paused():
        raise RuntimeError("inside")
    assert gc.isenabled()  # restored on error too


def test_min_time_adds_rounds_up_to_cap():
    stats = time_round_robin({"f": lambda: time.sleep(0.001)}, repeats=2, warmup=1, min_time=0.02,
                             max_repeats=8)
    assert 2 < stats["f"].repeats <= 8


def test_median_is_robust_to_one_outlier():
    s = TimingStats.from_samples([1.0, 1.0, 1.0, 1.0, 100.0])
    assert s.median == 1.0 and s.min == 1.0 and "samples" not in s.to_dict()


def test_cpu_clock_ignores_sleep():
    stats = time_round_robin({"sleep": lambda: time.sleep(0.01)}, repeats=3, warmup=1, clock="cpu")
    assert stats["sleep"].median < 0.005 and stats["sleep"].clock == "cpu"


def test_time_once_returns_result():
    seconds, out = time_once(lambda: 42)
    assert out == 42 and seconds >= 0


@pytest.mark.parametrize("kwargs, match", [({"fns": {}}, "at least one"),
                                           ({"fns": {"f": lambda: 0}, "repeats": 0}, "repeats"),
                                           ({"fns": {"f": lambda: 0}, "clock": "gpu"}, "clock")])
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        time_round_robin(**kwargs)


def test_empty_samples_rejected():
    with pytest.raises(ValueError, match="at least one"):
        TimingStats.from_samples([])


def test_torch_threads_restores_count_even_on_error():
    import torch

    from momoprt_torch.timing import torch_threads

    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(1):
        raise RuntimeError("boom")
    assert torch.get_num_threads() == before
    with torch_threads(None):
        assert torch.get_num_threads() == before


def test_machine_info_keys():
    from momoprt_torch.timing import machine_info

    info = machine_info()
    assert {"python", "torch", "torch_threads", "cpu_count", "loadavg_1m"} <= set(info)


_PEAK = """
import time, torch
from momoprt_torch.timing import peak_memory
with peak_memory() as kept:
    x = torch.ones(64, 2**20 // 4)  # 64 MiB, alive at the end of the block
with peak_memory() as freed:
    y = torch.ones(96, 2**20 // 4)  # 96 MiB, freed inside the block: only the sampling thread sees it
    time.sleep(0.1)
    del y
print(kept.increase_mb, freed.increase_mb)
"""


def test_peak_memory_measures_a_tensor_kept_and_one_freed_inside_the_block():
    # a fresh process: in a long-lived one, memory the allocator kept from earlier work is reused unseen
    out = subprocess.run([sys.executable, "-c", _PEAK], capture_output=True, text=True, timeout=120,
                         check=True)
    kept, freed = (float(v) for v in out.stdout.split())
    if math.isnan(kept):
        pytest.skip("the resident size cannot be read on this platform (no /proc)")
    # measured 64.0 and 96.0 MiB (the tensors' sizes); the bounds leave 8 MiB for allocator overhead
    assert 60.0 <= kept <= 72.0 and 90.0 <= freed <= 104.0, (kept, freed)
