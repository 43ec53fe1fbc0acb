"""The viewpoint library: deterministic content found by the batched search, scans made on
first use, a disk cache that survives damage and concurrent writers, and a clear, fast
failure for a station the arm cannot view."""

import dataclasses
import re
import threading

import numpy as np
import pytest

from inspect_env import LidarConfig
from inspect_env.env import viewpoint_cache
from inspect_env.env.viewpoint_library import ViewpointLibrary, build_library, get_library
from inspect_env.ik_batch import Descents
from inspect_env.procedural import random_layout
from inspect_env.station import build_station

LIDAR = LidarConfig(rows=16, cols=16)
STANDOFFS = (2.0, 3.5, 5.0)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("INSPECT_ENV_CACHE", str(tmp_path))
    monkeypatch.setattr(viewpoint_cache, "_memory", type(viewpoint_cache._memory)())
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


def _reload(layout) -> ViewpointLibrary:
    viewpoint_cache.clear_memory()
    return get_library(layout, 6, STANDOFFS, LIDAR)


def test_build_is_deterministic_and_the_cache_round_trips(gateway, cache):
    built = build_library(gateway, 6, STANDOFFS, LIDAR)
    assert np.array_equal(built.qpos, build_library(gateway, 6, STANDOFFS, LIDAR).qpos)
    cached = get_library(gateway, 6, STANDOFFS, LIDAR)
    assert np.array_equal(built.qpos, cached.qpos)
    assert cached.visibility.any(axis=1).all()  # reading visibility scans every viewpoint
    cached.path(build_station(gateway), 0, 1)
    cached.save_paths()
    assert {p.name.split(".", 1)[1] for p in cache.glob("*.npz")} == {
        "npz", "scans.npz", "paths.npz"
    }  # fmt: skip
    again = _reload(gateway)
    assert len(again.scans) == len(again) and (0, 1) in again.paths  # from disk, not recomputed
    assert _same(cached, again)
    assert not list(cache.glob("*.tmp")), "no temporary file is left behind"


def test_scans_are_made_on_first_use_and_equal_a_full_build(gateway, cache):
    library = get_library(gateway, 6, STANDOFFS, LIDAR)
    assert library.scans == {}  # building the library scanned nothing
    library.nominal_hits(2)
    assert set(library.scans) == {2}
    fresh = build_library(gateway, 6, STANDOFFS, LIDAR, library.key)
    assert _same(library, fresh)


def test_every_viewpoint_is_the_ik_solution_of_its_pose(gateway):
    """The batched search keeps solve_ik's result for the candidate it accepts."""
    station = build_station(gateway)
    library = build_library(gateway, 6, STANDOFFS, LIDAR)
    for view in library.viewpoints:
        q = station.kinematics.solve_ik(view.position, view.look_at - view.position)
        np.testing.assert_allclose(view.qpos, q, atol=1e-9)


def test_batched_descents_equal_one_at_a_time(gateway):
    kinematics = build_station(gateway).kinematics
    rng = np.random.default_rng(3)
    qs = rng.uniform(kinematics.lower, kinematics.upper, (40, 7))
    poses = [kinematics.site_pose(q) for q in qs]
    targets = np.array([p for p, _ in poses]) + rng.normal(0.0, 0.3, (40, 3))
    directions = np.array([r[:, 2] for _, r in poses])
    pool = Descents(kinematics)
    pool.add(np.broadcast_to(kinematics.home, (40, 7)), targets, directions, np.arange(40))
    batched = {}
    while len(pool):
        for tag, ok, q in zip(*pool.step(), strict=True):
            batched[int(tag)] = q if ok else None
    pairs = zip(targets, directions, strict=True)
    serial = [kinematics._descend(kinematics.home, t, d) for t, d in pairs]
    assert sum(q is not None for q in serial) >= 10  # both outcomes are exercised
    for i, q in enumerate(serial):
        assert (q is None) == (batched[i] is None)
        if q is not None:
            np.testing.assert_allclose(batched[i], q, atol=1e-8)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "wrong_arrays"])
def test_a_damaged_cache_file_is_rebuilt_not_trusted(gateway, cache, damage):
    good = get_library(gateway, 6, STANDOFFS, LIDAR)
    good.nominal_hits(0)
    good.save_paths()
    path = good.file
    for file in (path, viewpoint_cache.scans_path(path)):
        if damage == "truncate":
            file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])
        elif damage == "garbage":
            file.write_bytes(b"\x00not a zip file" * 100)
        else:  # a readable file whose arrays do not fit together
            with np.load(file) as data:
                arrays = dict(data)
            name = "qpos" if file == path else "dist"
            arrays[name] = arrays[name][..., :2]
            np.savez(file, **arrays)
    with pytest.warns(RuntimeWarning) as caught:
        rebuilt = _reload(gateway)
        assert rebuilt.scans == {}, "the damaged scans were not trusted"
        assert _same(good, rebuilt)
        rebuilt.save_paths()
    said = [str(w.message) for w in caught]
    assert any(re.search("unreadable.*rebuilding", m) for m in said), said  # the library
    assert any(re.search("unreadable.*scans are made again", m) for m in said), said
    assert _same(good, _reload(gateway)), "the damaged files are replaced"


def test_concurrent_writers_leave_a_whole_file(gateway, cache):
    library = get_library(gateway, 6, STANDOFFS, LIDAR)
    for k in range(len(library)):
        library.scan(k)
    path = viewpoint_cache.scans_path(library.file)
    errors = []

    def write(k: int) -> None:
        try:
            for _ in range(5):
                scans = {k: library.scans[k]}
                viewpoint_cache.write_scans(path, scans, len(library), LIDAR.n_rays)
                viewpoint_cache.save_viewpoints(library.file, library.key, library.viewpoints)
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=write, args=(k,)) for k in range(len(library))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and not list(cache.glob(".*.tmp"))
    read = viewpoint_cache.read_scans(path, len(library), LIDAR.n_rays)
    assert read and all(np.array_equal(read[k][1], library.scans[k][1]) for k in read)
    assert viewpoint_cache.load_viewpoints(library.file, library.key) is not None


def test_the_cache_key_covers_what_changes_the_library(gateway):
    key = viewpoint_cache.library_key(gateway, 6, STANDOFFS, LIDAR)
    moved = dataclasses.replace(
        gateway.components[0], pos=np.asarray(gateway.components[0].pos) + 0.1
    )
    changed = [
        viewpoint_cache.library_key(gateway, 7, STANDOFFS, LIDAR),
        viewpoint_cache.library_key(gateway, 6, (2.0, 3.5), LIDAR),
        viewpoint_cache.library_key(gateway, 6, STANDOFFS, LidarConfig(rows=17, cols=16)),
        viewpoint_cache.library_key(
            dataclasses.replace(gateway, components=(moved, *gateway.components[1:])),
            6, STANDOFFS, LIDAR,
        ),
    ]  # fmt: skip
    assert key not in changed and len(set(changed)) == len(changed)
    noisy = LidarConfig(rows=16, cols=16, range_noise=0.01, dropout=0.2)
    assert viewpoint_cache.library_key(gateway, 6, STANDOFFS, noisy) == key  # scans are ideal


def test_a_random_layout_gets_a_full_library():
    layout = random_layout(np.random.default_rng(2_000_000))
    library = build_library(layout, 24, STANDOFFS, LIDAR)
    assert len(library) == 24 and all(v.duplicate_of < 0 for v in library.viewpoints)
    assert len({v.component_id for v in library.viewpoints}) == len(layout.components)


def test_a_base_whose_arm_collides_at_home_fails_at_once_naming_it(gateway):
    # past layout validation (which refuses such a base): the library checks on its own
    module = gateway.components[0]
    base = dataclasses.replace(gateway.arm_bases[0], pos=np.asarray(module.pos, dtype=float))
    layout = dataclasses.replace(gateway, arm_bases=(base,))
    with pytest.raises(ValueError, match=f"base {base.name!r}.*{module.name!r}.*home pose"):
        build_library(layout, 6, STANDOFFS, LIDAR)  # before any IK: no minutes-long search


def test_a_random_station_is_a_new_layout_at_every_reset_and_replays(cache):
    from inspect_env import InspectStationEnv

    env = InspectStationEnv(station="random", detector="oracle", n_viewpoints=8, lidar=LIDAR)
    _, first = env.reset(seed=0)
    layout, qpos = env.layout, env.library.qpos
    env.reset()
    assert env.layout.to_dict() != layout.to_dict() and env.library is not None
    env.reset(options={"episode_seed": first["episode_seed"]})
    assert env.layout.to_dict() == layout.to_dict()
    assert np.array_equal(env.library.qpos, qpos)


def test_a_memory_cache_writes_nothing_to_disk_and_keeps_the_same_library(cache):
    from inspect_env import InspectStationEnv

    env = InspectStationEnv(
        station="random", detector="oracle", n_viewpoints=8, lidar=LIDAR, viewpoint_cache="memory"
    )
    env.reset(seed=0)
    assert env.visibility.any()  # every viewpoint's ideal scan
    env.step(0)
    assert env.library.file is None
    assert not any(viewpoint_cache.cache_dir().rglob("*"))
    viewpoint_cache.clear_memory()
    on_disk = InspectStationEnv(station="random", detector="oracle", n_viewpoints=8, lidar=LIDAR)
    on_disk.reset(seed=0)
    assert np.array_equal(env.library.qpos, on_disk.library.qpos)
    assert any(viewpoint_cache.cache_dir().rglob("*.npz"))


def test_a_layout_whose_first_targets_are_all_out_of_reach_still_gets_its_library(cache):
    # a procedural station (drawn in training) where a component's first targets had no
    # reachable candidate: the search used to stop with "made no progress"
    from inspect_env.env.viewpoint_library import build_library
    from inspect_env.procedural import random_layout

    seed = 1806023869286229167
    layout = random_layout(np.random.default_rng(seed), name=f"random-{seed}")
    library = build_library(layout, 96, (2.0, 3.5, 5.0), LidarConfig())
    assert len(library) == 96
