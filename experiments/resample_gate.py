"""What the resample gate (``ScoringConfig.resample_gate``, the checkpoint's
``map_resample_gate``) changes in the map's input, from the validation records of
``experiments/map_calibration.py`` (never held out)::

    python experiments/map_calibration.py record --detector runs/raw.pt --episodes 24 --resamples 1
    python experiments/map_calibration.py record --detector runs/raw.pt --episodes 24 --resamples 4
    python experiments/map_calibration.py apply --detector runs/raw.pt --out runs/raw-gate-2.pt \\
        --resample-gate=-2
    python experiments/map_calibration.py record --detector runs/raw-gate-2.pt --episodes 24 \\
        --resamples 4
    python -m experiments.resample_gate --gated raw-gate-2-resamples4

Every record holds the same scans (``greedy`` ignores the detector) with raw point log-odds
(offset 0). Per gated record: the share of the scored returns whose chunk got the other
resamples, and the returns the ungated scoring makes hot (above ``cell_threshold`` after
``offset``) or strong enough for the peak rule that the gated one does not (lost), or the
other way round (added).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping

import numpy as np

from experiments.map_calibration import OUT

RESCORED_TOLERANCE = 1e-4
"""A return whose gated log-odds differ from one resample's by more than this was rescored."""


def returns_log_odds(record: Mapping[str, np.ndarray]) -> np.ndarray:
    """Every recorded return's log-odds, scans in order."""
    return np.concatenate(
        [
            record[f"e{i}_s{k}_log_odds"]
            for i in range(int(record["episodes"]))
            for k in range(int(record[f"e{i}_scans"]))
        ]
    )


def report(
    one: Mapping[str, np.ndarray],
    many: Mapping[str, np.ndarray],
    gated: Mapping[str, Mapping[str, np.ndarray]],
    offset: float,
    cell_threshold: float,
    peak: float,
) -> list[str]:
    """Lines comparing each gated record with the one-resample and the ungated record."""
    lo1, lo_many = returns_log_odds(one), returns_log_odds(many)
    if len(lo1) != len(lo_many):
        raise ValueError("the one-resample and the ungated records hold different scans")
    scored = lo1 != 0  # returns of segments too small to score are recorded as 0
    hot, strong = lo_many - offset > cell_threshold, lo_many - offset >= peak
    lines = [
        f"{int(scored.sum())} scored returns, {int((hot & scored).sum())} hot and "
        f"{int((strong & scored).sum())} at the peak with every resample",
        "record | returns rescored | hot lost | hot added | peak lost | peak added",
    ]
    for name, record in gated.items():
        lo = returns_log_odds(record)
        if len(lo) != len(lo1):
            raise ValueError(f"{name}: the record holds other scans")
        rescored = np.abs(lo - lo1) > RESCORED_TOLERANCE
        gated_hot, gated_strong = lo - offset > cell_threshold, lo - offset >= peak
        counts = [
            int((a & ~b & scored).sum())
            for a, b in ((hot, gated_hot), (gated_hot, hot), (strong, gated_strong))
        ]
        counts.append(int((gated_strong & ~strong & scored).sum()))
        lines.append(
            f"{name} | {rescored[scored].mean():6.1%} | " + " | ".join(str(c) for c in counts)
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--one", default="raw", help="one-resample record's name")
    parser.add_argument("--many", default="raw-resamples4", help="ungated several-resample record")
    parser.add_argument("--gated", nargs="+", required=True, help="gated records' names")
    parser.add_argument("--offset", type=float, default=-2.0, help="map_log_odds_offset")
    parser.add_argument("--cell-threshold", type=float, default=1.0)
    parser.add_argument("--peak", type=float, default=3.4, help="map_peak_evidence")
    args = parser.parse_args()
    gated = {name: _load(name) for name in args.gated}
    one, many = _load(args.one), _load(args.many)
    for line in report(one, many, gated, args.offset, args.cell_threshold, args.peak):
        print(line)


def _load(name: str) -> dict[str, np.ndarray]:
    """A record's arrays, each decompressed once (``np.load``'s lazy file would do it at
    every access)."""
    return dict(np.load(OUT / f"{name}.npz"))


if __name__ == "__main__":
    main()
