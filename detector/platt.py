"""Platt scaling: calibrated probabilities from logits through a fitted line.

A detector trained with a weighted loss (the raster scorer's positive weight) ranks returns
well but its probabilities are too high; ``sigmoid(scale * logit + bias)``, with ``scale``
and ``bias`` fitted by maximum likelihood on validation returns, keeps the ranking and makes
the probabilities match the observed rate of damage.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LogitScaling:
    """``scale * logit + bias`` (``scale > 0``, so rankings are kept); the identity by default."""

    scale: float = 1.0
    bias: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"LogitScaling.scale must be finite and > 0, got {self.scale!r}")
        if not math.isfinite(self.bias):
            raise ValueError(f"LogitScaling.bias must be finite, got {self.bias!r}")

    def __call__(self, logits: np.ndarray) -> np.ndarray:
        return self.scale * logits + self.bias


MIN_SCALE = 1e-6
"""The scale :func:`fit_logit_scaling` falls back to where the best line's slope is not
positive: the ranking is kept and every probability is about the labels' base rate."""


def fit_logit_scaling(logits: np.ndarray, labels: np.ndarray, iterations: int = 50) -> LogitScaling:
    """The :class:`LogitScaling` that maximises the likelihood of ``labels`` (bool) under
    ``sigmoid(scale * logits + bias)`` (Newton's method from the identity). Where the best
    slope is not positive (logits that rank damaged returns no higher than normal ones, as an
    untrained network's may), a warning, and :data:`MIN_SCALE` with the base rate's bias."""
    x = np.asarray(logits, np.float64).ravel()
    y = np.asarray(labels, bool).ravel()
    if x.shape != y.shape:
        raise ValueError(f"logits {x.shape} and labels {y.shape} must have the same shape")
    if not np.isfinite(x).all():
        raise ValueError("logits must be finite")
    if y.all() or not y.any():
        raise ValueError("labels need both classes (damaged and normal returns) to fit a scaling")

    def loss(w: np.ndarray) -> float:  # mean negative log-likelihood
        z = w[0] * x + w[1]
        return float(np.mean(np.logaddexp(0.0, z) - y * z))

    w = np.array([1.0, 0.0])
    current = loss(w)
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(w[0] * x + w[1])))
        r, v = p - y, np.maximum(p * (1.0 - p), 1e-12)
        gradient = np.array([r @ x, r.sum()])
        hessian = np.array([[v @ (x * x), v @ x], [v @ x, v.sum()]]) + 1e-9 * np.eye(2)
        step = np.linalg.solve(hessian, gradient)
        while loss(w - step) > current and np.abs(step).max() > 1e-12:  # backtrack
            step = step / 2
        w, previous, current = w - step, current, loss(w - step)
        if previous - current < 1e-12:
            break
    if not w[0] > 0:
        warnings.warn(
            f"the logits do not rank damaged returns above normal ones (fitted slope "
            f"{w[0]:.3g}); probabilities fall back to the base rate {y.mean():.3g}",
            stacklevel=2,
        )
        return LogitScaling(MIN_SCALE, math.log(y.mean() / (1.0 - y.mean())))
    return LogitScaling(float(w[0]), float(w[1]))
