"""infogain's exploration gains from the nonzero entries: the dense numpy sum to the bit."""

import numpy as np
import pytest

from agents.policies.sparse_gain import BLOCK, SparseRows, explore_gains, pairwise_plan


def _dense(table: np.ndarray, resolved: np.ndarray, best_view: bool = False) -> np.ndarray:
    if best_view:
        return np.maximum(0.0, table - resolved[None, :]).sum(axis=1)
    return (np.minimum(1.0, resolved[None, :] + table) - resolved[None, :]).sum(axis=1)


@pytest.mark.parametrize("columns", [0, 1, 7, 8, 127, 128, 129, 136, 1000, 17638])
@pytest.mark.parametrize("density", [0.03, 0.5, 1.0])
def test_gains_are_the_dense_sum_to_the_bit(columns, density):
    rng = np.random.default_rng(columns)
    table = rng.uniform(0, 1, (12, columns)) * (rng.uniform(size=(12, columns)) < density)
    table[0] = 0.0  # a viewpoint that sees nothing
    resolved = np.minimum(1.0, rng.uniform(0, 1.3, columns)) * (rng.uniform(size=columns) < 0.6)
    rows = SparseRows.of(table)
    for best_view in (False, True):
        gains = explore_gains(rows, resolved, best_view)
        assert np.array_equal(gains, _dense(table, resolved, best_view))  # the same bits
        assert gains[0] == 0.0


def test_the_plan_is_numpys_pairwise_tree():
    starts, sizes, program = pairwise_plan(1000)
    assert sizes.sum() == 1000 and np.all(sizes <= BLOCK) and np.all(starts % 8 == 0)
    assert np.array_equal(starts, np.concatenate([[0], np.cumsum(sizes)[:-1]]))
    # 1000 -> 496 + 504 -> (248 + 248) + (248 + 256) -> 124-128 item leaves, adds after each pair
    assert sizes.tolist() == [120, 128, 120, 128, 120, 128, 128, 128]
    assert (program == -1).sum() == len(sizes) - 1 and program[-1] == -1


def test_a_resolution_of_the_wrong_length_is_named():
    rows = SparseRows.of(np.eye(3))
    with pytest.raises(ValueError, match=r"resolved must be \(3,\), got \(2,\)"):
        explore_gains(rows, np.zeros(2))
