"""InspectStation-v1 parts: reused-hit scans, coverage, detectors, sensor pose error, replays,
rendering."""

import numpy as np
import pytest

from inspect_env import DamageConfig, InspectStationEnv, LidarConfig, build_station
from inspect_env.env.coverage import Coverage
from inspect_env.env.detectors import NominalDetector, split_segments
from inspect_env.env.replay import RecordEpisode, load_episode, render_episode, resimulate
from inspect_env.env.scanning import Scanner, recast_rays
from inspect_env.env.viewpoint_library import get_library

FAST = {"detector": "oracle", "n_viewpoints": 24, "lidar": LidarConfig(rows=32, cols=32)}


@pytest.fixture(scope="module")
def easy_station(gateway):
    """gateway-mock with four easy sites and the FAST library."""
    station = build_station(gateway, DamageConfig(n_sites=4, tier="easy"), seed=5)
    library = get_library(gateway, 24, (2.0, 3.5, 5.0), FAST["lidar"])
    yield station, library
    station.set_arm(station.kinematics.home)


def test_scans_reusing_nominal_hits_equal_full_scans(easy_station):
    station, library = easy_station
    scanner = Scanner(scanner_lidar := _lidar(), Coverage(station.surface))
    recast_total, compared = 0, 0
    for k in range(len(library)):
        station.set_arm(library.qpos[k])
        fast, seen_fast = scanner.scan(
            station, np.random.default_rng(k), library.nominal_hits(k), library.nominal_samples(k)
        )
        full, seen_full = scanner.scan(station, np.random.default_rng(k))
        origin, rotation = station.sensor_pose()
        recast_total += len(recast_rays(scanner_lidar, station, library.nominal_hits(k),
                                        origin, rotation))  # fmt: skip
        assert np.array_equal(fast.ray_index, full.ray_index)
        assert np.array_equal(fast.site_id, full.site_id)
        assert np.array_equal(fast.component_id, full.component_id)
        np.testing.assert_allclose(fast.points_world, full.points_world, atol=1e-5)
        assert set(seen_fast.tolist()) == set(seen_full.tolist())
        compared += int((full.site_id >= 0).sum())
    assert recast_total > 0 and compared > 0  # damage was in view and recast


def _lidar():
    from inspect_env import Lidar

    return Lidar(FAST["lidar"])


def test_library_visibility_matches_an_ideal_scan(gateway, easy_station):
    _, library = easy_station
    clean = build_station(gateway)
    scanner = Scanner(_lidar(), Coverage(clean.surface))
    for k in (0, 7, 19):
        clean.set_arm(library.qpos[k])
        _, seen = scanner.scan(clean, None)
        assert set(np.flatnonzero(library.visibility[k])) == set(seen.tolist())
        assert library.visibility[k].sum() > 20


def test_nominal_detector_flags_damage_and_sensor_pose_error_breaks_it(easy_station):
    station, library = easy_station
    from inspect_env import Lidar

    def verdicts(lidar_config):
        lidar = Lidar(lidar_config)
        detector = NominalDetector(lidar_config.range_noise, sigmas=4.0)
        rng = np.random.default_rng(0)
        hits, alarms = 0, 0
        for k in range(len(library)):
            station.set_arm(library.qpos[k])
            scan = lidar.scan(station, rng)
            segments = [s for s in split_segments(scan) if len(s) >= 16]
            for segment, score in zip(
                segments, detector.score_segments(station, scan, segments), strict=True
            ):
                damaged = (scan.site_id[segment.index] >= 0).any()
                hits += score.is_damaged and damaged
                alarms += score.is_damaged and not damaged
        return hits, alarms

    exact = verdicts(LidarConfig(rows=32, cols=32))
    wobbly = verdicts(LidarConfig(rows=32, cols=32, pose_error_position=0.01))
    assert exact[0] > 0 and exact[1] == 0
    assert wobbly[1] > exact[1]


def test_pose_error_moves_the_rays_not_the_reported_pose(easy_station):
    from inspect_env import Lidar

    station, library = easy_station
    station.set_arm(library.qpos[3])
    config = LidarConfig(rows=16, cols=16, pose_error_position=0.05, pose_error_angle=0.01)
    scan = Lidar(config).scan(station, np.random.default_rng(1))
    position, rotation = station.sensor_pose()
    assert np.array_equal(scan.sensor_position, position)
    assert np.linalg.norm(scan.true_sensor_position - position) > 1e-3
    rebuilt = scan.points_sensor @ scan.true_sensor_rotation.T + scan.true_sensor_position
    np.testing.assert_allclose(rebuilt, scan.points_world, atol=1e-4)
    with pytest.raises(ValueError, match="pose_error_angle"):
        LidarConfig(pose_error_angle=-1.0)


def test_recorded_episode_replays_to_the_same_final_state(tmp_path):
    env = RecordEpisode(InspectStationEnv(damage_sites=2, scan_budget=5, **FAST), tmp_path)
    env.reset(seed=11)
    for k in (3, 9, 3, 17, 20):
        obs, _, terminated, truncated, info = env.step(k)
    assert terminated or truncated
    episode = load_episode(env.paths[-1])
    assert len(episode) == 5 and episode.final_info["status"] == info["status"]
    replay_obs, replay_info, replay_env = resimulate(episode)
    assert all(np.array_equal(obs[key], replay_obs[key]) for key in obs)
    assert replay_info["coverage"] == info["coverage"]
    assert replay_info["found_sites"] == info["found_sites"]
    np.testing.assert_array_equal(replay_env.station.arm_q, episode.final_qpos)
    np.testing.assert_array_equal(replay_env.last_scan.points_world, episode.points_world[-1])

    out = render_episode(episode, tmp_path / "replay.gif", fps=4, speedup=500.0,
                         width=64, height=48, show_progress=False)  # fmt: skip
    import imageio.v3 as iio

    frames = iio.imread(out, index=None)
    assert frames.shape[0] >= 5 * 4 and frames.shape[1:3] == (48, 64)
    assert not np.array_equal(frames[0], frames[-1])  # the arm moved, points appeared


def test_rgb_frames_show_the_scan_and_work_with_record_video(tmp_path):
    import gymnasium as gym

    pytest.importorskip("moviepy")
    env = gym.make("InspectStation-v1", render_mode="rgb_array", render_width=96,
                   render_height=72, scan_budget=3, **FAST)  # fmt: skip
    env = gym.wrappers.RecordVideo(env, str(tmp_path / "video"), episode_trigger=lambda e: True)
    env.reset(seed=0)
    before = env.render()
    for k in (4, 5, 6):
        env.step(k)
    after = env.render()
    env.close()
    assert before.shape == (72, 96, 3) and not np.array_equal(before, after)
    assert list((tmp_path / "video").glob("*.mp4"))


def test_env_exposes_its_detector_and_threshold():
    import detector

    oracle = InspectStationEnv(**FAST)
    assert oracle.detector.name == "oracle" and oracle.detector.threshold is None
    nominal = InspectStationEnv(**{**FAST, "detector": "nominal"})
    assert nominal.detector.threshold == pytest.approx(4.0 * 0.0015 + 0.0005)
    shipped = detector.load()  # flags at the threshold stored for its four gated resamples
    learned = InspectStationEnv(**{**FAST, "detector": shipped})
    assert learned.detector.threshold == pytest.approx(shipped.metadata["map_segment_threshold"])
    one = InspectStationEnv(**{**FAST, "detector": shipped, "detector_resamples": 1})
    assert one.detector.threshold == pytest.approx(shipped.threshold)  # calibrated for one


def test_damaged_episode_files_are_refused_naming_the_file(tmp_path):
    from inspect_env.env.replay import Episode

    steps = {"waypoints": [np.zeros((2, 7))], "points_world": [np.zeros((4, 3))]}
    episode = Episode(
        {},
        0,
        {},
        0,
        actions=[1],
        evidence=[np.zeros(4)],
        rewards=[0.0],
        found=[[]],
        final_qpos=np.zeros(7),
        **steps,
    )
    data = episode.save(tmp_path / "good.npz").read_bytes()
    assert len(load_episode(tmp_path / "good.npz")) == 1
    middle = len(data) // 3
    damaged = {
        "truncated": data[: len(data) // 2],
        "empty": b"",
        "random": np.random.default_rng(0).bytes(4096),
        "overwritten": data[:middle] + bytes(200) + data[middle + 200 :],
    }
    for name, content in damaged.items():
        (tmp_path / f"{name}.npz").write_bytes(content)
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    for name in [*damaged, "other"]:
        with pytest.raises(ValueError, match=rf"episode file .*{name}\.npz.* corrupt"):
            load_episode(tmp_path / f"{name}.npz")


def test_bench_env_times_the_detector_inside_the_steps():
    from inspect_env.env.bench import _timed_steps

    env = InspectStationEnv(detector="oracle", scan_budget=3)
    try:
        rate, scoring = _timed_steps(env, steps=4)
        assert rate > 0 and 0 < scoring < 1e3 / rate  # a share of each step
        assert "score_segments" not in vars(env.detector)  # the class's method again
    finally:
        env.close()


def test_bench_env_runs_every_row_and_skips_the_learned_ones_not_asked_for():
    from inspect_env.env.bench import run

    with pytest.raises(
        ValueError, match="learned detector.s. resnet unknown; allowed: pointnet, raster"
    ):
        next(run(learned=("resnet",)))
    lines = list(run(steps=4, resets=1, random_resets=0, learned=("raster",)))
    text = "\n".join(lines)
    for row in ("oracle detector, viewpoint mode", "nominal detector", "joint mode",
                "raster scorer, viewpoint mode, detector_threads=2",
                "raster scorer, new stations, viewpoint mode", "per scan (raster)",
                "reset,", "build_station", "rgb_array", "Pusher-v5"):  # fmt: skip
        assert row in text, row
    assert "shipped detector" not in text
