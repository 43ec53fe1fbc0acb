"""Ray as the backend for parallel work: same bytes as serial, retries, resume, bad input.

One real local Ray instance (2 CPUs, loopback only) serves the module; it is stopped at the end.
"""

import os
import signal
import socket
import threading
import time
from pathlib import Path

import pytest

import detector.parallel as parallel
import inspect_env.captures as captures
from detector.dataset import Dataset
from detector.parallel import (
    ParallelSetupError,
    RayConfig,
    ordered_map,
    preflight,
)
from inspect_env.captures import CaptureConfig, capture

TINY = CaptureConfig(stations=4, scans_per_station=2, seed=5, min_points=64)
WORKERS = RayConfig(workers=2)
ENV = {"detector": "nominal", "scan_budget": 3}


@pytest.fixture(scope="module")
def local_ray():
    with parallel.local_ray(2) as ray:
        assert "node:127.0.0.1" in ray.cluster_resources()  # loopback only
        yield ray


@pytest.fixture(scope="module")
def serial_capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("serial") / "cap"
    capture(root, TINY, False, chunk_size=7)
    return root


def _same_files(a: Path, b: Path) -> None:
    """Every file of dataset ``a`` is byte-identical in ``b``, but meta's creation time."""
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    for name in names:
        left, right = (a / name).read_bytes(), (b / name).read_bytes()
        if name == "meta.json":
            left, right = (_drop_created(x) for x in (left, right))
        assert left == right, name


def _drop_created(meta: bytes) -> bytes:
    return b"\n".join(line for line in meta.splitlines() if b'"created"' not in line)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bad_flags_fail_before_any_work(tmp_path, monkeypatch):
    for workers in (0, -2, True, 1.5):
        with pytest.raises(ParallelSetupError, match="workers"):
            RayConfig(workers=workers)
    for address in ("nohost", ":6379", "host:port", "host:70000"):
        with pytest.raises(ParallelSetupError, match="HOST:PORT"):
            RayConfig(address=address)
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.1:6379")
    assert RayConfig.from_flags().address == "10.0.0.1:6379"
    assert RayConfig.from_flags(workers=2).address is None  # --workers alone: a local instance
    monkeypatch.delenv("RAY_ADDRESS")
    assert not RayConfig.from_flags().enabled
    start = time.perf_counter()
    unreachable = RayConfig(address=f"127.0.0.1:{_free_port()}")
    with pytest.raises(ParallelSetupError, match="ray start --head"):
        capture(tmp_path / "never", TINY, False, parallel=unreachable)
    assert time.perf_counter() - start < 10 and not (tmp_path / "never").exists()


def test_missing_ray_is_a_clear_error(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ParallelSetupError, match="pip install"):
        preflight(WORKERS)
    preflight(RayConfig())  # serial never imports Ray


def test_capture_flushes_every_station(tmp_path, monkeypatch):
    """An interrupt loses at most the station in progress, even before a chunk fills."""
    real, done = captures.capture_station, []

    def interrupted(config, j):
        if j == 2:
            raise KeyboardInterrupt
        records = list(real(config, j))
        done.append(len(records))
        yield from records

    monkeypatch.setattr(captures, "capture_station", interrupted)
    with pytest.raises(KeyboardInterrupt):
        capture(tmp_path / "part", TINY, False, chunk_size=256)
    assert len(Dataset(tmp_path / "part")) == sum(done) > 0


def _descendants_running(title: bytes) -> list[int]:
    """Processes below this one whose command line (Ray's process title) starts with title."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
            pid = int(entry.name)
            ppid = pid
            while ppid > 1 and ppid != os.getpid():
                ppid = int(
                    (Path("/proc") / str(ppid) / "stat").read_text().rsplit(")")[1].split()[1]
                )
        except (OSError, ValueError, IndexError):
            continue
        if ppid == os.getpid() and cmdline.startswith(title):
            found.append(pid)
    return found


def test_parallel_capture_survives_a_killed_worker_and_a_killed_driver(
    local_ray, serial_capture, tmp_path, monkeypatch
):
    """Byte-identical to serial although a busy worker is SIGKILLed (its task is retried) and
    the driver dies after writing a station's chunk, before its progress entry (it resumes)."""
    killed: list[int] = []

    def kill_one_busy_worker():
        deadline = time.monotonic() + 60
        while not killed and time.monotonic() < deadline:
            busy = _descendants_running(b"ray::_Worker.run")
            if busy:
                os.kill(busy[0], signal.SIGKILL)
                killed.append(busy[0])
            time.sleep(0.05)

    real, calls = captures.write_progress, []

    def driver_dies(root, counts):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real(root, counts)

    monkeypatch.setattr(captures, "write_progress", driver_dies)
    killer = threading.Thread(target=kill_one_busy_worker, daemon=True)
    killer.start()
    with pytest.raises(KeyboardInterrupt):
        capture(tmp_path / "par", TINY, False, chunk_size=7, parallel=WORKERS)
    killer.join()
    assert killed, "no busy worker was seen"
    monkeypatch.setattr(captures, "write_progress", real)
    capture(tmp_path / "par", TINY, False, chunk_size=7, parallel=WORKERS)
    _same_files(serial_capture, tmp_path / "par")


def test_parallel_comparison_is_identical(local_ray, tmp_path):
    from agents.evaluate import evaluate, write_results

    outs = []
    for config in (RayConfig(), WORKERS):
        results = evaluate(
            ["random", "greedy"],
            episodes=2,
            stations="gateway-mock",
            seed=1,
            env_kwargs=ENV,
            show_progress=False,
            parallel=config,
        )
        outs.append(tmp_path / str(config.workers))
        write_results(results, outs[-1], {"description": "test"})
    for name in ("comparison.md", "comparison.json", "curves.png"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name


def test_parallel_classifier_features_are_the_serial_ones(local_ray, tmp_path, monkeypatch):
    import numpy as np
    import torch

    import detector.train_classifier as train_classifier
    from detector.dataset import CloudRecord, write_dataset
    from detector.model import PointNetConfig
    from detector.scoring import Detector, DetectorNet, ModelConfig, ScoringConfig
    from detector.shape_head import ShapeHeadConfig

    rng = np.random.default_rng(0)
    datasets = []
    for name, n in (("a", 150), ("b", 40)):
        clouds = [rng.normal(0, 0.3, (rng.integers(40, 700), 3)) + (0, 0, 3) for _ in range(n)]
        records = [
            CloudRecord(
                points=cloud.astype(np.float32),
                damage_mask=np.zeros(len(cloud), bool),
                label=i % 4,
                damaged=False,
                sensor_pose=np.eye(4),
            )
            for i, cloud in enumerate(clouds)
        ]
        write_dataset(tmp_path / name, records, generator={"name": "t"}, seed=0, sources=["t"])
        datasets.append(Dataset(tmp_path / name))
    torch.manual_seed(0)
    model = ModelConfig(
        classifier=PointNetConfig(n_points=128, base_width=8), scoring=ScoringConfig(n_points=128)
    )
    tiny = Detector(DetectorNet(model), threshold=0.5)
    # several tasks a dataset, of whole batches
    monkeypatch.setattr(train_classifier, "FEATURE_TASK_RECORDS", train_classifier.FEATURE_BATCH)
    serial = train_classifier.all_features(tiny, datasets, ShapeHeadConfig())
    spread = train_classifier.all_features(tiny, datasets, ShapeHeadConfig(), WORKERS)
    assert len(serial.labels) == 190
    for name in ("descriptors", "global_feature", "labels"):
        assert np.array_equal(getattr(serial, name), getattr(spread, name)), name


def _boom(_state, item):
    if item == 3:
        raise ValueError("item 3 is bad")
    return item * item


def test_ordered_map_keeps_order_and_raises_worker_errors(local_ray):
    import sys

    local_ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers lack tests/
    seen = []
    with pytest.raises(ValueError, match="item 3 is bad"):
        for value in ordered_map(_boom, range(6), WORKERS):
            seen.append(value)
    assert seen == [0, 1, 4]  # in order, up to the failing item


def test_held_out_episodes_are_batched_by_layout():
    from agents.evaluate import _by_layout

    jobs = [(0, 10, 0), (0, 11, 1), (0, 12, 0), (1, 10, 0), (1, 11, 1), (1, 12, 0)]
    assert _by_layout(jobs) == [[0, 2, 3, 5], [1, 4]]  # a worker builds only its layouts
    assert _by_layout([(0, 1, None), (1, 1, None)]) == [[0], [1]]


def test_cli_refuses_bad_flags_before_any_work(tmp_path, capsys):
    from agents.__main__ import main as agents_main
    from inspect_env.__main__ import main as inspect_main

    assert inspect_main(["capture", "--workers", "0", "--out", str(tmp_path / "cap")]) == 2
    assert "--workers" in capsys.readouterr().err and not (tmp_path / "cap").exists()
    address = f"127.0.0.1:{_free_port()}"
    argv = ["evaluate", "--policies", "random", "--address", address]
    assert agents_main([*argv, "--out", str(tmp_path / "cmp")]) == 2
    assert "ray start --head" in capsys.readouterr().err and not (tmp_path / "cmp").exists()
