"""Ray, the one backend for parallel work: how a job gets its workers, and an ordered map.

A job runs serially unless asked: ``--workers N`` starts a local Ray instance for the job
(``N`` CPUs, loopback only, shut down when the job ends); ``--address HOST:PORT`` (or the
``RAY_ADDRESS`` variable) joins a running cluster (``ray start --head`` on one node), with
``--workers`` then capping the tasks in flight. Bad input fails before any work starts:
``--workers`` below 1, a malformed or unreachable address, Ray missing or too old.

:func:`ordered_map` runs ``work(state, item)`` over items on Ray actors (one ``state`` per
worker, built once and reused, e.g. an env) and yields the results in item order, so a
driver that writes them as they come writes the same bytes as a serial run. A worker process
that dies is restarted and its task retried (:data:`RETRIES` times).

This module sits in the lowest layer that needs Ray (``detector`` sweeps with Ray Tune), so
that ``inspect_env`` and ``agents`` share it; it imports nothing else of ours.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
from collections.abc import Callable, Generator, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

S = TypeVar("S")
T = TypeVar("T")
R = TypeVar("R")

MIN_RAY = (2, 40)
"""Oldest Ray release this module is tested against."""
RETRIES = 3
"""Restarts of a dead worker process, and retries of the task it was running."""
CONNECT_TIMEOUT_S = 3.0
"""How long the reachability check of ``--address`` waits for the head node."""
_CLUSTER_VAR = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
INSTALL_HINT = "install it with `pip install 'ray[tune]'` (or `pip install -e .` in the repo)"


class ParallelSetupError(ValueError):
    """Ray cannot be used as asked (bad flag, unreachable cluster, Ray missing)."""


@dataclass(frozen=True)
class RayConfig:
    """Where a job's parallel work runs (validated; both None: serially, in this process).

    Attributes
    ----------
    workers
        Local instance with this many CPUs (``address`` None), or the most tasks in flight
        on a joined cluster (None: one per cluster CPU).
    address
        ``HOST:PORT`` of a running cluster's head node (``ray start --head --port PORT``).
    """

    workers: int | None = None
    address: str | None = None

    def __post_init__(self) -> None:
        w = self.workers
        if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w < 1):
            raise ParallelSetupError(
                f"RayConfig.workers (--workers) must be an integer >= 1, or None for a "
                f"serial run; got {w!r}"
            )
        if self.address is not None:
            _split_address(self.address)

    @property
    def enabled(self) -> bool:
        """True when the job runs on Ray."""
        return self.workers is not None or self.address is not None

    @classmethod
    def from_flags(
        cls, workers: int | None = None, address: str | None = None, environ=os.environ
    ) -> RayConfig:
        """The config of ``--workers``/``--address``; ``RAY_ADDRESS`` fills a missing address
        (unless ``--workers`` alone asks for a local instance)."""
        if address is None and workers is None:
            address = environ.get("RAY_ADDRESS") or None
        return cls(workers=workers, address=address)


def add_ray_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--workers`` and ``--address`` to a subcommand (read back by :func:`from_args`)."""
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="run on a local Ray instance with N workers (default: serial)",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="join a Ray cluster at HOST:PORT (`ray start --head`; default: $RAY_ADDRESS)",
    )


def from_args(args: argparse.Namespace) -> RayConfig:
    """The :class:`RayConfig` of parsed :func:`add_ray_arguments` flags."""
    return RayConfig.from_flags(args.workers, args.address)


def _split_address(address: str) -> tuple[str, int]:
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ParallelSetupError(
            f"RayConfig.address (--address / RAY_ADDRESS) must be HOST:PORT of a Ray head node "
            f"(e.g. 127.0.0.1:6379), got {address!r}"
        )
    return host, int(port)


def import_ray() -> Any:
    """The ``ray`` module, or :class:`ParallelSetupError` saying how to install it.

    Imported here first, Ray sends no usage statistics.
    """
    if "ray" not in sys.modules:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError as err:
        raise ParallelSetupError(
            f"--workers/--address need Ray, which is not installed ({err}); {INSTALL_HINT}"
        ) from None
    version = tuple(int(p) for p in ray.__version__.split(".")[:2] if p.isdigit())
    if version < MIN_RAY:
        raise ParallelSetupError(
            f"Ray {ray.__version__} is too old (need >= {'.'.join(map(str, MIN_RAY))}); "
            f"{INSTALL_HINT}"
        )
    return ray


def check_reachable(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Raise :class:`ParallelSetupError` unless something listens at ``HOST:PORT``."""
    host, port = _split_address(address)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as err:
        raise ParallelSetupError(
            f"no Ray head node answers at {address} ({err}); start one there with "
            f"`ray start --head --port {port}`, or fix --address / RAY_ADDRESS"
        ) from None


def preflight(config: RayConfig) -> None:
    """Fail now, before any work, if ``config`` cannot run: Ray missing or too old, or no head
    node at ``address``. Serial configs pass without importing Ray."""
    if config.enabled:
        import_ray()
        if config.address is not None:
            check_reachable(config.address)


@contextmanager
def ray_session(config: RayConfig) -> Iterator[int]:
    """Connect Ray for a job; yields how many workers to use (0: serial, Ray untouched).

    Starts a local instance for ``workers`` (loopback only, usage statistics off) or joins
    ``address``; shuts down only what it started or joined. Inside an already connected
    driver (a test, a Tune trial) it uses that connection as it is.
    """
    if not config.enabled:
        yield 0
        return
    preflight(config)
    import ray

    if ray.is_initialized():
        yield config.workers or _cluster_cpus(ray)
    elif config.address is None:
        assert config.workers is not None  # enabled without an address
        with local_ray(config.workers):
            yield config.workers
    else:
        ray.init(address=config.address, log_to_driver=False, configure_logging=False)
        try:
            yield config.workers or _cluster_cpus(ray)
        finally:
            ray.shutdown()


@contextmanager
def local_ray(num_cpus: int) -> Iterator[Any]:
    """A Ray instance of ``num_cpus`` CPUs for this job alone; yields the ``ray`` module.

    It binds loopback addresses only (Ray's single-machine mode, as on macOS and Windows) and
    is shut down on leaving.
    """
    ray = import_ray()
    constants = ray._private.ray_constants  # the switch is read when Ray picks its address
    saved = constants.ENABLE_RAY_CLUSTER, os.environ.get(_CLUSTER_VAR)
    constants.ENABLE_RAY_CLUSTER, os.environ[_CLUSTER_VAR] = False, "0"  # and its processes
    try:
        ray.init(
            address="local",  # a new instance, whatever RAY_ADDRESS says
            num_cpus=num_cpus,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
        )
        yield ray
    finally:
        ray.shutdown()
        constants.ENABLE_RAY_CLUSTER = saved[0]
        if saved[1] is None:
            os.environ.pop(_CLUSTER_VAR, None)
        else:
            os.environ[_CLUSTER_VAR] = saved[1]


def _cluster_cpus(ray: Any) -> int:
    return max(int(ray.cluster_resources().get("CPU", 1)), 1)


class _Worker:
    """A Ray actor's body: builds ``state`` on its first item, then runs ``work`` on items.

    Every call carries the object-store reference of ``(make_state, work)``, wrapped in a list
    so that Ray hands over the reference, not the value: a large state (a detector) is stored
    once for every actor and fetched once per actor (and again by a restarted one, whose
    retried call carries it too). Not passing it to the constructor keeps Ray from warning
    that a restarted actor could lose constructor arguments held in the object store.
    """

    def __init__(self) -> None:
        self._work: Callable[[Any, Any], Any] | None = None
        self._state: Any = None

    def run(self, item: Any, job: list[Any]) -> Any:
        if self._work is None:
            import ray

            make_state, work = ray.get(job[0])
            self._state = make_state() if make_state is not None else None
            self._work = work
        return self._work(self._state, item)


def ordered_map(
    work: Callable[[S, T], R],
    items: Iterable[T],
    config: RayConfig,
    make_state: Callable[[], S] | None = None,
) -> Generator[R, None, None]:
    """``work(state, item)`` for every item, yielded in item order (a generator: ``close()``
    it, e.g. with :func:`contextlib.closing`, to stop the workers early).

    Serial (``config`` not enabled): one ``state = make_state()`` (None without it) in this
    process, closed (its ``close()``, if any) at the end. On Ray: one actor per worker, each
    with its own state, each kept busy (the next item goes to whichever finishes first) while
    the results are handed back in order; at most ``4 * workers`` results wait for an earlier
    one. ``work`` and ``make_state`` must be picklable (module-level functions,
    :func:`functools.partial` of them). An exception in ``work`` is raised here (as its own
    type) in its item's turn, after the results before it; a dead worker is restarted and its
    task retried. :func:`preflight` runs at the call, Ray starts at the first result.
    """
    preflight(config)
    return _ordered(work, items, config, make_state)


def _ordered(work, items, config: RayConfig, make_state) -> Generator[Any, None, None]:
    with ray_session(config) as workers:
        if workers == 0:
            state = make_state() if make_state is not None else None
            try:
                for item in items:
                    yield work(state, item)
            finally:
                getattr(state, "close", lambda: None)()
            return
        yield from _ray_map(work, list(items), workers, make_state)


@dataclass(frozen=True)
class _Failed:
    error: Exception


def _ray_map(work, items: list, workers: int, make_state) -> Iterator[Any]:
    import ray

    actor_cls = ray.remote(num_cpus=1, max_restarts=RETRIES, max_task_retries=RETRIES)(_Worker)
    # Any: Ray's ActorHandle types do not give the actor's methods their ``.remote``
    job = ray.put((make_state, work))  # kept referenced here while the actors may restart
    actors: list[Any] = [actor_cls.remote() for _ in range(min(workers, len(items)))]
    window = 4 * len(actors)
    pending: dict[Any, tuple[Any, int]] = {}  # future -> (actor, item index)
    done: dict[int, Any] = {}
    idle, next_item, next_out = list(actors), 0, 0
    try:
        while next_out < len(items):
            while idle and next_item < len(items) and next_item < next_out + window:
                actor = idle.pop()
                pending[actor.run.remote(items[next_item], [job])] = (actor, next_item)
                next_item += 1
            ready, _ = ray.wait(list(pending), num_returns=1)
            actor, index = pending.pop(ready[0])
            try:
                done[index] = ray.get(ready[0])
            except Exception as error:  # raised in its turn, as a serial run would
                done[index] = _Failed(error)
            idle.append(actor)
            while next_out in done:
                result = done.pop(next_out)
                if isinstance(result, _Failed):
                    raise result.error
                yield result
                next_out += 1
    finally:
        for actor in actors:
            ray.kill(actor)


@dataclass(frozen=True)
class SweepResult:
    """The best trial of a sweep: its config, its metrics and its run folder."""

    config: dict[str, Any]
    metrics: dict[str, Any]
    folder: Path
    trials: int


def run_sweep(
    trainable: Callable[..., None],
    param_space: dict[str, Any],
    root: str | os.PathLike[str],
    *,
    constants: dict[str, Any],
    metric: str,
    mode: str,
    parallel: RayConfig,
    num_samples: int = 1,
    scheduler: Any = None,
) -> SweepResult:
    """Run (or resume) a Ray Tune sweep under ``root/tune``; returns the best trial.

    ``trainable(params, **constants)`` is one normal training run whose output folder is its
    Tune trial folder (:func:`trial_folder`); it reports with ``ray.tune.report`` (Tune also
    writes each trial's reports as TensorBoard logs there). Trials use one CPU each:
    ``parallel`` sets how many run at once (serial: one at a time on a one-CPU local
    instance). Rerunning the same call after an interrupt restores the sweep: finished trials
    are kept, unfinished and errored ones rerun, and a rerun training resumes from its own
    checkpoints.
    """
    if mode not in ("min", "max"):
        raise ValueError(f"run_sweep mode must be 'min' or 'max', got {mode!r}")
    preflight(parallel)
    root = Path(root).resolve()
    root.mkdir(parents=True, exist_ok=True)
    with ray_session(parallel if parallel.enabled else RayConfig(workers=1)) as workers:
        from ray import tune

        wrapped = tune.with_resources(tune.with_parameters(trainable, **constants), {"cpu": 1})
        path = root / "tune"
        if tune.Tuner.can_restore(path):
            tuner = tune.Tuner.restore(
                str(path), trainable=wrapped, resume_errored=True, param_space=param_space
            )
        else:
            tuner = tune.Tuner(
                wrapped,
                param_space=param_space,
                tune_config=tune.TuneConfig(
                    metric=metric,
                    mode=mode,
                    scheduler=scheduler,
                    num_samples=num_samples,
                    max_concurrent_trials=workers,
                ),
                run_config=tune.RunConfig(name="tune", storage_path=str(root), verbose=0),
            )
        grid = tuner.fit()
        errors = [str(e) for e in grid.errors]
        if errors and len(errors) == len(grid):
            raise RuntimeError(f"every trial of the sweep in {path} failed: {errors[0]}")
        best = grid.get_best_result(metric=metric, mode=mode, scope="all")
        assert best.config is not None and best.metrics is not None  # a trial that reported
        return SweepResult(
            config=dict(best.config),
            metrics={k: v for k, v in best.metrics.items() if _plain(v)},
            folder=Path(best.path),
            trials=len(grid),
        )


def trial_folder() -> Path:
    """The running Tune trial's own folder (its normal training run writes there)."""
    from ray import tune

    return Path(tune.get_context().get_trial_dir())


def _plain(value: Any) -> bool:
    return isinstance(value, int | float | str | bool)
