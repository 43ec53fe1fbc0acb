"""How a segment's point logits are aggregated: segment AUROC and recall at 5 % FPR per tier.

The figures in docs/detector-notes.md ("aggregation does not help") come from::

    python -m experiments.probes.aggregation assets/detector/detector.pt data/test

It scores every segment of the dataset once and prints, for the mean of the top 1, 3, 5, 10,
20 and 40 point logits and for the count of positive logits, AUROC / recall at 5 % false
positives per damage tier, and the per-point AUROC.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from functools import partial

import numpy as np
import torch

import detector
from detector.dataset import Dataset
from detector.metrics import auroc, tpr_at_fpr


def point_logits(det: detector.Detector, dataset: Dataset, batch: int = 64) -> list[np.ndarray]:
    """The point head's logits of every record's points, in record order.

    Recovered from ``score_batch``'s point probabilities (float32 saturates only beyond a logit
    of about 16, far above what the shipped head outputs).
    """
    out = []
    for start in range(0, len(dataset), batch):
        clouds = [dataset[i].points for i in range(start, min(start + batch, len(dataset)))]
        for result in det.score_batch(clouds, classify=False):
            p = np.clip(result.point_scores.astype(np.float64), 1e-12, 1 - 1e-7)
            out.append(np.log(p / (1 - p)))
    return out


def top_mean(x: np.ndarray, k: int) -> float:
    """Mean of the ``k`` largest values of ``x``."""
    return float(np.sort(x)[-k:].mean())


def report(det: detector.Detector, dataset: Dataset) -> list[str]:
    """Printable lines: per-point AUROC, then AUROC / recall at 5 % FPR per rule and tier."""
    logits = point_logits(det, dataset)
    damaged, tiers = np.asarray(dataset.damaged), np.asarray(dataset.tiers)
    masks = np.concatenate([dataset[i].damage_mask for i in range(len(dataset))])
    lines = [f"per-point AUROC {auroc(np.concatenate(logits), masks):.3f}"]
    rules: dict[str, Callable[[np.ndarray], float]] = {
        f"top{k}": partial(top_mean, k=k) for k in (1, 3, 5, 10, 20, 40)
    }
    rules["count>0"] = lambda x: float((x > 0).sum())
    for name, rule in rules.items():
        scores = np.array([rule(x) for x in logits])
        cells = []
        for code, tier in ((1, "easy"), (2, "medium"), (3, "hard")):
            keep = ~damaged | (tiers == code)
            a, r = auroc(scores[keep], damaged[keep]), tpr_at_fpr(scores[keep], damaged[keep])
            cells.append(f"{tier} {a:.3f}/{r:.2f}")
        lines.append(" ".join([name, *cells]))
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("data")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for line in report(detector.load(args.model), Dataset(args.data)):
        print(line)


if __name__ == "__main__":
    main()
