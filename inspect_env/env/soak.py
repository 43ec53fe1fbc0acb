"""``python -m inspect_env soak``: resident memory of a long run of the env, and its growth.

glibc's allocator keeps pages a process has freed, so the resident set of a long run grows
with the peak of its temporary arrays (scans, segments, map updates) long after they are
gone, though no Python object leaks. The env hands such pages back now and then
(:func:`inspect_env.env.heap.release_episode`: every
:data:`~inspect_env.env.heap.RESETS_PER_COLLECTION` resets, a full garbage collection, then
:func:`~inspect_env.env.heap.trim_heap`); this command measures what is left: the resident
set after a warm-up and at the end of a run of random actions, episodes reset as they end.
"""

from __future__ import annotations

from collections.abc import Iterator

from inspect_env.env.heap import resident_bytes, trim_heap

__all__ = ["resident_bytes", "run", "trim_heap"]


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
