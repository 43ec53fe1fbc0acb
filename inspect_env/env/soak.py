"""``python -m inspect_env soak``: resident memory of a long run of the env, and its growth.

glibc's allocator keeps pages a process has freed, so the resident set of a long run grows
with the peak of its temporary arrays (scans, segments, map updates) long after they are
gone, though no Python object leaks. The env hands such pages back at every reset
(:func:`trim_heap`); this command measures what is left: the resident set after a warm-up
and at the end of a run of random actions, episodes reset as they end.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from collections.abc import Iterator

PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096

_libc = None


def trim_heap() -> None:
    """Return the heap's free pages to the system (glibc's ``malloc_trim``; a no-op
    elsewhere)."""
    global _libc
    if not sys.platform.startswith("linux"):
        return
    if _libc is None:
        name = ctypes.util.find_library("c")
        _libc = ctypes.CDLL(name) if name else False
    if _libc and hasattr(_libc, "malloc_trim"):
        _libc.malloc_trim(0)


def resident_bytes() -> int:
    """This process's resident set, bytes (Linux ``/proc/self/statm``; 0 where unknown)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * PAGE
    except OSError:
        return 0


def run(steps: int = 10_000, warmup: int = 500, detector: str = "oracle") -> Iterator[str]:
    """Yield the soak's report lines: resident memory every tenth of the run and the growth
    from the end of the warm-up to the end."""
    from inspect_env.env.environment import InspectStationEnv

    if not 0 < warmup < steps:
        raise ValueError(f"warmup must be in (0, steps), got warmup={warmup}, steps={steps}")
    env = InspectStationEnv(detector=detector)
    env.action_space.seed(0)
    env.reset(seed=0)
    yield f"soak: {steps} random steps of InspectStation-v1 ({detector} detector), resets as needed"
    marks = sorted({warmup, *range(steps // 10, steps + 1, steps // 10)})
    start = None
    for step in range(1, steps + 1):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
        if step in marks:
            rss = resident_bytes()
            start = rss if step == warmup else start
            yield f"step {step:6d}: resident {rss / 2**20:7.1f} MiB"
    end = resident_bytes()
    growth = 100.0 * (end - start) / start if start else float("nan")
    yield f"growth from step {warmup} to step {steps}: {growth:+.1f} %"
    env.close()
