"""The evidence map's compiled cell index and scan fusion against plain numpy."""

import numpy as np

from inspect_env.env.cell_table import CellTable, fuse_returns


def test_the_table_finds_every_key_it_was_given_through_its_growths():
    rng = np.random.default_rng(0)
    keys = rng.choice(1 << 62, size=300_000, replace=False).astype(np.int64)
    table, known = CellTable(), {}
    for batch in np.array_split(np.arange(len(keys)), 7):  # grows past its 131,072 slots
        table.insert(keys[batch], batch)
        known.update(zip(keys[batch].tolist(), batch.tolist(), strict=True))
        probe = np.concatenate([keys[: batch[-1] + 1000], [1 << 62, 0]])
        expected = [known.get(k, -1) for k in probe.tolist()]
        assert table.lookup(probe).tolist() == expected
    assert len(table) == len(keys)


def _numpy_fusion(cells, log_odds, positions, depths, independent, clamp, state):
    """The fusion as the map did it with numpy (np.unique and np.bincount)."""
    unique, inverse, counts = np.unique(cells, return_inverse=True, return_counts=True)
    lo = np.bincount(inverse, weights=log_odds)
    if not independent:
        lo = lo / counts
    state["log_odds"][unique] = np.clip(state["log_odds"][unique] + lo, -clamp, clamp)
    state["returns"][unique] += counts.astype(np.int32)
    for axis in range(3):
        state["position_sum"][unique, axis] += np.bincount(inverse, weights=positions[:, axis])
    ok, m = np.isfinite(depths), len(unique)
    state["depth_sum"][unique] += np.bincount(inverse[ok], weights=depths[ok], minlength=m)
    state["depth_count"][unique] += np.bincount(inverse[ok], minlength=m).astype(np.int32)


def _state(n_cells, rng):
    return {
        "log_odds": rng.normal(0, 3, n_cells).astype(np.float32),
        "returns": rng.integers(0, 5, n_cells).astype(np.int32),
        "scans": np.zeros(n_cells, np.int32),
        "last_scan": np.zeros(n_cells, np.int32),
        "position_sum": rng.normal(size=(n_cells, 3)),
        "depth_sum": rng.normal(size=n_cells),
        "depth_count": rng.integers(0, 5, n_cells).astype(np.int32),
    }


def test_fusion_gives_numpys_sums_to_the_bit():
    rng = np.random.default_rng(1)
    n_cells, n = 500, 4000
    for independent in (False, True):
        cells = rng.integers(0, n_cells, n)
        log_odds = rng.normal(0, 4, n)
        positions = rng.normal(size=(n, 3))
        depths = np.where(rng.random(n) < 0.2, np.nan, rng.normal(0, 0.01, n))
        compiled = _state(n_cells, np.random.default_rng(2))
        reference = _state(n_cells, np.random.default_rng(2))
        scratch = np.full(n_cells, -1, np.int64)
        peak = fuse_returns(
            cells, log_odds, positions, depths, independent, 6.0, 3, scratch, *compiled.values()
        )
        _numpy_fusion(cells, log_odds, positions, depths, independent, 6.0, reference)
        seen = np.unique(cells)
        before = _state(n_cells, np.random.default_rng(2))["log_odds"][seen].astype(np.float64)
        reference["scans"][seen] += 1
        reference["last_scan"][seen] = 3
        for name in compiled:
            assert np.array_equal(compiled[name], reference[name]), name
        assert np.all(scratch == -1)  # the scratch is left as it was found
        assert np.abs(compiled["log_odds"]).max() <= 6.0
        # the highest evidence a touched cell had or has (the map's test for new detections)
        assert peak == max(before.max(), compiled["log_odds"][seen].max())
