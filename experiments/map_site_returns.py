"""Which sites the evidence map finds, by how many returns the survey put on them.

Reads a ``experiments/map_calibration.py record`` (validation stations only) and replays it
under one map setting; prints, per band of returns on a site over the whole episode, the sites
and how many the map found, with the median of the most returns one scan put on them::

    python -m experiments.map_site_returns --detector pointnet-chunk2048 --offset 0 \\
        --cell-threshold 1.5 --evidence 16

(with the shipped detector's settings; offsets as in ``map_calibration.py sweep``).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from experiments.map_calibration import OUT, replay
from inspect_env.env.evidence import EvidenceConfig

BANDS = ((0, 1), (1, 10), (10, 30), (30, 100), (100, 300), (300, None))


def site_table(data, config: EvidenceConfig, evidence: float, offset: float) -> list[str]:
    """One printable line per band of :data:`BANDS` (returns on a site over its episode)."""
    total, best, found = [], [], []
    for i in range(int(data["episodes"])):
        n_sites, hits, _ = replay(data, i, config, evidence, 1.0, offset, False)
        per_scan = np.array(
            [
                np.bincount(np.maximum(data[f"e{i}_s{k}_site"], -1) + 1, minlength=n_sites + 1)
                for k in range(int(data[f"e{i}_scans"]))
            ]
        )[:, 1:]  # (scans, sites)
        total += list(per_scan.sum(axis=0))
        best += list(per_scan.max(axis=0))
        found += [s in hits for s in range(n_sites)]
    return band_lines(np.array(total), np.array(best), np.array(found))


def band_lines(total: np.ndarray, best: np.ndarray, found: np.ndarray) -> list[str]:
    """Sites by band of :data:`BANDS`: ``total`` returns on each site over its episode, the
    ``best`` single scan's and whether it was ``found``."""
    lines = [f"{len(found)} sites, {int(found.sum())} found"]
    for lo, hi in BANDS:
        band = (total >= lo) & (total < (np.inf if hi is None else hi))
        label = f"{lo}+" if hi is None else f"{lo}-{hi - 1}"
        median = f"{np.median(best[band]):.0f}" if band.any() else "-"
        lines.append(
            f"returns {label:>8}: {int(band.sum()):3d} sites, {int(found[band].sum()):3d} found, "
            f"median best scan {median}"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--detector", default="pointnet", help="record name under runs/")
    parser.add_argument("--offset", type=float, default=0.0)
    parser.add_argument("--cell-threshold", type=float, default=1.5)
    parser.add_argument("--evidence", type=float, default=16.0)
    args = parser.parse_args()
    data = np.load(OUT / f"{args.detector}.npz")
    config = replace(EvidenceConfig(), cell_threshold=args.cell_threshold)
    print("\n".join(site_table(data, config, args.evidence, args.offset)))


if __name__ == "__main__":
    main()
