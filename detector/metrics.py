"""Detection metrics and threshold rules (numpy only).

Scores are "higher = more anomalous". Threshold rules:

* :func:`threshold_at_fpr` (the default): the ``1 - fpr`` quantile of scores on held-out
  *normal validation* clouds, so about ``fpr`` of normal clouds are flagged;
* :func:`threshold_mean_std`: the thesis's ``mean + k * std`` of training scores (Ch. 5);
* :func:`threshold_percentile`: the thesis's 75th percentile of training scores (Ch. 6), which
  flags about 25 % of normal clouds by construction.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


def _check(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    scores = np.asarray(scores, dtype=float).ravel()
    labels = np.asarray(labels).astype(bool).ravel()
    if scores.shape != labels.shape:
        raise ValueError(f"scores and labels differ in length: {scores.shape} vs {labels.shape}")
    if labels.all() or not labels.any():
        raise ValueError("labels need both classes (some positive, some negative)")
    return scores, labels


def roc_curve(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """False- and true-positive rates (both ascending from 0 to 1) over all thresholds."""
    scores, labels = _check(scores, labels)
    order = np.argsort(-scores, kind="mergesort")
    s, y = scores[order], labels[order]
    distinct = np.flatnonzero(np.diff(s)) if len(s) > 1 else np.array([], dtype=int)
    ends = np.r_[distinct, len(s) - 1]
    tp, fp = np.cumsum(y)[ends], np.cumsum(~y)[ends]
    return np.r_[0.0, fp / (~y).sum()], np.r_[0.0, tp / y.sum()]


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (ties count one half)."""
    fpr, tpr = roc_curve(scores, labels)
    return float(np.trapezoid(tpr, fpr))


def matched_auroc(
    scores: np.ndarray, labels: np.ndarray, covariate: np.ndarray, tolerance: float
) -> float:
    """AUROC over the (positive, negative) pairs whose ``covariate`` differs by at most
    ``tolerance`` (ties count one half): how well ``scores`` rank positives above negatives
    that are alike in the covariate (a segment's log point count, say), which a plain AUROC
    mixes with any difference between the two sets in it. NaN when no pair is that close."""
    scores, labels = _check(scores, labels)
    covariate = np.asarray(covariate, dtype=np.float64)
    if covariate.shape != scores.shape:
        raise ValueError(f"covariate: shape {covariate.shape}, expected {scores.shape}")
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance!r}")
    negatives, near = scores[~labels], covariate[~labels]
    wins = pairs = 0.0
    for score, value in zip(scores[labels], covariate[labels], strict=True):
        close = np.abs(near - value) <= tolerance
        wins += float((negatives[close] < score).sum() + 0.5 * (negatives[close] == score).sum())
        pairs += float(close.sum())
    return wins / pairs if pairs else float("nan")


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the precision-recall curve, as the mean precision at each positive (AUPR)."""
    scores, labels = _check(scores, labels)
    order = np.argsort(-scores, kind="mergesort")
    y = labels[order]
    precision = np.cumsum(y) / np.arange(1, len(y) + 1)
    return float(precision[y].mean())


def tpr_at_fpr(scores: np.ndarray, labels: np.ndarray, fpr: float = 0.05) -> float:
    """Recall when the threshold flags at most ``fpr`` of the negatives."""
    scores, labels = _check(scores, labels)
    threshold = np.quantile(scores[~labels], 1.0 - fpr, method="higher")
    return float((scores[labels] > threshold).mean())


def threshold_at_fpr(normal_scores: np.ndarray, fpr: float = 0.05) -> float:
    """Threshold flagging about ``fpr`` of ``normal_scores`` (held-out normal clouds)."""
    if not 0.0 < fpr < 1.0:
        raise ValueError(f"fpr must be in (0, 1), got {fpr}")
    scores = np.asarray(normal_scores, dtype=float)
    if len(scores) == 0:
        raise ValueError("threshold_at_fpr needs at least one normal score")
    return float(np.quantile(scores, 1.0 - fpr, method="higher"))


def threshold_mean_std(train_scores: np.ndarray, k: float = 0.5) -> float:
    """The thesis's rule: mean + k * std of the training scores."""
    scores = np.asarray(train_scores, dtype=float)
    return float(scores.mean() + k * scores.std())


def threshold_percentile(train_scores: np.ndarray, q: float = 75.0) -> float:
    """The thesis's Ch. 6 rule: the q-th percentile of the training scores."""
    return float(np.percentile(np.asarray(train_scores, dtype=float), q))


@dataclass(frozen=True)
class BinaryReport:
    """Damaged-vs-normal detection figures at one threshold, plus threshold-free ones."""

    n_damaged: int
    n_normal: int
    threshold: float
    recall: float
    specificity: float
    precision: float
    accuracy: float
    auroc: float
    aupr: float
    tpr_at_5_fpr: float

    def to_dict(self) -> dict:
        return asdict(self)


def binary_report(scores: np.ndarray, labels: np.ndarray, threshold: float) -> BinaryReport:
    """Every detection figure for ``scores`` against ``labels`` (True = damaged)."""
    scores, labels = _check(scores, labels)
    flagged = scores > threshold
    tp = int((flagged & labels).sum())
    fp = int((flagged & ~labels).sum())
    return BinaryReport(
        n_damaged=int(labels.sum()),
        n_normal=int((~labels).sum()),
        threshold=float(threshold),
        recall=tp / labels.sum(),
        specificity=float((~flagged & ~labels).sum() / (~labels).sum()),
        precision=tp / (tp + fp) if tp + fp else float("nan"),
        accuracy=float((flagged == labels).mean()),
        auroc=auroc(scores, labels),
        aupr=average_precision(scores, labels),
        tpr_at_5_fpr=tpr_at_fpr(scores, labels, 0.05),
    )


def confusion_matrix(true: np.ndarray, predicted: np.ndarray, n_classes: int) -> np.ndarray:
    """Counts (n_classes, n_classes): rows = true class, columns = predicted class."""
    matrix = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(matrix, (np.asarray(true, int), np.asarray(predicted, int)), 1)
    return matrix


def classification_report(true: np.ndarray, predicted: np.ndarray, n_classes: int) -> dict:
    """Accuracy, per-class recall (None for a class absent from ``true``) and the confusion
    matrix (rows true, columns predicted) as plain data."""
    matrix = confusion_matrix(true, predicted, n_classes)
    rows = matrix.sum(axis=1)
    return {
        "accuracy": float(np.trace(matrix) / max(matrix.sum(), 1)),
        "per_class_recall": [
            float(matrix[c, c] / rows[c]) if rows[c] else None for c in range(n_classes)
        ],
        "confusion_matrix": matrix.tolist(),
    }


RELIABILITY_BINS = (0.0, 0.01, 0.03, 0.1, 0.3, 0.5, 0.7, 0.9, 1.0)
"""Probability bin edges of :func:`reliability` (fine at the low end, where most points lie)."""


@dataclass(frozen=True)
class ReliabilityBin:
    """One probability bin of a reliability table."""

    low: float
    high: float
    n: int
    mean_probability: float
    observed_frequency: float
    """Share of the bin's items that are positive."""


def reliability(
    probabilities: np.ndarray, labels: np.ndarray, edges: tuple[float, ...] = RELIABILITY_BINS
) -> tuple[list[ReliabilityBin], float]:
    """Reliability table of predicted probabilities against outcomes, and the expected
    calibration error (ECE): the items-weighted mean of ``|mean probability - observed
    frequency|`` over the bins of ``edges`` (the last bin includes its upper edge).

    Empty bins are left out of the table. A calibrated scorer has ECE near 0 and, in every
    bin, an observed frequency near its mean probability.
    """
    p = np.asarray(probabilities, dtype=float).ravel()
    y = np.asarray(labels).astype(bool).ravel()
    if p.shape != y.shape:
        raise ValueError(f"probabilities and labels differ in length: {p.shape} vs {y.shape}")
    if not len(p):
        raise ValueError("reliability needs at least one probability")
    if np.any((p < 0) | (p > 1)) or not np.all(np.isfinite(p)):
        raise ValueError("probabilities must be finite and within [0, 1]")
    which = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, len(edges) - 2)
    rows, error = [], 0.0
    for b in range(len(edges) - 1):
        keep = which == b
        if keep.any():
            mean, observed = float(p[keep].mean()), float(y[keep].mean())
            rows.append(ReliabilityBin(edges[b], edges[b + 1], int(keep.sum()), mean, observed))
            error += keep.sum() * abs(mean - observed)
    return rows, float(error / len(p))
