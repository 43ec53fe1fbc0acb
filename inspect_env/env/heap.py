"""The process heap: hand freed pages back to the system, and measure the resident set.

glibc's allocator keeps pages a process has freed, so the resident set of a long run grows
with the peak of its temporary arrays (scans, segments, map updates) long after they are
gone, though no Python object leaks. The env calls :func:`release_episode` at every reset
(now and then a full garbage collection, then :func:`trim_heap`); ``python -m inspect_env
soak`` (:mod:`inspect_env.env.soak`) measures what is left.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys

PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096

_libc: ctypes.CDLL | bool | None = None  # None: not looked up yet; False: no libc


RESETS_PER_COLLECTION = 16
"""Resets between the env's full garbage collections and heap trims (:func:`release_episode`).

A station's trimesh meshes sit in reference cycles (each mesh's cache and helpers point back
at it), so the meshes of an episode's station, with their arrays and ray-casting structures,
outlive it until a full collection, which Python runs rarely in a process of some 300,000
objects, so a long run's resident set climbs without them (``docs/benchmarks.md``, the soak).
One costs about 0.12 s here, so they are spread out. So is the trim: the next steps' arrays
fault the pages it hands back in again, one by one, and a trim at every reset cost 6-10 % of
the raster scorer's time a step (``docs/benchmarks.md``)."""


def release_episode(resets: int) -> None:
    """Free what the last episodes left at reset number ``resets`` (from 1): every
    :data:`RESETS_PER_COLLECTION` resets, a full garbage collection, then :func:`trim_heap`."""
    if resets % RESETS_PER_COLLECTION == 0:
        gc.collect()
        trim_heap()


def trim_heap() -> None:
    """Return the heap's free pages to the system (glibc's ``malloc_trim``; a no-op
    elsewhere)."""
    global _libc
    if not sys.platform.startswith("linux"):
        return
    if _libc is None:
        name = ctypes.util.find_library("c")
        _libc = ctypes.CDLL(name) if name else False
    if isinstance(_libc, ctypes.CDLL) and hasattr(_libc, "malloc_trim"):
        _libc.malloc_trim(0)


def resident_bytes() -> int:
    """This process's resident set, bytes (Linux ``/proc/self/statm``; 0 where unknown)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * PAGE
    except OSError:
        return 0
