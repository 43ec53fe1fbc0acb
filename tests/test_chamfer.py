"""Nearest-neighbour search and Chamfer distance: k-d tree reference, chunking, memory, masks."""

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from detector import chamfer
from detector.chamfer import auto_chunk, chamfer_distance, nearest_sq_dist

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _clouds(seed: int, b: int, n: int, m: int, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(b, n, 3, generator=g, dtype=torch.float64) * 2 - 1
    c = torch.rand(b, m, 3, generator=g, dtype=torch.float64) * 2 - 1
    return a.to(dtype), c.to(dtype)


def _kd_reference(a: torch.Tensor, b: torch.Tensor):
    """Per-cloud distances and indices a -> b from scipy's cKDTree, float64."""
    out = [
        cKDTree(bi.double().numpy()).query(ai.double().numpy()) for ai, bi in zip(a, b, strict=True)
    ]
    return np.stack([d for d, _ in out]), np.stack([i for _, i in out])


def test_nearest_matches_kdtree_both_directions():
    a, b = _clouds(0, 3, 500, 700)
    for x, y in ((a, b), (b, a)):
        d2, idx = nearest_sq_dist(x, y)
        ref_d, ref_i = _kd_reference(x, y)
        assert d2.shape == idx.shape == x.shape[:2]
        assert idx.dtype == torch.int64
        np.testing.assert_allclose(d2.numpy(), ref_d**2, rtol=1e-5, atol=1e-7)
        assert (idx.numpy() == ref_i).mean() > 0.999  # only float32 near-ties may differ


@pytest.mark.parametrize("squared", [False, True])
@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_chamfer_matches_kdtree(squared, reduction):
    a, b = _clouds(1, 3, 500, 700)
    d_ab, _ = _kd_reference(a, b)
    d_ba, _ = _kd_reference(b, a)
    if squared:
        d_ab, d_ba = d_ab**2, d_ba**2
    reduce = np.mean if reduction == "mean" else np.sum
    expected = reduce(d_ab, axis=1) + reduce(d_ba, axis=1)  # eq. 21: the two directions summed
    got = chamfer_distance(a, b, squared=squared, reduction=reduction)
    assert got.shape == (3,)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5)


def test_chamfer_is_symmetric_and_zero_on_identical_clouds():
    a, b = _clouds(2, 2, 64, 80)
    torch.testing.assert_close(chamfer_distance(a, b), chamfer_distance(b, a))
    assert torch.all(chamfer_distance(a, a) == 0)
    assert torch.all(chamfer_distance(a, a, squared=True) == 0)


@pytest.mark.parametrize("chunk", [1, 7, 128, 500])
def test_chunked_equals_unchunked(chunk):
    a, b = _clouds(3, 3, 500, 700)
    d_full, i_full = nearest_sq_dist(a, b, chunk=500)
    d, i = nearest_sq_dist(a, b, chunk=chunk)
    assert torch.equal(d, d_full)
    assert torch.equal(i, i_full)


def test_auto_chunk_fits_budget():
    assert auto_chunk(2, 8192, itemsize=4, memory_budget=2**20) == 16
    assert auto_chunk(64, 10**6, itemsize=4, memory_budget=2**20) == 1  # never below one
    for batch, m in ((1, 10), (3, 700), (32, 2048)):
        c = auto_chunk(batch, m, itemsize=4, memory_budget=2**22)
        assert batch * c * m * 4 <= 2**22 or c == 1
    with pytest.raises(ValueError, match="memory_budget"):
        auto_chunk(1, 1, itemsize=4, memory_budget=0)


def test_large_clouds_stay_within_the_memory_bound(monkeypatch):
    """B=2, N=M=8192: the full matrix would be 512 MiB; each block must stay at 1 MiB."""
    largest = []
    real_baddbmm = torch.baddbmm

    def spy(*args, **kwargs):
        out = real_baddbmm(*args, **kwargs)
        largest.append(out.numel() * out.element_size())
        return out

    monkeypatch.setattr(chamfer.torch, "baddbmm", spy)
    a, b = _clouds(4, 2, 8192, 8192)
    a.requires_grad_(True)
    cd = chamfer_distance(a, b, memory_budget=2**20)
    monkeypatch.undo()
    assert max(largest) <= 2**20
    assert len(largest) == 2 * 8192 // 16  # both directions, chunks of 16 query points
    d_ab, _ = _kd_reference(a.detach(), b)
    d_ba, _ = _kd_reference(b, a.detach())
    np.testing.assert_allclose(cd.detach().numpy(), d_ab.mean(1) + d_ba.mean(1), rtol=1e-5)
    cd.sum().backward()  # the graph holds (B, N, 3) tensors only
    assert torch.isfinite(a.grad).all()


@pytest.mark.parametrize("squared", [False, True])
def test_gradients_are_finite_on_identical_clouds(squared):
    a, _ = _clouds(5, 2, 100, 1)
    x = a.clone().requires_grad_(True)
    y = a.clone().requires_grad_(True)
    chamfer_distance(x, y, squared=squared).sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(y.grad).all()
    # Duplicate points inside one cloud too.
    z = torch.cat([a, a], 1).requires_grad_(True)
    chamfer_distance(z, a, squared=squared).sum().backward()
    assert torch.isfinite(z.grad).all()


@pytest.mark.parametrize("squared", [False, True])
def test_gradients_match_finite_differences(squared):
    a, b = _clouds(6, 2, 6, 5, dtype=torch.float64)
    a.requires_grad_(True)
    b.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda x, y: chamfer_distance(x, y, squared=squared), (a, b), eps=1e-6, atol=1e-5
    )


def test_masks_ignore_padding():
    a, b = _clouds(7, 2, 50, 60)
    # Cloud 0 is whole; cloud 1 keeps 30 of a's and 45 of b's points, the rest is wild padding.
    a_mask = torch.ones(2, 50, dtype=torch.bool)
    b_mask = torch.ones(2, 60, dtype=torch.bool)
    a_mask[1, 30:] = False
    b_mask[1, 45:] = False
    a_pad, b_pad = a.clone(), b.clone()
    a_pad[1, 30:] = 1e3
    b_pad[1, 45:] = -1e3
    a_pad.requires_grad_(True)
    for squared in (False, True):
        for reduction in ("mean", "sum"):
            got = chamfer_distance(
                a_pad, b_pad, a_mask=a_mask, b_mask=b_mask, squared=squared, reduction=reduction
            )
            kw = {"squared": squared, "reduction": reduction}
            ref0 = chamfer_distance(a[:1], b[:1], **kw)
            ref1 = chamfer_distance(a[1:, :30], b[1:, :45], **kw)
            torch.testing.assert_close(got, torch.cat([ref0, ref1]))
    got.sum().backward()
    assert torch.all(a_pad.grad[1, 30:] == 0)
    d2, idx = nearest_sq_dist(a, b_pad, b_mask=b_mask)
    assert torch.all(idx[1] < 45)
    none_valid = torch.zeros(2, 60, dtype=torch.bool)
    none_valid[0] = True
    d2, _ = nearest_sq_dist(a, b, b_mask=none_valid)
    assert torch.isinf(d2[1]).all() and torch.isfinite(d2[0]).all()


def test_float64_and_different_sizes():
    a, b = _clouds(8, 1, 10, 1000, dtype=torch.float64)
    d2, _ = nearest_sq_dist(a, b)
    assert d2.dtype == torch.float64
    np.testing.assert_allclose(d2.numpy(), _kd_reference(a, b)[0] ** 2, rtol=1e-10)


def test_bad_input_raises_clear_errors():
    a, b = _clouds(9, 2, 10, 12)
    with pytest.raises(ValueError, match=r"a must be a \(B, N, 3\)"):
        nearest_sq_dist(a[..., :2], b)
    with pytest.raises(ValueError, match="same batch size"):
        nearest_sq_dist(a, b[:1])
    with pytest.raises(ValueError, match="same dtype"):
        nearest_sq_dist(a, b.double())
    with pytest.raises(ValueError, match="at least one point"):
        nearest_sq_dist(a, b[:, :0])
    with pytest.raises(ValueError, match="chunk"):
        nearest_sq_dist(a, b, chunk=0)
    with pytest.raises(ValueError, match="reduction"):
        chamfer_distance(a, b, reduction="max")
    with pytest.raises(ValueError, match="b_mask must be a bool tensor"):
        chamfer_distance(a, b, b_mask=torch.ones(2, 11, dtype=torch.bool))
    with pytest.raises(ValueError, match="a_mask: every cloud needs at least one valid point"):
        chamfer_distance(a, b, a_mask=torch.zeros(2, 10, dtype=torch.bool))
