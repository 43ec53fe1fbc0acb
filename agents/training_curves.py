"""Training curves of an RL run (``OUT/curves.png``): mean episode return over the training
rollouts and on the validation stations, read from the run's TensorBoard log."""

from __future__ import annotations

from pathlib import Path

import numpy as np

CURVES = ("rollout/ep_rew_mean", "eval/mean_reward")


def read_curves(out: str | Path) -> dict[str, np.ndarray]:
    """``{tag: (n, 2) [step, value]}`` for :data:`CURVES` from every TensorBoard log under
    ``out/tb`` (a resumed run's logs in order); tags the log lacks are left out."""
    from tensorboard.backend.event_processing.event_accumulator import (  # type: ignore[import-untyped]
        EventAccumulator,
    )

    rows: dict[str, list[tuple[int, float]]] = {}
    for folder in sorted(Path(out, "tb").glob("*")):
        log = EventAccumulator(str(folder))
        log.Reload()
        for tag in CURVES:
            if tag in log.Tags()["scalars"]:
                rows.setdefault(tag, []).extend((e.step, e.value) for e in log.Scalars(tag))
    return {tag: np.array(sorted(r), dtype=float) for tag, r in rows.items()}


def plot_curves(out: str | Path) -> Path:
    """Write ``out/curves.png`` (mean return against env steps) and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = read_curves(out)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    labels = {CURVES[0]: "training episodes", CURVES[1]: "validation stations"}
    for tag, data in curves.items():
        ax.plot(data[:, 0], data[:, 1], marker="o", ms=3, label=labels[tag])
    ax.set_xlabel("env steps")
    ax.set_ylabel("mean episode return")
    ax.grid(alpha=0.3)
    if curves:
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no episode has finished yet", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    path = Path(out) / "curves.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
