"""Could the env rescore with several resamples only where one resample looks suspicious?
Measured on the validation records of ``experiments/map_calibration.py`` (never held out)::

    python experiments/map_calibration.py record --detector runs/raw.pt --episodes 24 --resamples 1
    python experiments/map_calibration.py record --detector runs/raw.pt --episodes 24 --resamples 4
    python -m experiments.resample_gate --one raw-resamples1 --many raw-resamples4

Both records hold the same scans (``greedy`` ignores the detector), with raw point log-odds
(offset 0). Per gate, on the one-resample raw logit of a segment's highest return: the share
of segments (and of their returns) that would be rescored, and how many returns of the
segments left out the several-resample scoring makes hot (above ``cell_threshold`` after
``offset``) or strong enough for the peak rule: what gating would lose.
"""

from __future__ import annotations

import argparse

import numpy as np

from experiments.map_calibration import OUT


def segment_maxima(one, many) -> np.ndarray:
    """Per recorded segment: (highest one-resample logit, the several-resample logits of its
    returns) as rows of an object array."""
    rows = []
    for i in range(int(one["episodes"])):
        for k in range(int(one[f"e{i}_scans"])):
            lo1, lo_k = one[f"e{i}_s{k}_log_odds"], many[f"e{i}_s{k}_log_odds"]
            if len(lo1) != len(lo_k):
                raise ValueError(f"episode {i} scan {k}: the records hold different scans")
            component = one[f"e{i}_s{k}_component"]
            for c in np.unique(component):
                scored = (component == c) & (lo1 != 0)
                if scored.any():
                    rows.append((float(lo1[scored].max()), lo_k[scored]))
    return np.array(rows, dtype=object)


def report(one, many, gates, offset: float, cell_threshold: float, peak: float) -> list[str]:
    rows = segment_maxima(one, many)
    top = rows[:, 0].astype(float)
    returns = np.array([len(r) for r in rows[:, 1]])
    hot = np.array([int((r - offset > cell_threshold).sum()) for r in rows[:, 1]])
    strong = np.array([int((r - offset >= peak).sum()) for r in rows[:, 1]])
    lines = [
        f"{len(rows)} segments, {returns.sum()} returns, {hot.sum()} hot with several resamples",
        "gate | segments rescored | returns rescored | hot returns left out | peak ones left out",
    ]
    for gate in gates:
        keep = top > gate
        lines.append(
            f"{gate:5.2f} | {keep.mean():6.1%} | {returns[keep].sum() / returns.sum():6.1%} | "
            f"{hot[~keep].sum()} ({int((hot[~keep] > 0).sum())} segments) | {strong[~keep].sum()}"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--one", default="raw-resamples1", help="one-resample record's name")
    parser.add_argument("--many", default="raw-resamples4", help="several-resample record")
    parser.add_argument(
        "--gates", type=float, nargs="+", default=[-3.0, -2.0, -1.5, -1.0, 0.0], help="raw logits"
    )
    parser.add_argument("--offset", type=float, default=-2.0, help="map_log_odds_offset")
    parser.add_argument("--cell-threshold", type=float, default=1.0)
    parser.add_argument("--peak", type=float, default=3.4, help="map_peak_evidence")
    args = parser.parse_args()
    one, many = np.load(OUT / f"{args.one}.npz"), np.load(OUT / f"{args.many}.npz")
    for line in report(one, many, args.gates, args.offset, args.cell_threshold, args.peak):
        print(line)


if __name__ == "__main__":
    main()
