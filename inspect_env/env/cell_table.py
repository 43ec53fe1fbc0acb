"""The evidence map's cell index and its fusion of one scan, as compiled kernels.

:class:`CellTable` maps a cell's key (component and voxel, non-negative int64) to its index
in the map's arrays: an open-addressing hash table (linear probing, at most half full), so a
scan's ten thousand lookups cost one pass instead of a sort and two binary searches.
:func:`fuse_returns` adds one scan's returns to the cells they fall in, in one pass, summing
in the order of the returns as ``np.bincount`` does (the same bits as the numpy code it
replaces, ``docs/dev/compiled-kernels.md``).
"""

from __future__ import annotations

import numpy as np

from detector.compiled import jit

_EMPTY = -1
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: the high bits of key * 2^64/phi


class CellTable:
    """Cell keys (non-negative int64) -> cell indices."""

    INITIAL_SLOTS = 1 << 17

    def __init__(self) -> None:
        self._slots = _empty_slots(self.INITIAL_SLOTS)  # (key, cell) per slot, one cache line
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """(N,) the cell of each key, -1 where it has none."""
        out = np.empty(len(keys), np.int64)
        _lookup(self._slots, _shift(len(self._slots)), keys, out)
        return out

    def insert(self, keys: np.ndarray, cells: np.ndarray) -> None:
        """Add distinct ``keys`` that are not in the table, with their ``cells``."""
        needed = 2 * (self._size + len(keys))
        if needed > len(self._slots):
            slots = len(self._slots)
            while slots < needed:
                slots *= 2
            kept = self._slots[self._slots[:, 0] != _EMPTY]
            self._slots = _empty_slots(slots)
            _insert(self._slots, _shift(slots), kept[:, 0], kept[:, 1])
        _insert(self._slots, _shift(len(self._slots)), keys, cells)
        self._size += len(keys)


def _empty_slots(n: int) -> np.ndarray:
    slots = np.zeros((n, 2), np.int64)
    slots[:, 0] = _EMPTY
    return slots


def _shift(slots: int) -> int:
    """The right shift that leaves a hash of ``log2(slots)`` bits."""
    return 64 - (slots.bit_length() - 1)


@jit(inline="always")
def _slot(key, shift):  # pragma: no cover
    return np.int64((np.uint64(key) * _GOLDEN) >> np.uint64(shift))


@jit
def _lookup(slots, shift, keys, out):  # pragma: no cover
    mask = len(slots) - 1
    for i in range(len(keys)):
        s = _slot(keys[i], shift)
        out[i] = _EMPTY
        while slots[s, 0] != _EMPTY:
            if slots[s, 0] == keys[i]:
                out[i] = slots[s, 1]
                break
            s = (s + 1) & mask


@jit
def _insert(slots, shift, keys, cells):  # pragma: no cover
    mask = len(slots) - 1
    for i in range(len(keys)):
        s = _slot(keys[i], shift)
        while slots[s, 0] != _EMPTY:
            s = (s + 1) & mask
        slots[s, 0] = keys[i]
        slots[s, 1] = cells[i]


@jit
def fuse_returns(
    cells,
    log_odds,
    positions,
    depths,
    independent,
    clamp,
    scan,
    scratch,
    cell_log_odds,
    cell_returns,
    cell_scans,
    cell_last_scan,
    cell_position_sum,
    cell_depth_sum,
    cell_depth_count,
):  # pragma: no cover
    """Add one scan's returns (their ``cells`` (N,), float64 ``log_odds`` (N,), ``positions``
    (N, 3) and ``depths`` (N,), NaN where none; ``depths`` of length 0 where the detector
    gives none) to the map's per-cell arrays; returns the highest evidence any touched cell
    had before or has after (-inf for no returns).

    A cell's observation is the sum of its returns' log-odds (``independent``) or their mean,
    added to its evidence in float64 and kept within ``±clamp``; ``scan`` is the scan's number.
    ``scratch`` (one entry per cell of the map, all -1) is left all -1 again.
    """
    n = len(cells)
    has_depths = len(depths) > 0
    touched = np.empty(n, np.int64)
    count = np.zeros(n, np.int64)
    lo_sum, depth_sum = np.zeros(n), np.zeros(n)
    depth_count = np.zeros(n, np.int64)
    position_sum = np.zeros((n, 3))
    m = 0
    peak = -np.inf
    for i in range(n):
        c = cells[i]
        k = scratch[c]
        if k < 0:
            k = m
            scratch[c] = k
            touched[k] = c
            m += 1
        lo_sum[k] += log_odds[i]
        count[k] += 1
        for a in range(3):
            position_sum[k, a] += positions[i, a]
        if has_depths and np.isfinite(depths[i]):
            depth_sum[k] += depths[i]
            depth_count[k] += 1
    for k in range(m):
        c = touched[k]
        scratch[c] = -1
        lo = lo_sum[k] if independent else lo_sum[k] / count[k]
        before = np.float64(cell_log_odds[c])
        cell_log_odds[c] = min(max(before + lo, -clamp), clamp)
        peak = max(peak, before, np.float64(cell_log_odds[c]))
        cell_returns[c] += count[k]
        cell_scans[c] += 1
        cell_last_scan[c] = scan
        for a in range(3):
            cell_position_sum[c, a] += position_sum[k, a]
        if has_depths:
            cell_depth_sum[c] += depth_sum[k]
            cell_depth_count[c] += depth_count[k]
    return peak
