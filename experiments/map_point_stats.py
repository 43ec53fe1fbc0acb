"""Per-return statistics of a detector's recorded map input (``map_calibration.py record``).

For every scored return of the recorded validation surveys: the log-odds on damage and on
clean surface (median, 90th / 99.9th percentiles), the per-return AUROC (ranking), and a
reliability table (predicted probability against the observed share of returns on damage)::

    python experiments/map_point_stats.py runs/map_calibration/pointnet.npz [OTHER.npz ...]

The recorded log-odds include the env's offset at record time; pass ``--offset`` to undo it.
"""

from __future__ import annotations

import argparse

import numpy as np

from detector.metrics import auroc, reliability


def load_returns(path: str, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(log-odds, on damage) of every scored return in a recording (offset added back)."""
    data = np.load(path)
    lo, site = [], []
    for i in range(int(data["episodes"])):
        for k in range(int(data[f"e{i}_scans"])):
            x = data[f"e{i}_s{k}_log_odds"]
            scored = x != 0
            lo.append(x[scored].astype(np.float64) + offset)
            site.append(data[f"e{i}_s{k}_site"][scored] >= 0)
    return np.concatenate(lo), np.concatenate(site)


def report(path: str, offset: float) -> list[str]:
    lo, damage = load_returns(path, offset)
    p = 1.0 / (1.0 + np.exp(-lo))
    lines = [
        f"{path}: {len(lo)} scored returns, {int(damage.sum())} on damage",
        f"  log-odds on damage: median {np.median(lo[damage]):.2f}, "
        f"90th pct {np.percentile(lo[damage], 90):.2f}",
        f"  log-odds on clean:  median {np.median(lo[~damage]):.2f}, "
        f"99.9th pct {np.percentile(lo[~damage], 99.9):.2f}",
        f"  per-return AUROC {auroc(lo, damage):.4f}",
        "  returns on damage above the clean quantile (TPR at FPR): "
        + ", ".join(
            f"{fpr:g}: {(lo[damage] > np.quantile(lo[~damage], 1 - fpr)).mean():.3f}"
            for fpr in (1e-2, 1e-3, 1e-4)
        ),
        "  reliability: p range | returns | mean p | share on damage",
    ]
    bins, ece = reliability(p, damage)
    lines += [
        f"    {b.low:.2f}-{b.high:.2f} | {b.n:9d} | {b.mean_probability:.3f} "
        f"| {b.observed_frequency:.3f}"
        for b in bins
    ]
    lines.append(f"  expected calibration error {ece:.4f}")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("recordings", nargs="+")
    parser.add_argument("--offset", type=float, default=0.0, help="env offset at record time")
    args = parser.parse_args()
    for path in args.recordings:
        print("\n".join(report(path, args.offset)))


if __name__ == "__main__":
    main()
