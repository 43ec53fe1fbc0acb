"""Where viewpoint libraries are kept: in memory per process, and on disk across processes.

On disk (under ``$INSPECT_ENV_CACHE``, default ``~/.cache/inspect_env``, in ``viewpoints/``)
a library is three files named by its layout and :func:`library_key`: ``<name>-<key>.npz`` the
viewpoints, ``.scans.npz`` beside it the ideal scans made so far and ``.paths.npz`` the moves
checked so far (both grow as processes use the library: each write merges what is on disk).

Every file is written through a unique temporary file in the same folder and renamed into
place, so concurrent writers (processes or threads) never see or leave a partial file; two
writers merging at once may drop one's new entries, which are then simply computed again. A
file that cannot be read, or whose arrays do not fit the library, is never trusted: it is
rebuilt (or its entries computed again) with a warning.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
import warnings
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import IO, Any

import numpy as np

from inspect_env.env import motion, viewpoint_search
from inspect_env.env.coverage import COVERAGE_RADIUS, NEIGHBOURS
from inspect_env.env.viewpoint_search import Viewpoint
from inspect_env.kinematics import ARM_XML, HOME_QPOS, IKConfig
from inspect_env.layout import Layout
from inspect_env.lidar import LidarConfig
from inspect_env.station import SURFACE_DENSITY
from inspect_env.viewpoints import TILTS

LIBRARY_VERSION = 3
"""Bumped whenever the construction or the file format changes: older files are never read."""

_MEMORY_CACHE = 8  # libraries kept in memory per process
_UNREADABLE = (OSError, ValueError, KeyError, IndexError, TypeError, EOFError, zipfile.BadZipFile)
"""What reading a damaged cache file raises (zip CRC and format errors, wrong arrays)."""

_memory: OrderedDict[str, object] = OrderedDict()


def library_key(
    layout: Layout, n_viewpoints: int, standoffs: Sequence[float], lidar: LidarConfig
) -> str:
    """Hash of everything a library depends on: the layout, the settings, the LiDAR raster,
    the arm, the search's constants and :data:`LIBRARY_VERSION`."""
    geometry = {
        k: v
        for k, v in asdict(lidar).items()
        if k not in ("range_noise", "dropout") and not k.startswith("pose_error")
    }
    blob = json.dumps(
        {
            "version": LIBRARY_VERSION,
            "layout": layout.to_dict(),
            "n_viewpoints": n_viewpoints,
            "standoffs": [float(s) for s in standoffs],
            "tilts": [float(t) for t in TILTS],
            "lidar": geometry,
            "ik": asdict(IKConfig()),
            "arm": hashlib.sha256(ARM_XML.read_bytes()).hexdigest(),
            "home": list(HOME_QPOS),
            "search": [
                viewpoint_search.SENSOR_CLEARANCE,
                viewpoint_search.LINE_OF_SIGHT_TOLERANCE,
                viewpoint_search._TARGETS_PER_VIEW,
                motion.PATH_RESOLUTION,
            ],
            "surface_density": SURFACE_DENSITY,
            "coverage": [COVERAGE_RADIUS, NEIGHBOURS],
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def cache_dir() -> Path:
    """Where libraries are cached: ``$INSPECT_ENV_CACHE/viewpoints`` or
    ``~/.cache/inspect_env/viewpoints``."""
    root = os.environ.get("INSPECT_ENV_CACHE") or Path.home() / ".cache" / "inspect_env"
    return Path(root) / "viewpoints"


def library_path(layout: Layout, key: str) -> Path:
    """The file holding the viewpoints of ``layout`` under ``key``."""
    safe_name = re.sub(r"[^A-Za-z0-9_.-]", "_", layout.name)[:60]
    return cache_dir() / f"{safe_name}-{key[:20]}.npz"


def remember(key: str, library: object) -> None:
    """Keep ``library`` in this process's memory cache (the last few used)."""
    _memory[key] = library
    _memory.move_to_end(key)
    while len(_memory) > _MEMORY_CACHE:
        _memory.popitem(last=False)


def recall(key: str) -> object | None:
    """The library kept in memory under ``key``, if any."""
    if key in _memory:
        _memory.move_to_end(key)
    return _memory.get(key)


def clear_memory() -> None:
    """Forget the libraries kept in memory (the disk cache stays)."""
    _memory.clear()


def _warn(path: Path, err: BaseException, action: str) -> None:
    warnings.warn(
        f"viewpoint cache file {path} is unreadable ({type(err).__name__}: {err}); {action}",
        RuntimeWarning,
        stacklevel=3,
    )


# ---------------------------------------------------------------------- the viewpoints
def save_viewpoints(path: Path, key: str, viewpoints: Sequence[Viewpoint]) -> None:
    """Write a library's viewpoints to ``path`` (``.npz``) atomically."""
    meta = {
        "key": key,
        "version": LIBRARY_VERSION,
        "viewpoints": [
            {
                "component": v.component,
                "component_id": v.component_id,
                "standoff": v.standoff,
                "tilt": v.tilt,
                "duplicate_of": v.duplicate_of,
            }
            for v in viewpoints
        ],
    }
    arrays: dict[str, Any] = dict(  # Any: np.savez's **kwds would also match allow_pickle
        meta=np.array(json.dumps(meta)),
        qpos=np.stack([v.qpos for v in viewpoints]),
        position=np.stack([v.position for v in viewpoints]),
        look_at=np.stack([v.look_at for v in viewpoints]),
    )
    write_atomically(path, lambda f: np.savez(f, **arrays))


def load_viewpoints(path: Path, key: str) -> tuple[Viewpoint, ...] | None:
    """The viewpoints :func:`save_viewpoints` wrote to ``path`` under ``key``; None (with a
    warning) when the file is unreadable, of another format version or key, or its arrays do
    not fit together."""
    try:
        with np.load(path) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {name: data[name] for name in ("qpos", "position", "look_at")}
        if meta.get("version") != LIBRARY_VERSION or meta.get("key") != key:
            raise ValueError(f"written by format {meta.get('version')} for another key")
        k = len(meta["viewpoints"])
        bad = [n for n, a in arrays.items() if a.shape != (k, 7 if n == "qpos" else 3)]
        if bad or not all(np.isfinite(a).all() for a in arrays.values()):
            raise ValueError(f"inconsistent arrays {bad}")
        return tuple(
            Viewpoint(
                index=i,
                qpos=arrays["qpos"][i],
                position=arrays["position"][i],
                look_at=arrays["look_at"][i],
                **entry,
            )
            for i, entry in enumerate(meta["viewpoints"])
        )
    except _UNREADABLE as err:
        _warn(path, err, "rebuilding it")
        return None


# ---------------------------------------------------------------------- scans and moves
def scans_path(path: Path) -> Path:
    """The file beside library file ``path`` holding its scans."""
    return path.with_name(path.stem + ".scans.npz")


def paths_path(path: Path) -> Path:
    """The file beside library file ``path`` holding its checked moves."""
    return path.with_name(path.stem + ".paths.npz")


_SCAN_TYPES = (np.int32, np.float64, np.float32, np.int32)  # geom, dist, normal, samples


def read_scans(path: Path, n_viewpoints: int, n_rays: int) -> dict[int, tuple]:
    """Scans by viewpoint from ``path`` (see :data:`~inspect_env.env.viewpoint_library.
    NominalScan`); empty (with a warning) when the file is unreadable or does not fit."""
    if not path.exists():
        return {}
    try:
        with np.load(path) as data:
            index = data["index"]
            arrays = [data[n] for n in ("geom", "dist", "normal", "samples")]
        n = len(index)
        shapes = [(n, n_rays), (n, n_rays), (n, n_rays, 3), (n, n_rays, NEIGHBOURS)]
        if [a.shape for a in arrays] != shapes or index.ndim != 1:
            raise ValueError("inconsistent arrays")
        if ((index < 0) | (index >= n_viewpoints)).any():
            raise ValueError("viewpoint index out of range")
    except _UNREADABLE as err:
        _warn(path, err, "its scans are made again")
        return {}
    return {
        int(i): tuple(a[j].astype(t) for a, t in zip(arrays, _SCAN_TYPES, strict=True))
        for j, i in enumerate(index.tolist())
    }


def write_scans(path: Path, scans: dict[int, tuple], n_viewpoints: int, n_rays: int) -> None:
    """Merge ``scans`` with those in ``path`` and write them all atomically."""
    merged = {**read_scans(path, n_viewpoints, n_rays), **scans}
    index = np.array(sorted(merged), dtype=np.int32)
    names = ("geom", "dist", "normal", "samples")
    keys = index.tolist()
    arrays: dict[str, Any] = {  # Any: as in save_viewpoints
        name: np.stack([merged[k][i] for k in keys]) for i, name in enumerate(names)
    }
    write_atomically(path, lambda f: np.savez(f, index=index, **arrays))


def read_paths(path: Path, n_viewpoints: int) -> dict[tuple[int, int], bool]:
    """Checked moves ``(a, b) -> free`` from ``path``; empty (with a warning) when the file
    is unreadable or does not fit."""
    if not path.exists():
        return {}
    try:
        with np.load(path) as data:
            pairs, free = data["pairs"], data["free"]
        if pairs.shape != (len(free), 2) or ((pairs < 0) | (pairs >= n_viewpoints)).any():
            raise ValueError("inconsistent arrays")
    except _UNREADABLE as err:
        _warn(path, err, "its moves are checked again")
        return {}
    return {(a, b): bool(ok) for (a, b), ok in zip(pairs.tolist(), free.tolist(), strict=True)}


def write_paths(path: Path, moves: dict[tuple[int, int], bool], n_viewpoints: int) -> None:
    """Merge ``moves`` with those in ``path`` and write them all atomically."""
    merged = {**read_paths(path, n_viewpoints), **moves}
    pairs = np.array(list(merged), dtype=np.int32).reshape(-1, 2)
    free = np.array(list(merged.values()), dtype=bool)
    write_atomically(path, lambda f: np.savez(f, pairs=pairs, free=free))


def write_atomically(path: Path, write: Callable[[IO[bytes]], object]) -> None:
    """Write ``path`` through a unique temporary file in its folder, then rename it into
    place: concurrent writers (processes or threads) never see or leave a partial file."""
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
