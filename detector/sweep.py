"""``python -m detector sweep``: a Ray Tune search over the detector's training settings.

Each trial is a normal :func:`detector.train.train` run in its own Tune trial folder
(``last.pt``, ``best.pt``, ``log.csv``; Tune writes its reports there as TensorBoard logs),
with a learning rate, a PointNet base width and the Chamfer and point-loss weights drawn from
:func:`search_space`. ASHA stops trials whose validation loss trails the others' at the same
epoch. The best trial (lowest ``val_loss`` at any epoch) is written to ``best.json`` with its
config and checkpoint. Rerunning the same command resumes the sweep (see
:func:`detector.parallel.run_sweep`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from detector.parallel import RayConfig, run_sweep, trial_folder
from detector.scoring import ModelConfig
from detector.train import TrainConfig, train

METRIC = "val_loss"
"""What the sweep minimises: the validation loss of an epoch (see :mod:`detector.train`)."""


def search_space() -> dict[str, Any]:
    """The Tune search space: learning rate, PointNet width and the two loss weights."""
    from ray import tune

    return {
        "learning_rate": tune.loguniform(3e-4, 3e-3),
        "base_width": tune.choice([16, 32, 64]),
        "chamfer_weight": tune.choice([0.5, 1.0, 2.0]),
        "point_weight": tune.choice([0.5, 1.0, 2.0]),
    }


@dataclass(frozen=True)
class SweepConfig:
    """A detector sweep (validated): what each trial trains on, and how many trials."""

    data: str
    out: str = "runs/detector-sweep"
    trials: int = 8
    grace_epochs: int = 2
    """Epochs every trial runs before ASHA may stop it."""
    seed: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    """The base training settings; the search space overrides its fields."""

    def __post_init__(self) -> None:
        for name in ("trials", "grace_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"SweepConfig.{name} must be >= 1, got {getattr(self, name)}")


def _trial(params: dict[str, Any], data: str, model: ModelConfig, config: TrainConfig) -> None:
    import torch
    from ray import tune

    torch.set_num_threads(1)  # one CPU per trial
    classifier = replace(model.classifier, base_width=int(params["base_width"]))
    config = replace(
        config,
        learning_rate=float(params["learning_rate"]),
        chamfer_weight=float(params["chamfer_weight"]),
        point_weight=float(params["point_weight"]),
    )
    train(
        data,
        trial_folder(),
        replace(model, classifier=classifier),
        config,
        show_progress=False,
        on_epoch=lambda row: tune.report(dict(row)),
    )


def sweep(config: SweepConfig, parallel: RayConfig | None = None) -> dict[str, Any]:
    """Run (or resume) the sweep; writes and returns ``best.json``'s content."""
    from ray.tune.schedulers import ASHAScheduler

    epochs = config.train.epochs
    scheduler = ASHAScheduler(
        time_attr="epoch",
        max_t=epochs,
        grace_period=min(config.grace_epochs, epochs),
        reduction_factor=2,
    )
    best = run_sweep(
        _trial,
        search_space(),
        config.out,
        constants={
            "data": str(Path(config.data).resolve()),
            "model": config.model,
            "config": replace(config.train, seed=config.seed),
        },
        metric=METRIC,
        mode="min",
        parallel=parallel or RayConfig(),
        num_samples=config.trials,
        scheduler=scheduler,
    )
    summary = {
        "metric": METRIC,
        "best_config": best.config,
        "best_metrics": best.metrics,
        "trial_folder": str(best.folder),
        "checkpoint": str(best.folder / "best.pt"),
        "trials": best.trials,
        "base_train_config": asdict(config.train),
    }
    out = Path(config.out)
    (out / "best.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
