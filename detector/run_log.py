"""A training run's resumable state: its RNG states as plain data, and its ``log.csv``.

A run writes each round's checkpoint first and its log row after, so a resumed run first cuts
the log back to the checkpoint's row (:func:`truncate_log`): no row lost, none repeated.
"""

from __future__ import annotations

import csv
import random
from pathlib import Path

import numpy as np
import torch


def rng_state(rng: np.random.Generator) -> dict:
    """The numpy, torch and Python RNG states, as plain data a checkpoint can hold."""
    return {
        "numpy": rng.bit_generator.state,
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
    }


def set_rng_state(state: dict, rng: np.random.Generator) -> None:
    """Restore what :func:`rng_state` saved."""
    rng.bit_generator.state = state["numpy"]
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])


def truncate_log(path: Path, last: dict) -> None:
    """Make ``log.csv`` end with the row of the checkpoint's epoch ``last``, atomically."""
    rows = []
    if path.exists():
        with path.open(newline="") as handle:
            rows = [r for r in csv.DictReader(handle) if int(r["epoch"]) < last["epoch"]]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    for row in [*rows, last]:
        append_csv(tmp, row)
    tmp.replace(path)


def append_csv(path: Path, row: dict) -> None:
    """Append ``row`` to the CSV file at ``path`` (its header first where the file is new)."""
    new = not path.exists()
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)
