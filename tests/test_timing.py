import time

import pytest

from momoprt_torch.timing import TimingStats, time_once, time_round_robin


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
