"""``python -m agents sweep``: PPO over seeds and a small search space, on Ray Tune.

Every trial is a normal :func:`agents.rl.train` run (``train.json``, ``tb/`` TensorBoard logs,
``checkpoints/``, ``eval/best_model.zip``, ``final.zip``) in its own Tune trial folder. Each
seed of ``seeds`` is crossed with ``trials`` draws of :func:`search_space`; the periodic
evaluation's mean return is reported to Tune, and ASHA stops trials that trail the others at
the same step count. The best trial (highest evaluation return at any report) goes to
``best.json`` with its config and checkpoint. Rerunning the same command resumes the sweep
(an unfinished trial continues from its newest checkpoint).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, cast

from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from agents.rl import TrainConfig, train
from detector.parallel import RayConfig, run_sweep, trial_folder

METRIC = "eval_reward"
"""What the sweep maximises: the periodic evaluation's mean episode return."""


def search_space() -> dict[str, Any]:
    """The Tune search space of PPO's learning rate, entropy bonus and discount."""
    from ray import tune

    return {
        "learning_rate": tune.loguniform(1e-4, 1e-3),
        "ent_coef": tune.choice([0.0, 0.01, 0.03]),
        "gamma": tune.choice([0.95, 0.98, 0.99]),
    }


@dataclass(frozen=True)
class SweepConfig:
    """A PPO sweep (validated): the base training run and how many trials."""

    base: TrainConfig
    """Every trial's settings but the searched ones (``out`` and ``seed`` are the trial's)."""
    out: str = "runs/ppo-sweep"
    seeds: int = 2
    trials: int = 4
    grace_evals: int = 2
    """Evaluations every trial runs before ASHA may stop it."""

    def __post_init__(self) -> None:
        for name in ("seeds", "trials", "grace_evals"):
            if getattr(self, name) < 1:
                raise ValueError(f"SweepConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.base.algo != "ppo":
            raise ValueError(f"SweepConfig.base.algo must be 'ppo', got {self.base.algo!r}")


class _ReportEvaluation(BaseCallback):
    """After each periodic evaluation: its mean return and the step count, to Tune."""

    def _on_step(self) -> bool:
        from ray import tune

        evaluation = cast(EvalCallback, self.parent)  # the EvalCallback it is the hook of
        reward = float(evaluation.last_mean_reward)
        tune.report({METRIC: reward, "timesteps": int(self.num_timesteps)})
        return True


def _trial(params: dict[str, Any], base: TrainConfig) -> None:
    config = replace(
        base,
        seed=int(params["seed"]),
        learning_rate=float(params["learning_rate"]),
        ent_coef=float(params["ent_coef"]),
        gamma=float(params["gamma"]),
        out=str(trial_folder()),
        resume=True,
    )
    train(config, progress=False, after_eval=_ReportEvaluation())


def sweep(config: SweepConfig, parallel: RayConfig | None = None) -> dict[str, Any]:
    """Run (or resume) the sweep; writes and returns ``best.json``'s content."""
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler

    base = replace(config.base, layouts_dir=str(Path(config.base.layouts_dir).resolve()))
    scheduler = ASHAScheduler(
        time_attr="timesteps",
        max_t=base.timesteps + 1,  # a trial that is not stopped early saves its final model
        grace_period=min(config.grace_evals * base.eval_freq, base.timesteps),
        reduction_factor=2,
    )
    best = run_sweep(
        _trial,
        {**search_space(), "seed": tune.grid_search(list(range(config.seeds)))},
        config.out,
        constants={"base": base},
        metric=METRIC,
        mode="max",
        parallel=parallel or RayConfig(),
        num_samples=config.trials,
        scheduler=scheduler,
    )
    summary = {
        "metric": METRIC,
        "best_config": best.config,
        "best_metrics": best.metrics,
        "trial_folder": str(best.folder),
        "checkpoint": str(best.folder / "eval" / "best_model.zip"),
        "trials": best.trials,
        "base_train_config": asdict(base),
    }
    (Path(config.out) / "best.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
