"""The shape head on fixed validation rows: which descriptors, and how much training data.

The validation rows are the last ``val_fraction`` of each ``--base`` dataset (what
``python -m detector train-classifier`` holds out when given only those), so every row of the
table is scored on the same segments. Each row trains heads (``train_shape_head``, the
shipped recipe; one per seed) on the base datasets' training rows plus every segment of the
``--extra`` groups so far, with the first ``n`` descriptors of ``detector.descriptors.NAMES``
(46: the set before the field-of-view cuts), and prints the validation accuracy and that of
the segments showing a single flat face; ``--members K`` trains each head as an ensemble of
``K`` MLPs (1 by default, the heads these figures were first measured with). The model
card's and ``docs/detector-notes.md``'s validation figures for the field-of-view cuts and the
added captures::

    python -m experiments.probes.shape_head --base data/aimed-train,data/survey-train \\
        --extra data/aimed-train2,data/survey-train2 --extra data/aimed-train3,data/survey-train3 \\
        --descriptors 46,50 --seeds 0,1,2

Features are computed once per dataset with the shipped detector (its PointNet's global
feature is computed too but unused: descriptors alone is the shipped choice).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

import detector
from detector.dataset import Dataset
from detector.descriptors import NAMES
from detector.shape_head import ShapeHeadConfig
from detector.train_classifier import (
    ClassifierTrainConfig,
    Features,
    dataset_features,
    head_report,
    tail_split,
    train_shape_head,
)

FLAT = 0.95
"""A segment shows a single flat face when its planar share and largest face share pass this."""


def flat_faces(descriptors: np.ndarray) -> np.ndarray:
    """(n,) whether each segment (descriptor rows) shows a single flat face."""
    planar = descriptors[:, NAMES.index("planar_share")]
    face = descriptors[:, NAMES.index("face_share_0")]
    return (planar > FLAT) & (face > FLAT)


def report(
    base: list[Features],
    extra: list[list[Features]],
    n_descriptors: list[int],
    seeds: list[int],
    config: ClassifierTrainConfig | None = None,
) -> list[str]:
    """Table rows: per descriptor count and extra groups so far, validation accuracy by seed
    (a head of ``config.head.members`` MLPs per seed, from seeds ``seed`` on)."""
    config = config or ClassifierTrainConfig()
    train_rows, val_rows = tail_split([len(f.labels) for f in base], config.val_fraction)
    groups = [Features.concat(g) for g in extra]
    features = Features.concat([*base, *groups])
    flat = flat_faces(features.descriptors[val_rows])
    lines = []
    for n in n_descriptors:
        rows, offset = train_rows, sum(len(f.labels) for f in base)
        for k in range(len(groups) + 1):
            if k:
                added = np.arange(offset, offset + len(groups[k - 1].labels))
                rows, offset = np.concatenate([rows, added]), offset + len(added)
            head = replace(config.head, n_descriptors=n)
            accuracy, on_flat = [], []
            for seed in seeds:
                trained = train_shape_head(features, rows, replace(config, seed=seed, head=head))
                accuracy.append(head_report(trained, features, val_rows)["accuracy"])
                on_flat.append(head_report(trained, features, val_rows[flat])["accuracy"])
            lines.append(
                f"| {n} | {k} | {len(rows)} | {', '.join(f'{a:.4f}' for a in accuracy)} "
                f"| {np.mean(accuracy):.4f} | {np.mean(on_flat):.4f} |"
            )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.probes.shape_head")
    parser.add_argument(
        "--base", required=True, help="comma-separated datasets (their tails validate)"
    )
    parser.add_argument("--extra", action="append", default=[], help="a comma-separated group")
    parser.add_argument("--descriptors", default="46,50", help="descriptor counts to compare")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument(
        "--members", type=int, default=1, help="MLPs per head (the shipped head has 5)"
    )
    args = parser.parse_args(argv)
    model = detector.load(device="cpu")

    def features(names: str) -> list[Features]:
        return [dataset_features(model, Dataset(d), ShapeHeadConfig()) for d in names.split(",")]

    lines = report(
        features(args.base),
        [features(group) for group in args.extra],
        [int(n) for n in args.descriptors.split(",")],
        [int(s) for s in args.seeds.split(",")],
        ClassifierTrainConfig(head=ShapeHeadConfig(members=args.members)),
    )
    print(f"validation: the last 20 % of {args.base}; flat: single flat faces")
    print("| descriptors | extra groups | training rows | accuracy by seed | mean | flat |")
    print("| --- | --- | --- | --- | --- | --- |")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
