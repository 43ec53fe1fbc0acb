"""Reinforcement learning with stable-baselines3: PPO and DQN on ``InspectStation-v1``.

With ``station="random"`` training draws its stations from a pool of procedural layouts with
seeds ``0 .. pool_size - 1`` (:class:`agents.pool.StationPool`), or with ``pool_size=0`` a new
layout at every reset (the env's own ``"random"`` station); the periodic evaluation uses
the pool layouts ``VALIDATION_SEED ..`` and the comparison's held-out stations come from the
env's own ``"random"`` stations reset with seeds from :data:`agents.pool.HELD_OUT_SEED` on, so
training never sees either.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from tqdm import tqdm

from agents.features import ViewpointFeatures
from agents.pool import VALIDATION_SEED, StationPool, pool_layouts
from agents.rl_config import TrainConfig
from agents.training_curves import plot_curves
from detector.atomic import atomic_write


def make_env(
    station: str,
    detector: str,
    arch: str = "viewpoint",
    pool: list[Path] | None = None,
    prior: bool = False,
    prior_planner: dict[str, Any] | None = None,
    **env_kwargs: Any,
) -> gym.Env:
    """One training env: ``InspectStation-v1`` (or a pool of stations) + features (with the
    planner's prior column if ``prior``, from the ``InfoGainPolicy`` settings
    ``prior_planner``) + statistics."""
    import inspect_env  # noqa: F401  (registers the env)

    if pool:
        env: gym.Env = StationPool(pool, detector=detector, **env_kwargs)
    else:
        env = gym.make("InspectStation-v1", station=station, detector=detector, **env_kwargs)
    if arch == "viewpoint":
        env = ViewpointFeatures(env, prior=prior, prior_planner=prior_planner)
    return Monitor(env)


def train(
    config: TrainConfig, progress: bool = True, after_eval: BaseCallback | None = None
) -> Path:
    """Train (or resume) a policy; returns the path of the final model ``final.zip``.

    Writes under ``config.out``: ``train.json`` (the config), ``tb/`` (TensorBoard logs),
    ``checkpoints/`` (every ``checkpoint_freq`` steps, with the replay buffer for DQN),
    ``eval/`` (periodic evaluation on validation stations, ``best_model.zip``), ``final.zip``
    and ``curves.png`` (:mod:`agents.training_curves`). With ``resume``, training continues
    from the newest checkpoint and stops at ``timesteps`` in total. ``after_eval`` runs after
    each periodic evaluation (its ``parent.last_mean_reward`` is the evaluation's mean return;
    a sweep reports it to Tune).
    """
    import torch
    from stable_baselines3 import DQN, PPO
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    torch.set_num_threads(config.threads)
    config = config.with_resolved_prior()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "train.json").write_text(json.dumps(asdict(config), indent=2))
    n = config.n_envs
    pool = val_pool = None
    if config.station == "random":
        if config.pool_size:
            pool = pool_layouts(config.pool_size, Path(config.layouts_dir))
        val_pool = pool_layouts(4, Path(config.layouts_dir), first_seed=VALIDATION_SEED)
    vec_cls = SubprocVecEnv if n > 1 else DummyVecEnv
    venv = vec_cls([_env_fn(config, pool) for _ in range(n)])
    venv.seed(config.seed)
    eval_env = DummyVecEnv([_env_fn(config, val_pool)])
    eval_env.seed(VALIDATION_SEED)
    algo_cls = PPO if config.algo == "ppo" else DQN
    for orphan in (out / "checkpoints").glob(".*.tmp"):  # left by a kill mid-write
        orphan.unlink()
    checkpoint = latest_checkpoint(out / "checkpoints") if config.resume else None
    if checkpoint is not None:
        model = algo_cls.load(checkpoint, env=venv, tensorboard_log=str(out / "tb"))
        buffer = checkpoint.with_name(checkpoint.name.replace("model_", "model_replay_buffer_"))
        buffer = buffer.with_suffix(".pkl")
        if isinstance(model, DQN) and buffer.exists():  # config.algo == "dqn"
            model.load_replay_buffer(buffer)
    else:
        model = _new_model(config, algo_cls, venv, out)
        if config.bc_planner:
            _warm_start(config, model, pool, out, progress)
    remaining = config.timesteps - model.num_timesteps
    callbacks = [
        AtomicCheckpoint(
            max(config.checkpoint_freq // n, 1),
            str(out / "checkpoints"),
            name_prefix="model",
            save_replay_buffer=config.algo == "dqn",
        ),
        EvalCallback(
            eval_env,
            n_eval_episodes=config.eval_episodes,
            eval_freq=max(config.eval_freq // n, 1),
            best_model_save_path=str(out / "eval"),
            log_path=str(out / "eval"),
            deterministic=True,
            callback_after_eval=after_eval,
        ),
    ]
    if progress:
        callbacks.append(TqdmProgress(config.timesteps, model.num_timesteps))
    if remaining > 0:
        with warnings.catch_warnings():
            # the validation env is one DummyVecEnv beside SubprocVecEnv workers on purpose
            # (one episode at a time needs no process); SB3 warns whenever the types differ
            warnings.filterwarnings("ignore", message="Training and eval env are not of the same")
            model.learn(
                remaining,
                callback=callbacks,
                reset_num_timesteps=checkpoint is None,
                progress_bar=False,
                tb_log_name=config.algo,
            )
    final = out / "final.zip"
    model.save(final)
    venv.close()
    eval_env.close()
    plot_curves(out)
    return final


class TqdmProgress(BaseCallback):
    """A tqdm bar over the total timesteps (a resumed run starts where it stopped)."""

    def __init__(self, total: int, done: int) -> None:
        super().__init__()
        self._bar = tqdm(total=total, initial=done, desc="train", unit="step", dynamic_ncols=True)
        self._last = done

    def _on_step(self) -> bool:
        self._bar.update(self.num_timesteps - self._last)
        self._last = self.num_timesteps
        return True

    def _on_training_end(self) -> None:
        self._bar.close()


class AtomicCheckpoint(CheckpointCallback):
    """SB3's :class:`CheckpointCallback`, but every file is written to a temporary file and
    renamed when complete, so a kill mid-write never leaves a truncated checkpoint.

    The replay buffer (DQN) is written before its model, so a model checkpoint that exists
    has its buffer beside it.
    """

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq:
            return True
        buffer = getattr(self.model, "replay_buffer", None)
        # SB3 annotates the file of save / save_replay_buffer as BufferedIOBase; any binary
        # file object works (it writes through it), hence the arg-type ignores
        if self.save_replay_buffer and buffer is not None:
            path = self._checkpoint_path("replay_buffer_", extension="pkl")
            off_policy = cast(OffPolicyAlgorithm, self.model)  # it has a replay buffer
            atomic_write(Path(path), off_policy.save_replay_buffer)  # type: ignore[arg-type]
        model_path = Path(self._checkpoint_path(extension="zip"))
        atomic_write(model_path, self.model.save)  # type: ignore[arg-type]
        return True


def _env_kwargs(config: TrainConfig, pool: list[Path] | None) -> dict[str, Any]:
    """The env options of training runs."""
    env_kwargs = dict(config.env_kwargs)
    if config.station == "random" and not pool:
        env_kwargs.setdefault("viewpoint_cache", "memory")  # a new library every episode
    return env_kwargs


def _env_fn(config: TrainConfig, pool: list[Path] | None):
    env_kwargs = _env_kwargs(config, pool)

    def make() -> gym.Env:
        return make_env(
            config.station,
            config.detector,
            config.arch,
            pool,
            config.prior_scale > 0,
            config.prior_planner or None,
            **env_kwargs,
        )

    return make


def _warm_start(config: TrainConfig, model, pool: list[Path] | None, out: Path, progress: bool):
    """Clone ``config.bc_planner`` into ``model`` (:mod:`agents.imitation`); the demonstrations
    (``demonstrations.npz``) are kept, so a restarted run reuses them; writes ``bc.json`` (the
    cloning curve) and ``bc.zip`` (the cloned policy, before PPO)."""
    from agents.imitation import Demonstrations, clone, collect

    path = out / "demonstrations.npz"
    demos = Demonstrations.load(path) if path.exists() else None
    if demos is None or (demos.planner, demos.episodes) != (config.bc_planner, config.bc_episodes):
        raw = make_env(config.station, config.detector, "mlp", pool, **_env_kwargs(config, pool))
        demos = collect(
            raw, config.bc_planner, config.bc_episodes, config.gamma, config.seed, progress
        )
        raw.close()
        demos.save(path)
    history = clone(model, demos, epochs=config.bc_epochs, seed=config.seed)
    (out / "bc.json").write_text(json.dumps(history, indent=1))
    atomic_write(out / "bc.zip", model.save)


def _new_model(config: TrainConfig, algo_cls, venv, out: Path):
    from agents.networks import ViewpointPolicy

    use_viewpoint = config.arch == "viewpoint" and config.algo == "ppo"
    policy = ViewpointPolicy if use_viewpoint else "MultiInputPolicy"
    policy_kwargs = None
    if config.prior_scale:
        policy_kwargs = {"prior_scale": config.prior_scale, "prior_planner": config.prior_planner}
    common = dict(
        policy_kwargs=policy_kwargs,
        learning_rate=config.learning_rate,
        gamma=config.gamma,
        seed=config.seed,
        tensorboard_log=str(out / "tb"),
        verbose=0,
        device="cpu",
    )
    if config.algo == "ppo":
        return algo_cls(
            policy,
            venv,
            n_steps=config.n_steps,
            batch_size=config.batch_size,
            ent_coef=config.ent_coef,
            n_epochs=10,
            **common,
        )
    return algo_cls(
        policy,
        venv,
        buffer_size=50_000,
        learning_starts=min(1_000, config.timesteps // 4),
        batch_size=config.batch_size,
        train_freq=4,
        target_update_interval=500,
        exploration_fraction=0.3,
        **common,
    )


def latest_checkpoint(folder: Path) -> Path | None:
    """The readable checkpoint ``model_<steps>_steps.zip`` with the most steps, or None.

    A newer checkpoint that is not a whole zip file (a kill while an older, non-atomic writer
    wrote it) is skipped with a warning.
    """
    found = sorted(
        Path(folder).glob("model_*_steps.zip"),
        key=lambda p: int(p.stem.split("_")[1]),
    )
    for path in reversed(found):
        if _readable_zip(path):
            return path
        warnings.warn(f"skipping unreadable checkpoint {path}", RuntimeWarning, stacklevel=2)
    return None


def _readable_zip(path: Path) -> bool:
    """Whether ``path`` is a zip file whose every member passes its CRC check."""
    try:
        with zipfile.ZipFile(path) as archive:
            return archive.testzip() is None
    except (OSError, zipfile.BadZipFile, EOFError):
        return False
