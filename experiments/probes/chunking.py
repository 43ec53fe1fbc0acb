"""How large the chunks a segment is scored in should be: per-return and segment figures.

The table in docs/detector-notes.md ("Scoring survey segments in chunks") comes from::

    python -m experiments.probes.chunking data/survey-train --split 0.8:1 \
        --chunks 16384:4,6144:4,4096:4,4096:2,3072:4,2048:4

(the last 20 % of the survey captures: their validation split). For each ``points:metres``
setting it scores every segment with :func:`detector.scan_scoring.score_in_chunks` and prints
the chunks scored, the per-return AUROC, the true-positive rate per return at 1e-2, 1e-3 and
1e-4 false positives, the segment AUROC and recall at 5 % false positives, and the 95th
percentile of the normal segments' scores (what the detector's 5 %-false-positive threshold
is calibrated to).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import detector
from detector.constants import MIN_POINTS
from detector.dataset import Dataset
from detector.metrics import auroc, tpr_at_fpr
from detector.scan_scoring import score_in_chunks


def report(
    det: detector.Detector, dataset, chunks: list[tuple[int, float]], batch: int = 32
) -> list[str]:
    """One printable line per ``(points, metres)`` chunk setting."""
    records = [r for r in dataset if len(r.points) >= MIN_POINTS]
    masks = np.concatenate([np.asarray(r.damage_mask, bool) for r in records])
    damaged = np.array([r.damaged for r in records])
    lines = []
    for points, extent in chunks:
        start = time.perf_counter()
        scored = []
        for k in range(0, len(records), batch):
            clouds = [r.points for r in records[k : k + batch]]
            scored += score_in_chunks(det, clouds, points, extent)
        p = np.concatenate([s.point_scores for s in scored])
        seg = np.array([s.score for s in scored])
        n_chunks = sum(len(s.chunk_scores) for s in scored)
        tprs = " / ".join(f"{tpr_at_fpr(p, masks, f):.3f}" for f in (1e-2, 1e-3, 1e-4))
        lines.append(
            f"{points} returns, {extent:g} m: {n_chunks} chunks in "
            f"{time.perf_counter() - start:.0f} s | per-return AUROC {auroc(p, masks):.4f}, "
            f"TPR at 1e-2 / 1e-3 / 1e-4 FPR {tprs} | segment AUROC {auroc(seg, damaged):.3f}, "
            f"recall at 5 % FPR {tpr_at_fpr(seg, damaged, 0.05):.3f}, normal p95 "
            f"{np.percentile(seg[~damaged], 95):.3f}"
        )
    return lines


def _chunks(text: str) -> list[tuple[int, float]]:
    out = []
    for item in text.split(","):
        points, extent = item.split(":")
        out.append((int(points), float(extent)))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("data", help="dataset folder")
    parser.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    parser.add_argument("--split", default="0:1", help="fraction range of the records, lo:hi")
    parser.add_argument("--chunks", type=_chunks, default=_chunks("16384:4,4096:4,2048:4"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    data = Dataset(args.data)
    lo, hi = (float(x) for x in args.split.split(":"))
    view = data.subset(range(int(lo * len(data)), int(hi * len(data))))
    for line in report(detector.load(args.model), view, args.chunks):
        print(line, flush=True)


if __name__ == "__main__":
    main()
