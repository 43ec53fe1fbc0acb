"""Robust summaries: IQM, bootstrap intervals, reproducibility."""

import numpy as np
import pytest

from agents.stats import iqm, summarize


def test_iqm_is_the_mean_of_the_middle_half():
    assert iqm(np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 100.0])) == pytest.approx(3.5)
    assert iqm(np.array([1.0, 2.0])) == pytest.approx(1.5)  # fewer than 4: the plain mean
    with pytest.raises(ValueError, match="values"):
        iqm(np.array([]))


def test_summary_brackets_the_estimates_and_is_reproducible():
    x = np.random.default_rng(1).normal(5.0, 1.0, size=40)
    a, b = summarize(x, seed=3), summarize(x, seed=3)
    assert a == b
    assert a.iqm_ci[0] <= a.iqm <= a.iqm_ci[1]
    assert a.median_ci[0] <= a.median <= a.median_ci[1]
    assert 4.0 < a.iqm < 6.0 and a.n == 40
    assert summarize(x, seed=4).iqm_ci != a.iqm_ci  # the bootstrap does depend on its seed


def test_summary_drops_nan_and_handles_empty():
    s = summarize(np.array([1.0, np.nan, 3.0]))
    assert s.n == 2 and s.median == pytest.approx(2.0)
    assert np.isnan(summarize(np.array([np.nan])).iqm)
