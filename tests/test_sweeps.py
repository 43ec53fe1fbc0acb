"""Ray Tune sweeps: tiny trials of the detector and of PPO, best trial reported, resumable."""

import json
from pathlib import Path

import numpy as np
import pytest

from detector.dataset import CloudRecord, write_dataset
from detector.model import PointNetConfig
from detector.parallel import RayConfig
from detector.patch_model import PatchAEConfig
from detector.patches import PatchConfig
from detector.scoring import ModelConfig, ScoringConfig
from detector.train import TrainConfig

TINY = ModelConfig(
    classifier=PointNetConfig(n_points=128, base_width=8),
    patch_ae=PatchAEConfig(widths=(16, 16), latent=4, decoder_widths=(32,), grid=6),
    scoring=ScoringConfig(n_points=128, patches=PatchConfig(n_patches=8, patch_points=16)),
)


@pytest.fixture(scope="module")
def local_ray():
    from detector.parallel import local_ray

    with local_ray(2) as ray:
        yield ray


def _skins(n: int, seed: int) -> list[CloudRecord]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        xy = rng.uniform(-0.6, 0.6, size=(300, 2))
        z = 3.0 + rng.normal(0, 0.001, 300)
        out.append(
            CloudRecord(
                points=np.column_stack([xy, z]).astype(np.float32),
                damage_mask=np.zeros(300, bool),
                label=i % 4,
                damaged=False,
                sensor_pose=np.eye(4),
            )
        )
    return out


def test_detector_sweep_reports_the_best_trial_and_resumes(local_ray, tmp_path):
    from detector.sweep import SweepConfig, sweep

    data = tmp_path / "data"
    write_dataset(data, _skins(24, 0), generator={"name": "skins"}, seed=0, sources=["s"])
    config = SweepConfig(
        data=str(data),
        out=str(tmp_path / "sweep"),
        trials=2,
        grace_epochs=1,
        model=TINY,
        train=TrainConfig(epochs=2, batch_size=8, patience=5),
    )
    summary = sweep(config, RayConfig(workers=2))
    assert summary["trials"] == 2 and summary["best_metrics"]["epoch"] >= 1
    assert set(summary["best_config"]) == {
        "learning_rate",
        "base_width",
        "chamfer_weight",
        "point_weight",
    }
    trial = tmp_path / "sweep" / "tune"
    folders = [p for p in trial.iterdir() if p.is_dir() and (p / "log.csv").exists()]
    assert len(folders) == 2  # each trial a normal training run in its own folder
    assert all(list(p.glob("events.out.tfevents.*")) for p in folders)  # TensorBoard logs
    assert json.loads((tmp_path / "sweep" / "best.json").read_text()) == summary
    assert (tmp_path / "sweep" / "best.json").exists()
    again = sweep(config, RayConfig(workers=2))  # restored: nothing reruns
    assert again["trial_folder"] == summary["trial_folder"]


def test_sweep_config_errors_name_the_field():
    from detector.sweep import SweepConfig

    with pytest.raises(ValueError, match="trials"):
        SweepConfig(data="x", trials=0)


def test_ppo_sweep_reports_the_best_trial(local_ray, tmp_path):
    from agents.rl import TrainConfig as PPOConfig
    from agents.sweep import SweepConfig, sweep

    base = PPOConfig(
        timesteps=64,
        n_envs=1,
        n_steps=32,
        batch_size=32,
        eval_freq=32,
        eval_episodes=1,
        checkpoint_freq=32,
        station="gateway-mock",
        detector="nominal",
        env_kwargs={"scan_budget": 3},
        layouts_dir=str(tmp_path / "layouts"),
    )
    config = SweepConfig(base=base, out=str(tmp_path / "sweep"), seeds=2, trials=1, grace_evals=1)
    summary = sweep(config, RayConfig(workers=2))
    assert summary["trials"] == 2 and {summary["best_config"]["seed"]} <= {0, 1}
    folder = Path(summary["trial_folder"])
    assert (folder / "final.zip").exists() and list((folder / "tb").iterdir())
    assert Path(summary["checkpoint"]).exists()
