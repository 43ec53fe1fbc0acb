"""How should several resamples of a cloud be combined (``ScoringConfig.resamples``)? Measured
on validation captures and stations, never the held-out ones::

    python -m inspect_env capture --stations 60 --scans 12 --seed 3 --out data/val3
    python -m experiments.resampled_scoring --data data/val3            # 3 min
    python -m experiments.resampled_scoring --data data/val3 --env      # + the env, 5 min

Scores every segment of ``--data`` in chunks, as the env does, once per resample offset
``k / 4`` (the shipped detector, its canonical resample shifted), then combines 1, 2 and 4 of
them: point logits averaged (per-point AUROC), and the segment score three ways: the top-20
of the averaged logits (over each chunk's own points, without its context), the mean of the
resamples' chunk scores, the highest of them (what ``resamples`` does). Prints AUROC and
recall at 5 % FPR per tier. ``--env`` also runs ``infogain`` for 24 validation episodes with 1
and 4 resamples in the env's evidence map, and with 4 whose point probabilities are
recalibrated (a logistic fit on ``--data``'s points).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import replace
from unittest import mock

import numpy as np

import detector
from detector import scoring
from detector.dataset import Dataset
from detector.metrics import auroc, tpr_at_fpr
from detector.scan_scoring import SEGMENT_CHUNK_EXTENT, SEGMENT_CHUNK_POINTS, score_in_chunks
from detector.scoring import Detector
from experiments.probes.aggregation import top_mean

OFFSETS = 4
TOP_K = 20


def resample_scores(
    data: Dataset, offset: float
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Per segment: point logits (N,), each point's chunk (N,) and the chunk scores (C,) with
    the resample shifted by ``offset`` of a stride."""
    model = detector.load(None, "cpu")
    original = scoring.canonical_resamples  # what score_batch resamples with
    logits, chunk_of, chunk_scores = [], [], []
    with mock.patch.object(
        scoring, "canonical_resamples", lambda p, n, offsets: original(p, n, [offset])
    ):
        for start in range(0, len(data), 64):
            clouds = [data[i].points for i in range(start, min(start + 64, len(data)))]
            for s in score_in_chunks(model, clouds, SEGMENT_CHUNK_POINTS, SEGMENT_CHUNK_EXTENT):
                logits.append(_logits(s.point_scores))
                chunk_of.append(s.chunk)
                chunk_scores.append(s.chunk_scores)
    return logits, chunk_of, chunk_scores


def _logits(probabilities: np.ndarray) -> np.ndarray:
    """Float64 logits of point probabilities (clipped away from 0 and 1)."""
    p = np.clip(probabilities.astype(np.float64), 1e-12, 1 - 1e-12)
    return np.log(p) - np.log1p(-p)


def _chunk_top(logits: np.ndarray, chunk: np.ndarray) -> float:
    """The highest chunk's mean of its ``TOP_K`` highest logits (its own points only)."""
    return max(top_mean(logits[chunk == c], TOP_K) for c in np.unique(chunk))


def _row(name: str, score: np.ndarray, damaged: np.ndarray, tier: np.ndarray) -> str:
    cells = [name]
    for code, label in ((1, "easy"), (2, "medium"), (3, "hard")):
        keep = ~damaged | (tier == code)
        cells.append(
            f"{label} {auroc(score[keep], damaged[keep]):.4f} / "
            f"{tpr_at_fpr(score[keep], damaged[keep]):.3f}"
        )
    return " | ".join(cells)


Runs = list[tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]]


def all_offsets(data: Dataset) -> Runs:
    """:func:`resample_scores` at every offset ``k / OFFSETS``."""
    return [resample_scores(data, k / OFFSETS) for k in range(OFFSETS)]


def _mean_logits(data: Dataset, runs: Runs, use: Sequence[int]) -> list[np.ndarray]:
    return [np.mean([runs[k][0][i] for k in use], axis=0) for i in range(len(data))]


def _masks(data: Dataset) -> np.ndarray:
    return np.concatenate([np.asarray(data[i].damage_mask) for i in range(len(data))])


def compare(data: Dataset, runs: Runs) -> list[str]:
    """Printable lines: per-point AUROC and the three segment rules for 1, 2, 4 resamples."""
    damaged, tier = np.asarray(data.damaged, bool), np.asarray(data.tiers, int)
    truth = (damaged, tier)
    lines = []
    for use in ([0], [0, 2], [0, 1, 2, 3]):  # offsets 0; 0, 1/2; 0, 1/4, 1/2, 3/4
        mean_logits = _mean_logits(data, runs, use)
        points = 1 / (1 + np.exp(-np.concatenate(mean_logits)))
        chunks = [np.stack([runs[k][2][i] for k in use]) for i in range(len(data))]
        top = np.array([_chunk_top(m, runs[0][1][i]) for i, m in enumerate(mean_logits)])
        lines += [
            f"{len(use)} resample(s): per-point AUROC {auroc(points, _masks(data)):.4f}",
            _row("  top-20 of averaged logits (chunks' own points)", top, *truth),
            _row("  mean of chunk scores", np.array([c.mean(0).max() for c in chunks]), *truth),
            _row("  highest chunk score", np.array([c.max() for c in chunks]), *truth),
        ]
    return lines


def platt(data: Dataset, runs: Runs) -> tuple[float, float]:
    """``(a, b)`` of the logistic fit ``P(damage) = sigmoid(a z + b)`` of the points' damage
    labels on their logits ``z`` averaged over all resamples (Newton's method)."""
    z = np.concatenate(_mean_logits(data, runs, range(OFFSETS)))
    y = _masks(data).astype(np.float64)
    coef = np.array([1.0, 0.0])
    for _ in range(50):
        p = 1 / (1 + np.exp(-(coef[0] * z + coef[1])))
        w = p * (1 - p) + 1e-12
        gradient = np.array([((p - y) * z).sum(), (p - y).sum()])
        hessian = np.array([[(w * z * z).sum(), (w * z).sum()], [(w * z).sum(), w.sum()]])
        coef = coef - np.linalg.solve(hessian, gradient)
    return float(coef[0]), float(coef[1])


class _Recalibrated(Detector):
    """A detector whose point probabilities go through ``sigmoid(a logit + b)``."""

    calibration = (1.0, 0.0)

    def score_batch(self, clouds, classify=True, damage=True, scored_points=None):
        a, b = self.calibration
        out = []
        for s in super().score_batch(clouds, classify, damage, scored_points):
            z = a * _logits(s.point_scores) + b
            out.append(replace(s, point_scores=(1 / (1 + np.exp(-z))).astype(np.float32)))
        return out


def env_probe(calibration: tuple[float, float]) -> list[str]:
    """Printable tables: ``infogain`` on 24 validation episodes with 1 resample, 4, and 4 with
    the points recalibrated by ``calibration``."""
    from agents.evaluate import evaluate, table

    lines = []
    for resamples, fit in ((1, (1.0, 0.0)), (OFFSETS, (1.0, 0.0)), (OFFSETS, calibration)):
        base = detector.load(None, "cpu").with_scoring(resamples=resamples)
        model = _Recalibrated(base.net, base.threshold, base.thresholds, base.metadata)
        model.config, model.calibration = base.config, fit
        results = evaluate(
            ["infogain"], 24, "validation", 0, {"detector": model}, show_progress=False
        )
        lines += [f"env, {resamples} resample(s), points recalibrated by {fit}:", table(results)]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, help="validation captures")
    parser.add_argument("--env", action="store_true", help="also the env probe")
    args = parser.parse_args()
    data = Dataset(args.data)
    runs = all_offsets(data)
    lines = compare(data, runs)
    if args.env:
        calibration = platt(data, runs)
        lines += [
            f"Platt fit of the 4-resample logits: a {calibration[0]:.4f}, b {calibration[1]:.4f}"
        ]
        lines += env_probe(calibration)
    for line in lines:
        print(line, flush=True)


if __name__ == "__main__":
    main()
