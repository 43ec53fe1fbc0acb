"""Exploration gains over sparse viewpoint rows, summed to numpy's bits.

``infogain``'s exploration term sums, for each viewpoint ``k``, ``min(1, r + V[k]) - r`` over
every surface sample (``max(0, V[k] - r)`` with greedy's resolution model): ``V`` (viewpoints x
samples) is mostly zeros (a view sees a few per cent of a station), and a zero entry adds
exactly ``+0`` (``r`` lies in [0, 1]). :func:`explore_gains` visits only the
nonzero entries (:class:`SparseRows`) yet adds them in the tree numpy's pairwise summation
uses for a dense row (``numpy/_core/src/umath/loops_utils.h.src``: halves cut at a multiple of
8 down to blocks of at most 128, each block summed in 8 interleaved partial sums, its last
``n % 8`` items after them), so the result is the dense ``.sum(axis=1)`` to the bit, about 6x
sooner on a station's 96 x 17,638 table.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from detector.compiled import jit

BLOCK = 128
"""numpy's pairwise-summation block (``PW_BLOCKSIZE``)."""


@dataclass(frozen=True)
class SparseRows:
    """The nonzero entries of a (K, S) float64 table, row by row (compressed sparse rows)."""

    indptr: np.ndarray
    """(K + 1,) row ``k``'s entries are ``indices[indptr[k]:indptr[k + 1]]``."""
    indices: np.ndarray
    """Column of each entry, increasing within a row."""
    values: np.ndarray
    n_columns: int

    @classmethod
    def of(cls, table: np.ndarray) -> SparseRows:
        """The nonzero entries of ``table`` (K, S)."""
        table = np.asarray(table, np.float64)
        rows, cols = np.nonzero(table)
        counts = np.bincount(rows, minlength=table.shape[0])
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return cls(indptr, cols.astype(np.int64), table[rows, cols], table.shape[1])


@functools.lru_cache(maxsize=16)
def pairwise_plan(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """numpy's pairwise-summation tree of ``n`` items: its leaf blocks' starts and sizes, in
    order, and a post-order program over them (a leaf's index, or -1: add the last two)."""
    starts: list[int] = []
    sizes: list[int] = []
    program: list[int] = []
    pending = [(0, n, False)]  # (start, size, children done), depth first, left to right
    while pending:
        start, size, done = pending.pop()
        if size <= BLOCK:
            program.append(len(starts))
            starts.append(start)
            sizes.append(size)
        elif done:
            program.append(-1)
        else:
            half = size // 2
            half -= half % 8
            pending += [(start, size, True), (start + half, size - half, False)]
            pending.append((start, half, False))
    return (
        np.array(starts, np.int64),
        np.array(sizes, np.int64),
        np.array(program, np.int64),
    )


def explore_gains(rows: SparseRows, resolved: np.ndarray, best_view: bool = False) -> np.ndarray:
    """(K,) ``(np.minimum(1, resolved + V) - resolved).sum(axis=1)`` of the table ``V`` whose
    nonzero entries are ``rows``, to the bit; ``resolved`` (S,) in [0, 1]. ``best_view``:
    ``np.maximum(0, V - resolved).sum(axis=1)`` instead (only the best view of a sample counts)."""
    resolved = np.ascontiguousarray(resolved, np.float64)
    if resolved.shape != (rows.n_columns,):
        raise ValueError(f"resolved must be ({rows.n_columns},), got {resolved.shape}")
    starts, sizes, program = pairwise_plan(rows.n_columns)
    return _explore_gains(
        rows.indptr, rows.indices, rows.values, resolved, starts, sizes, program, best_view
    )


@jit(inline="always")
def _gain(view, resolved, best_view):  # pragma: no cover
    if best_view:
        return max(0.0, view - resolved)
    return min(1.0, resolved + view) - resolved


@jit
def _explore_gains(
    indptr, indices, values, resolved, starts, sizes, program, best_view
):  # pragma: no cover
    n_rows, n_leaves = indptr.size - 1, starts.size
    out = np.empty(n_rows)
    leaf = np.empty(n_leaves)
    stack = np.empty(n_leaves)
    partial = np.zeros(8)
    for k in range(n_rows):
        p, end = indptr[k], indptr[k + 1]
        for b in range(n_leaves):
            start, size = starts[b], sizes[b]
            total = 0.0
            if p < end and indices[p] < start + size:
                if size >= 8:  # 8 interleaved partial sums, then the last size % 8 items
                    interleaved = start + size - size % 8
                    for j in range(8):
                        partial[j] = 0.0
                    while p < end and indices[p] < interleaved:
                        s = indices[p]
                        partial[(s - start) & 7] += _gain(values[p], resolved[s], best_view)
                        p += 1
                    total = ((partial[0] + partial[1]) + (partial[2] + partial[3])) + (
                        (partial[4] + partial[5]) + (partial[6] + partial[7])
                    )
                while p < end and indices[p] < start + size:
                    s = indices[p]
                    total += _gain(values[p], resolved[s], best_view)
                    p += 1
            leaf[b] = total
        top = 0
        for op in program:
            if op >= 0:
                stack[top] = leaf[op]
                top += 1
            else:
                stack[top - 2] = stack[top - 2] + stack[top - 1]
                top -= 1
        out[k] = stack[0] if n_leaves else 0.0
    return out
