"""Robust summaries over episodes: median, interquartile mean and bootstrap intervals."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50 % of ``values`` (rliable's IQM).

    Sorted values in positions ``[floor(n/4), ceil(3n/4))`` are averaged; for fewer than four
    values this is the plain mean.
    """
    x = np.sort(np.asarray(values, dtype=float).ravel())
    if len(x) == 0:
        raise ValueError("values must not be empty")
    return float(_iqm_rows(x[None, :])[0])


def _iqm_rows(sorted_rows: np.ndarray) -> np.ndarray:
    """IQM of each row of an already sorted (B, n) array."""
    n = sorted_rows.shape[1]
    if n < 4:
        return sorted_rows.mean(axis=1)
    return sorted_rows[:, n // 4 : int(np.ceil(3 * n / 4))].mean(axis=1)


@dataclass(frozen=True)
class Summary:
    """A metric over episodes: median and IQM, each with a 95 % bootstrap interval."""

    median: float
    median_ci: tuple[float, float]
    iqm: float
    iqm_ci: tuple[float, float]
    n: int

    def format(self, digits: int = 2) -> str:
        """``"IQM [lo, hi]"``, the form the comparison table prints."""
        lo, hi = self.iqm_ci
        return f"{self.iqm:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"

    def to_dict(self) -> dict:
        return {
            "median": self.median,
            "median_ci": list(self.median_ci),
            "iqm": self.iqm,
            "iqm_ci": list(self.iqm_ci),
            "n": self.n,
        }


def finite_mean(values) -> float:
    """Mean of the finite values (NaN marks an episode where a metric does not apply); NaN
    when there are none."""
    x = np.asarray(values, dtype=float).ravel()
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else float("nan")


def summarize(
    values: np.ndarray, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> Summary:
    """Median and IQM of ``values`` with percentile-bootstrap intervals over episodes.

    Parameters
    ----------
    values
        One number per episode (NaN entries are dropped, e.g. "scans to find all" where not
        everything was found).
    n_boot
        Bootstrap resamples.
    confidence
        Two-sided coverage of the intervals.
    seed
        Seed of the resampling generator, so the table is reproducible.
    """
    x = np.asarray(values, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if len(x) == 0:
        nan = float("nan")
        return Summary(nan, (nan, nan), nan, (nan, nan), 0)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(x), size=(n_boot, len(x)))
    samples = x[idx]
    medians = np.median(samples, axis=1)
    iqms = _iqm_rows(np.sort(samples, axis=1))
    alpha = (1.0 - confidence) / 2.0
    q = [100 * alpha, 100 * (1 - alpha)]
    m_lo, m_hi = np.percentile(medians, q)
    i_lo, i_hi = np.percentile(iqms, q)
    return Summary(
        float(np.median(x)), (float(m_lo), float(m_hi)), iqm(x), (float(i_lo), float(i_hi)), len(x)
    )
