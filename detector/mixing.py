"""Mix datasets into one training set: parts in order, clean records of each part subsampled.

Training (:func:`detector.train.train`) validates on the *last* ``val_fraction`` of a
dataset, so the part written last is the one early stopping and calibration see. A part is
``(folder, keep_clean)``: every damaged record of it is kept, each clean one with
probability ``keep_clean`` (drawn from ``np.random.default_rng([seed, part])``), so a
capture dominated by clean segments can be thinned without losing damage. Record ``source``
is the part's index; ``meta["generator"]`` lists the parts with their own generators.
The written dataset is resumable like any other (:class:`~detector.dataset.DatasetWriter`)::

    python -m detector.mixing --out data/mix data/aimed-train:1 data/survey-train:0.5
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from detector.cli import CommandParser
from detector.dataset import Dataset, DatasetWriter


def selection(dataset: Dataset, keep_clean: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``dataset`` kept: every damaged record, clean ones with ``keep_clean``."""
    damaged = np.asarray(dataset.damaged, dtype=bool)
    keep = damaged | (rng.random(len(damaged)) < keep_clean)
    return np.flatnonzero(keep)


def mix_datasets(
    out: str | Path, parts: Sequence[tuple[str | Path, float]], seed: int = 0
) -> Dataset:
    """Write (or resume) the mix of ``parts`` (folder, keep_clean) under ``out``."""
    if not parts:
        raise ValueError("mix_datasets.parts must name at least one dataset")
    for folder, keep in parts:
        if not 0.0 <= keep <= 1.0:
            raise ValueError(
                f"mix_datasets.parts: keep_clean of {folder} is {keep}; allowed [0, 1]"
            )
    opened = [Dataset(folder) for folder, _ in parts]
    chosen = [
        selection(d, keep, np.random.default_rng([seed, k]))
        for k, (d, (_, keep)) in enumerate(zip(opened, parts, strict=True))
    ]
    generator = {
        "name": "mix",
        "parts": [
            {
                "data": str(folder),
                "keep_clean": keep,
                "records": int(len(c)),
                "meta": d.meta["generator"],
            }
            for (folder, keep), d, c in zip(parts, opened, chosen, strict=True)
        ],
    }
    with DatasetWriter(
        out,
        generator=generator,
        seed=seed,
        sources=[f"part{k}:{Path(f).name}" for k, (f, _) in enumerate(parts)],
        description="mix of datasets (detector.mixing)",
    ) as writer:
        flat = [(k, int(i)) for k, c in enumerate(chosen) for i in c]
        for k, i in flat[writer.n_done :]:
            writer.append(replace(opened[k][i], source=k))
    return Dataset(out)


def _part(text: str) -> tuple[str, float]:
    folder, _, keep = text.rpartition(":")
    if not folder:
        return text, 1.0
    try:
        return folder, float(keep)
    except ValueError:
        raise argparse.ArgumentTypeError(f"part {text!r}: expected FOLDER[:KEEP_CLEAN]") from None


def main(argv: list[str] | None = None) -> int:
    parser = CommandParser(prog="python -m detector.mixing", description=__doc__.split("\n")[0])
    parser.add_argument(
        "parts", nargs="+", type=_part, help="FOLDER[:KEEP_CLEAN], last = validation"
    )
    parser.add_argument("--out", required=True, help="dataset folder (resumes if it exists)")
    parser.add_argument("--seed", type=int, default=0, help="which clean records are kept")
    args = parser.parse_args(argv)
    try:
        dataset = mix_datasets(args.out, args.parts, args.seed)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"{len(dataset)} clouds ({int(dataset.damaged.sum())} damaged) in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
