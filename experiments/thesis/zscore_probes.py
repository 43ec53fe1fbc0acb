"""Probes of the Ch. 5.1 direction (``python -m experiments.thesis.zscore_probes``).

The reproduction's Ch. 5.1 detector (the random-scan classifier, a cloud flagged when its
confidence lies more than one std below its class's training mean) ranks damaged slices as
*more* confident than normal ones. This trains that classifier as the reproduction does
(random slices of normal Simple Objects in the objects' coordinates, the same seed and data)
and scores test sets that differ in one respect at a time. Per set it prints the AUROC of the
Z-score against the normal test set (above 0.5: the thesis's direction), the accuracy, the mean
confidence and the clouds' median RMS distance from the object's centre (metres):

* ``normal``: random slices (the reproduction's normal test set);
* ``damaged``: the reproduction's damaged slices (the thesis's raised surface, with pits);
* ``paired-nominal``: slices that show damage, their points on the nominal surface (the
  reference set of the three paired rows, so only the displacement differs);
* ``paired-inward``: the same samples with :mod:`inspect_env.damage`'s inward pits;
* ``paired-raised``: the same samples on the thesis's raised surface;
* ``paired-inflated``: the same samples moved out by the crater's depth scale, no pits;
* ``paired-raised-rescaled``: ``paired-raised`` scaled about the centre to its nominal
  pair's RMS radius (the pits kept, the size change removed);
* ``normal-x{s}``: the normal slices scaled by ``s`` about the object's centre.

The paired rows are compared with ``paired-nominal``, the others with ``normal``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from detector.dataset import LABELS
from detector.evaluate import zscore_confidence
from detector.metrics import auroc
from detector.model import PointNet, PointNetConfig
from experiments.thesis.probes import PAIRED_DAMAGE, make_clouds, paired_slices
from experiments.thesis.simple_objects import THESIS_DAMAGE_DEPTH_FRACTION
from experiments.thesis.training import confidence_stats, fit_pointnet, predict_pointnet

SCALES = (1.1, 1.25, 1.5)
"""Factors of the ``normal-x{s}`` rows."""


def rms_radius(cloud: np.ndarray) -> float:
    """RMS distance (m) of a cloud's points from the object's centre (the origin)."""
    return float(np.sqrt(np.mean(np.sum(np.square(cloud, dtype=np.float64), axis=1))))


def zscores(model: PointNet, clouds: list[np.ndarray], stats: dict) -> tuple[np.ndarray, dict]:
    """Z-scores of ``clouds`` (M,) and the set's accuracy, mean confidence and median radius."""
    probs = predict_pointnet(model, clouds)[0]
    labels = np.arange(len(clouds)) % 4
    z = zscore_confidence(probs.max(1), probs.argmax(1), stats)
    figures = {
        "accuracy": float((probs.argmax(1) == labels).mean()),
        "confidence": float(probs.max(1).mean()),
        "radius": float(np.median([rms_radius(c) for c in clouds])),
    }
    return z, figures


def probe_sets(per_object: int, depth: float) -> dict[str, tuple[list[np.ndarray], str]]:
    """The probe's sets (module docstring), each with the name of the set it is compared with;
    cloud ``i`` of every set is shape ``i % 4``."""
    n = 4 * per_object
    normal = make_clouds("random", per_object, 1, 2048)
    sets: dict[str, tuple[list[np.ndarray], str]] = {
        "normal": (normal, "normal"),
        "damaged": (make_clouds("damaged", per_object, 2, 2048), "normal"),
    }
    pairs = [
        paired_slices(LABELS[i % 4], np.random.default_rng([7, i]), 2048, depth) for i in range(n)
    ]
    nominal = [p[0] for p in pairs]
    sets["paired-nominal"] = (nominal, "paired-nominal")
    for damage in PAIRED_DAMAGE:
        sets[f"paired-{damage}"] = ([p[1][damage] for p in pairs], "paired-nominal")
    sets["paired-raised-rescaled"] = (
        [moved["raised"] * (rms_radius(ref) / rms_radius(moved["raised"])) for ref, moved in pairs],
        "paired-nominal",
    )
    for s in SCALES:
        sets[f"normal-x{s}"] = ([c * np.float32(s) for c in normal], "normal")
    return sets


def report(
    model: PointNet, stats: dict, sets: dict[str, tuple[list[np.ndarray], str]]
) -> list[str]:
    """A table row per set: its Z-score AUROC against its reference set and its figures."""
    scored = {name: zscores(model, clouds, stats) for name, (clouds, _) in sets.items()}
    rows = []
    for name, (z, figures) in scored.items():
        ref = sets[name][1]
        value, against = "-", "-"
        if ref != name:
            z_ref = scored[ref][0]
            truth = np.r_[np.zeros(len(z_ref), bool), np.ones(len(z), bool)]
            value, against = f"{auroc(np.concatenate([z_ref, z]), truth):.3f}", ref
        rows.append(
            f"| {name} | {against} | {value} | {figures['accuracy']:.1%} "
            f"| {figures['confidence']:.3f} | {figures['radius']:.2f} |"
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.thesis.zscore_probes", description=__doc__
    )
    parser.add_argument("--per-object", type=int, default=60, help="training clouds per object")
    parser.add_argument("--test-per-object", type=int, default=50)
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--depth", type=float, default=THESIS_DAMAGE_DEPTH_FRACTION)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    clouds = make_clouds("random", args.per_object, args.seed, 2048)
    labels = np.arange(len(clouds)) % 4
    model = fit_pointnet(
        clouds,
        labels,
        np.ones(len(clouds), bool),
        PointNetConfig(n_points=2048, decoder=False),
        args.epochs,
        seed=args.seed,
        show_progress=False,
    )
    stats = confidence_stats(model, clouds, labels)
    print(
        "| set | compared with | Z-score AUROC | accuracy | mean confidence | median radius (m) |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for line in report(model, stats, probe_sets(args.test_per_object, args.depth)):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
