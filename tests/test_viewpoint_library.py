"""The viewpoint library: deterministic content, a disk cache that survives damage and
concurrent writers, and a clear, fast failure for a station the arm cannot view."""

import dataclasses

import numpy as np
import pytest

from inspect_env import LidarConfig
from inspect_env.env import viewpoint_library
from inspect_env.env.viewpoint_library import ViewpointLibrary, build_library, get_library

LIDAR = LidarConfig(rows=16, cols=16)
STANDOFFS = (2.0, 3.5, 5.0)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("INSPECT_ENV_CACHE", str(tmp_path))
    monkeypatch.setattr(viewpoint_library, "_memory", type(viewpoint_library._memory)())
    return tmp_path / "viewpoints"


def _same(a: ViewpointLibrary, b: ViewpointLibrary) -> bool:
    return (
        a.key == b.key
        and np.array_equal(a.qpos, b.qpos)
        and np.array_equal(a.visibility, b.visibility)
        and all(
            np.array_equal(getattr(a.nominal_hits(k), name), getattr(b.nominal_hits(k), name))
            for k in range(len(a))
            for name in ("geom_id", "dist", "normal")
        )
    )


def test_build_is_deterministic_and_the_cache_round_trips(gateway, cache):
    built = build_library(gateway, 6, STANDOFFS, LIDAR)
    assert _same(built, build_library(gateway, 6, STANDOFFS, LIDAR))
    cached = get_library(gateway, 6, STANDOFFS, LIDAR)
    (path,) = cache.glob("*.npz")
    assert _same(built, cached) and _same(built, ViewpointLibrary.load(path))
    assert not list(cache.glob("*.tmp")), "no temporary file is left behind"


@pytest.mark.parametrize("damage", ["truncate", "garbage", "wrong_arrays"])
def test_a_damaged_cache_file_is_rebuilt_not_trusted(gateway, cache, damage):
    good = get_library(gateway, 6, STANDOFFS, LIDAR)
    (path,) = cache.glob("*.npz")
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "garbage":
        path.write_bytes(b"\x00not a zip file" * 100)
    else:  # a readable file whose arrays do not fit together
        with np.load(path) as data:
            arrays = dict(data)
        arrays["qpos"] = arrays["qpos"][:2]
        np.savez_compressed(path, **arrays)
    viewpoint_library._memory.clear()
    rebuilt = get_library(gateway, 6, STANDOFFS, LIDAR)
    assert _same(good, rebuilt)
    assert _same(good, ViewpointLibrary.load(path)), "the damaged file is replaced"


def test_a_base_whose_arm_collides_at_home_fails_at_once_naming_it(gateway):
    # past layout validation (which refuses such a base): the library checks on its own
    module = gateway.components[0]
    base = dataclasses.replace(gateway.arm_bases[0], pos=np.asarray(module.pos, dtype=float))
    layout = dataclasses.replace(gateway, arm_bases=(base,))
    with pytest.raises(ValueError, match=f"base {base.name!r}.*{module.name!r}.*home pose"):
        build_library(layout, 6, STANDOFFS, LIDAR)  # before any IK: no minutes-long search
