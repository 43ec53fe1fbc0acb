"""Nearest-neighbour distances and the Chamfer distance between batched point clouds.

Memory: the neighbour search runs in chunks of ``chunk`` query points, so the largest temporary
is one ``(B, chunk, M)`` block of distances (``B * chunk * M * itemsize`` bytes), never the full
``(B, N, M)`` matrix. By default ``chunk`` is picked so that block fits ``memory_budget`` bytes
(16 MiB on CPU, see :data:`CPU_MEMORY_BUDGET`; 64 MiB on accelerators). The search runs
without autograd; the distances are then recomputed from the chosen neighbours, so the autograd
graph holds only ``(B, N, 3)`` tensors whatever the cloud sizes.

Chamfer convention (thesis eq. 21, summed over the two directions, not averaged)::

    CD(A, B) = 1/|A| sum_{x in A} min_{y in B} ||x - y|| + 1/|B| sum_{y in B} min_{x in A} ||y - x||

``squared=True`` uses ``||x - y||**2`` instead of ``||x - y||``; ``reduction="sum"`` drops the
``1/|A|`` and ``1/|B|`` factors. Distances are in the clouds' units (metres, or unit-size units
for normalised clouds).
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

CPU_MEMORY_BUDGET = 16 * 2**20
"""Default bytes for one ``(B, chunk, M)`` distance block on CPU.

Measured on 2 Xeon cores, Chamfer of B=2, N=M=8192 (2 threads / 1 thread, idle machine):
1 MiB 116 / 212 ms, 4 MiB 115 / 271 ms, 16 MiB 129 / 358 ms, 64 MiB 412 / 687 ms. With the two
cores shared with another busy process, 2 threads took 11.8 s at 1 MiB, 1.1 s at 4 MiB and
0.14 s at 16 MiB (each chunk's parallel regions wait for a descheduled thread), so 16 MiB is the
robust choice."""

ACCELERATOR_MEMORY_BUDGET = 64 * 2**20
"""Default bytes for one distance block on other devices (fewer, larger kernels)."""


def default_memory_budget(device: torch.device | str) -> int:
    """Default distance-block budget in bytes for ``device`` (CPU: 16 MiB, else 64 MiB)."""
    return CPU_MEMORY_BUDGET if torch.device(device).type == "cpu" else ACCELERATOR_MEMORY_BUDGET


Reduction = Literal["mean", "sum"]


def auto_chunk(batch: int, m: int, *, itemsize: int, memory_budget: int) -> int:
    """Query points per chunk so that one ``(batch, chunk, m)`` block fits ``memory_budget``.

    Parameters
    ----------
    batch, m : int
        Batch size and number of reference points.
    itemsize : int
        Bytes per element (4 for float32).
    memory_budget : int
        Bytes allowed for the block.

    Returns
    -------
    int
        ``max(1, memory_budget // (batch * m * itemsize))``.
    """
    if memory_budget < 1:
        raise ValueError(f"memory_budget must be a positive number of bytes, got {memory_budget!r}")
    return max(1, memory_budget // max(1, batch * m * itemsize))


def _check_cloud(x: Tensor, name: str) -> None:
    if not isinstance(x, Tensor) or x.ndim != 3 or x.shape[-1] != 3:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a (B, N, 3) tensor, got {shape}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {x.dtype}")


def _check_mask(mask: Tensor | None, cloud: Tensor, name: str) -> None:
    if mask is None:
        return
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool or mask.shape != cloud.shape[:2]:
        got = (tuple(mask.shape), mask.dtype) if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(
            f"{name} must be a bool tensor of shape {tuple(cloud.shape[:2])}, got {got}"
        )


def _nearest(
    a: Tensor,
    b: Tensor,
    b_mask: Tensor | None,
    chunk: int | None,
    memory_budget: int | None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Differences ``a - nn_b(a)`` (B, N, 3), indices (B, N) and ``b`` has-valid flags (B,)."""
    _check_cloud(a, "a")
    _check_cloud(b, "b")
    _check_mask(b_mask, b, "b_mask")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"a and b need the same batch size, got {a.shape[0]} and {b.shape[0]}")
    if a.dtype != b.dtype or a.device != b.device:
        raise ValueError(
            f"a and b need the same dtype and device, got {a.dtype}/{a.device} and "
            f"{b.dtype}/{b.device}"
        )
    batch, n, _ = a.shape
    m = b.shape[1]
    if m == 0:
        raise ValueError("b must hold at least one point per cloud (M >= 1)")
    if memory_budget is None:
        memory_budget = default_memory_budget(a.device)
    if chunk is None:
        chunk = auto_chunk(batch, m, itemsize=a.element_size(), memory_budget=memory_budget)
    elif isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be a positive int or None, got {chunk!r}")

    with torch.no_grad():
        a_d, b_d = a.detach(), b.detach()
        # Centre on b's centroid: the expansion below loses precision far from the origin.
        if b_mask is None:
            has_valid = torch.ones(batch, dtype=torch.bool, device=a.device)
            shift = b_d.mean(1, keepdim=True)
        else:
            count = b_mask.sum(1)
            has_valid = count > 0
            weights = b_mask.unsqueeze(-1).to(b_d.dtype)
            shift = (b_d * weights).sum(1, keepdim=True) / count.clamp_min(1)[:, None, None]
        a_c, b_c = a_d - shift, b_d - shift
        # argmin_j |a_i - b_j|^2 = argmin_j (|b_j|^2 - 2 a_i . b_j): |a_i|^2 is constant per row.
        bb = b_c.square().sum(-1)
        if b_mask is not None:
            bb = bb.masked_fill(~b_mask, float("inf"))
        bb = bb.unsqueeze(1)  # (B, 1, M)
        bt = b_c.transpose(1, 2)  # (B, 3, M)
        index = torch.empty(batch, n, dtype=torch.long, device=a.device)
        for start in range(0, n, chunk):
            block = torch.baddbmm(bb, a_c[:, start : start + chunk], bt, alpha=-2.0)
            index[:, start : start + chunk] = block.min(
                -1
            ).indices  # min() is ~2x faster than argmin()
            del block

    neighbours = b.gather(1, index.unsqueeze(-1).expand(-1, -1, 3))
    return a - neighbours, index, has_valid


def nearest_sq_dist(
    a: Tensor,
    b: Tensor,
    *,
    b_mask: Tensor | None = None,
    chunk: int | None = None,
    memory_budget: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Squared distance from every point of ``a`` to its nearest neighbour in ``b``.

    Parameters
    ----------
    a : Tensor
        Query clouds, (B, N, 3) float.
    b : Tensor
        Reference clouds, (B, M, 3), same dtype and device as ``a``.
    b_mask : Tensor, optional
        (B, M) bool, True for valid points of ``b``; invalid (padding) points are never chosen.
    chunk : int, optional
        Query points per search chunk; peak extra memory is ``B * chunk * M * itemsize`` bytes.
        Default: the largest chunk whose block fits ``memory_budget``.
    memory_budget : int, optional
        Bytes for one distance block when ``chunk`` is None; default
        :func:`default_memory_budget` of the device (16 MiB on CPU, 64 MiB elsewhere).

    Returns
    -------
    dist_sq : Tensor
        (B, N) squared distances, differentiable w.r.t. ``a`` and ``b``; ``inf`` for clouds
        whose ``b_mask`` row is all False.
    index : Tensor
        (B, N) int64 index into ``b`` of each nearest neighbour (0 where ``dist_sq`` is inf).
    """
    diff, index, has_valid = _nearest(a, b, b_mask, chunk, memory_budget)
    dist_sq = diff.square().sum(-1)
    if b_mask is not None:
        dist_sq = torch.where(has_valid[:, None], dist_sq, float("inf"))
    return dist_sq, index


def _reduce(d: Tensor, mask: Tensor | None, reduction: Reduction) -> Tensor:
    if mask is not None:
        d = torch.where(mask, d, 0.0)
    total = d.sum(1)
    if reduction == "sum":
        return total
    count = d.new_full((d.shape[0],), d.shape[1]) if mask is None else mask.sum(1).to(d.dtype)
    return total / count


def chamfer_distance(
    a: Tensor,
    b: Tensor,
    *,
    squared: bool = False,
    reduction: Reduction = "mean",
    a_mask: Tensor | None = None,
    b_mask: Tensor | None = None,
    chunk: int | None = None,
    memory_budget: int | None = None,
) -> Tensor:
    """Symmetric Chamfer distance per cloud pair (thesis eq. 21: the two directions summed).

    ``mean_{x in a} min_{y in b} d(x, y) + mean_{y in b} min_{x in a} d(y, x)`` with
    ``d = ||x - y||`` (``squared=False``) or ``||x - y||**2`` (``squared=True``).

    Parameters
    ----------
    a, b : Tensor
        (B, N, 3) and (B, M, 3) clouds of the same dtype and device; N and M may differ.
    squared : bool
        Use squared distances (smooth everywhere) instead of distances.
    reduction : {"mean", "sum"}
        How each direction is reduced over its points; the two directions are then added.
    a_mask, b_mask : Tensor, optional
        (B, N) / (B, M) bool, True for valid points; invalid (padding) points are neither
        queried nor matched. Every cloud needs at least one valid point.
    chunk, memory_budget
        Search chunking, as in :func:`nearest_sq_dist`.

    Returns
    -------
    Tensor
        (B,) Chamfer distances, in the clouds' units (squared units if ``squared``).
        Gradients are finite everywhere, also where points coincide (the gradient of a zero
        distance is taken as 0).
    """
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
    _check_mask(a_mask, a, "a_mask")
    for mask, name in ((a_mask, "a_mask"), (b_mask, "b_mask")):
        if mask is not None and not bool(mask.any(1).all()):
            raise ValueError(f"{name}: every cloud needs at least one valid point")
    diff_ab, _, _ = _nearest(a, b, b_mask, chunk, memory_budget)
    diff_ba, _, _ = _nearest(b, a, a_mask, chunk, memory_budget)
    if squared:
        d_ab, d_ba = diff_ab.square().sum(-1), diff_ba.square().sum(-1)
    else:
        # vector_norm's backward is 0 (not NaN) at a zero vector, unlike sqrt(sum(x**2)).
        d_ab = torch.linalg.vector_norm(diff_ab, dim=-1)
        d_ba = torch.linalg.vector_norm(diff_ba, dim=-1)
    return _reduce(d_ab, a_mask, reduction) + _reduce(d_ba, b_mask, reduction)
