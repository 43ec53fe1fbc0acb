"""The segment threshold for the env's scoring, on validation captures (never held out)::

    python -m inspect_env capture --stations 60 --scans 12 --seed 3 --out data/val3
    python -m experiments.segment_threshold --data data/val3        # about 5 min

The checkpoint's threshold was calibrated on one resample a cloud; the env scores a segment's
chunks from the checkpoint's ``map_resamples`` resamples, gated by ``map_resample_gate``, each
return once (a chunk's context unscored), and a chunk's score is the highest of its
resamples', so the same threshold flags more normal segments. Scores every segment of
``--data`` in chunks both ways and prints, per way, the share of normal segments flagged and
the recall per tier at the checkpoint's threshold, then the threshold that flags, with the
env's scoring, the share of normal segments one resample flags (``map_segment_threshold``,
written with ``experiments/map_calibration.py apply --segment-threshold``).
"""

from __future__ import annotations

import argparse

import numpy as np

import detector
from detector.dataset import TIERS, Dataset
from detector.evaluate import score_dataset
from detector.metrics import threshold_at_fpr
from inspect_env.env.detectors import BatchDetector


def flag_rates(scores: dict[str, np.ndarray], threshold: float) -> list[str]:
    """The share of normal segments and of each tier's damaged ones above ``threshold``."""
    above = scores["score"] > threshold
    normal = ~scores["damaged"]
    parts = [f"normal flagged {above[normal].mean():6.1%} of {int(normal.sum())}"]
    for code, tier in enumerate(TIERS):
        damaged = scores["damaged"] & (scores["tier"] == code)
        if damaged.any():
            parts.append(f"{tier} recall {above[damaged].mean():6.1%} of {int(damaged.sum())}")
    return parts


def matched_threshold(one: dict[str, np.ndarray], env: dict[str, np.ndarray], threshold: float):
    """The threshold flagging as many of ``env``'s normal segments as ``threshold`` flags of
    ``one``'s."""
    fpr = float((one["score"][~one["damaged"]] > threshold).mean())
    return threshold_at_fpr(env["score"][~env["damaged"]], fpr)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, help="validation captures")
    parser.add_argument("--model", default=None, help="checkpoint (default: the shipped one)")
    args = parser.parse_args()
    model = detector.load(args.model, "cpu")
    data = Dataset(args.data)
    adapter = BatchDetector(model)  # scores and cuts chunks as the env does
    chunks = None if adapter.chunk_points is None else (adapter.chunk_points, adapter.chunk_extent)
    one = score_dataset(model.with_scoring(resamples=1, resample_gate=None), data, chunks=chunks)
    env = score_dataset(adapter.model, data, chunks=chunks, context_scores=adapter.context_scores)
    for name, scores in (("one resample", one), ("the env's scoring", env)):
        rates = flag_rates(scores, model.threshold)
        print(f"{name}, threshold {model.threshold:.4f}: " + "; ".join(rates))
    matched = matched_threshold(one, env, model.threshold)
    print(f"the env's scoring, threshold {matched:.4f}: " + "; ".join(flag_rates(env, matched)))
    print(f"map_segment_threshold: {matched!r}")


if __name__ == "__main__":
    main()
