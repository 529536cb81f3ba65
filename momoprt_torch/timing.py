"""Timing helpers shared by every benchmark: warm-up, round-robin repeats, medians.

On a shared 2-core machine single timings mean little; what holds up is a ratio of medians measured side by
side. :func:`time_round_robin` runs every candidate once per round, in turn, so a load change hits them all
alike, and reports medians (and quartiles) after warm-up.

Example:
    >>> import torch
    >>> x = torch.randn(256, 256)
    >>> stats = time_round_robin({"mm": lambda: x @ x, "add": lambda: x + x}, repeats=5, warmup=1)
    >>> stats["mm"].median > 0
    True
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import platform
import statistics
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field

import torch

__all__ = ["CLOCKS", "MemoryPeak", "TimingStats", "gc_paused", "machine_info", "peak_memory",
           "process_cpu_seconds", "resident_bytes", "time_call", "time_once", "time_round_robin",
           "torch_threads"]

#: ``wall``: elapsed time (what a user waits); ``cpu``: CPU time of this process (all its threads), far
#: less sensitive to other jobs on the machine but blind to work done in child processes.
CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.process_time}


@dataclass
class TimingStats:
    """Seconds per call of one timed function.

    Attributes:
        median: median over the timed rounds.
        q1, q3: lower and upper quartiles (spread, for plots and to judge noise).
        min: fastest round.
        repeats: number of timed rounds.
        clock: ``wall`` or ``cpu``.
        samples: every timed round, in order.
    """

    median: float
    q1: float
    q3: float
    min: float
    repeats: int
    clock: str
    samples: list[float] = field(default_factory=list, repr=False)

    def to_dict(self, samples: bool = False) -> dict:
        d = asdict(self)
        if not samples:
            d.pop("samples")
        return d

    @classmethod
    def from_samples(cls, samples: list[float], clock: str = "wall") -> TimingStats:
        if not samples:
            raise ValueError("samples: expected at least one timing, got none")
        s = sorted(samples)
        q = statistics.quantiles(s, n=4, method="inclusive") if len(s) > 1 else [s[0], s[0], s[0]]
        return cls(median=statistics.median(s), q1=q[0], q3=q[2], min=s[0], repeats=len(s), clock=clock,
                   samples=list(samples))


def _clock(name: str) -> Callable[[], float]:
    if name not in CLOCKS:
        raise ValueError(f"clock: expected one of {sorted(CLOCKS)}, got {name!r}")
    return CLOCKS[name]


def time_once(fn: Callable[[], object], clock: str = "wall") -> tuple[float, object]:
    """Time a single call (for work too slow to repeat, such as a full PRT bake); returns (seconds,
    result)."""
    now = _clock(clock)
    t = now()
    out = fn()
    return now() - t, out


def time_call(fn: Callable[[], object], repeats: int = 15, warmup: int = 2) -> dict[str, TimingStats]:
    """Seconds per call of one function on both clocks, measured on the same calls: ``{"wall": ..., "cpu":
    ...}`` (see :data:`CLOCKS`), after ``warmup`` untimed calls.

    Example:
        >>> stats = time_call(lambda: sum(range(1000)), repeats=3)
        >>> sorted(stats), stats["wall"].repeats
        (['cpu', 'wall'], 3)
    """
    for _ in range(max(int(warmup), 0)):
        fn()
    wall, cpu = [], []
    for _ in range(max(1, int(repeats))):
        w, c = time.perf_counter(), time.process_time()
        fn()
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return {"wall": TimingStats.from_samples(wall, "wall"), "cpu": TimingStats.from_samples(cpu, "cpu")}


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Collect once, then keep Python's cyclic garbage collector off inside the block (as :mod:`timeit`
    does): a collection pass lands on whichever call allocates at the wrong moment, often outside the
    code being timed, and a few ms of it skews a median of few samples. Restores the previous state."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def time_round_robin(
    fns: Mapping[str, Callable[[], object]],
    repeats: int = 15,
    warmup: int = 2,
    min_time: float = 0.0,
    max_repeats: int = 400,
    clock: str = "wall",
) -> dict[str, TimingStats]:
    """Median time per call of several functions, run in turn each round (the garbage collector paused, see
    :func:`gc_paused`).

    Args:
        fns: name -> zero-argument callable.
        repeats: timed rounds (at least 1).
        warmup: untimed rounds first (caches, allocator, lazy initialisation); at least 1.
        min_time: run more rounds (up to ``max_repeats``) until each function has run about this many seconds
            in total, so that fast functions get enough samples for a stable median.
        max_repeats: cap on the rounds ``min_time`` may ask for.
        clock: ``wall`` (elapsed) or ``cpu`` (process CPU time).

    Returns:
        name -> :class:`TimingStats` (seconds per call).

    Raises:
        ValueError: on an empty ``fns``, ``repeats < 1`` or an unknown clock.
    """
    if not fns:
        raise ValueError("fns: expected at least one function to time, got none")
    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    now = _clock(clock)
    warmup = max(int(warmup), 1)
    t = now()
    for _ in range(warmup):
        for f in fns.values():
            f()
    per_round = (now() - t) / warmup
    if min_time > 0 and per_round > 0:
        repeats = int(min(max_repeats, max(repeats, min_time * len(fns) / per_round)))
    samples: dict[str, list[float]] = {k: [] for k in fns}
    with gc_paused():
        for _ in range(repeats):
            for k, f in fns.items():
                t = now()
                f()
                samples[k].append(now() - t)
    return {k: TimingStats.from_samples(v, clock) for k, v in samples.items()}


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run a block with ``threads`` torch intra-op threads (``None``/0: leave as is), restoring the count
    after.

    The scripts default to one thread: on a shared 2-core machine two OpenMP threads competing with another
    process make every op wait for a time slice, and the paper times MoMo-PRT on one thread.
    """
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def process_cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux ``/proc``), NaN where unavailable."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return math.nan


def resident_bytes() -> int:
    """Resident set size of this process in bytes (Linux ``/proc/self/statm``); -1 where unavailable."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return -1


@dataclass
class MemoryPeak:
    """What :func:`peak_memory` saw: resident bytes at the start, the highest sample, and their difference
    (the memory a block needed on top of what the process already held)."""

    start_bytes: int = -1
    peak_bytes: int = -1

    @property
    def increase_mb(self) -> float:
        """``(peak - start) / 2**20``; NaN where the resident size cannot be read."""
        if self.start_bytes < 0 or self.peak_bytes < 0:
            return math.nan
        return (self.peak_bytes - self.start_bytes) / 2**20

    @property
    def peak_mb(self) -> float:
        return self.peak_bytes / 2**20 if self.peak_bytes >= 0 else math.nan


def _sample_resident(out: MemoryPeak, stop: threading.Event, interval_s: float) -> None:
    while not stop.wait(interval_s):
        out.peak_bytes = max(out.peak_bytes, resident_bytes())


@contextlib.contextmanager
def peak_memory(interval_s: float = 0.002) -> Iterator[MemoryPeak]:
    """Sample this process's resident size every ``interval_s`` seconds in a thread while a block runs.

    torch's CPU allocator returns freed blocks to the system, so the resident size follows the tensors a
    block holds; a peak shorter than the interval can be missed (a lower bound, then).

    The increase is what the block added to the resident size: in a long-lived process, freed memory that
    the C allocator kept (and an allocation reuses) does not count again, so measure in a fresh process for
    absolute numbers (``tests/test_timing.py`` does).

    Example:
        >>> import torch
        >>> with peak_memory() as mem:
        ...     x = torch.ones(64, 2**20 // 4)  # 64 MiB
        >>> mem.peak_bytes >= mem.start_bytes, isinstance(mem.increase_mb, float)
        (True, True)
    """
    out = MemoryPeak(resident_bytes(), resident_bytes())
    stop = threading.Event()
    thread = threading.Thread(target=_sample_resident, args=(out, stop, interval_s), daemon=True)
    thread.start()
    try:
        yield out
    finally:
        stop.set()
        thread.join()
        out.peak_bytes = max(out.peak_bytes, resident_bytes())


def machine_info() -> dict:
    """What a timing ran on: Python, torch and its threads, CPUs, processor, platform and the load average
    (timings on a shared machine are only comparable with the load next to them)."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {"python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
            "platform": platform.platform(), "loadavg_1m": load[0], "loadavg_5m": load[1]}
