"""Training the metric-scale classification head (:mod:`detector.shape_head`) on top of a
trained detector, whose networks stay frozen (its damage scores do not change).

``python -m detector train-classifier --data D1 --data D2 --out OUT`` computes every
segment's descriptors and the frozen PointNet's global feature (on Ray workers with
``--workers N``: :func:`all_features`), holds out the last
``val_fraction`` of each dataset (its last stations) for validation, trains one MLP on the
descriptors alone and one on the descriptors with the global feature, keeps the inputs of
the one with the higher validation accuracy and completes its ensemble
(``ShapeHeadConfig.members``), refits that ensemble on all the rows (training and
validation), and writes the detector with the refitted head to ``OUT/detector.pt`` with
``OUT/report.json`` (both candidates' and the ensemble's validation accuracy and confusion
matrix, and the seconds of each step).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator, Sequence
from contextlib import closing, contextmanager
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from detector.descriptors import descriptors_batch
from detector.metrics import classification_report
from detector.parallel import RayConfig, ordered_map
from detector.scoring import Detector, DetectorNet, canonical_resample, classifier_input
from detector.shape_head import ShapeHead, ShapeHeadConfig
from detector.stacked_mlp import StackedMLP
from detector.validation import check_bool, check_finite_fields, check_int


@dataclass(frozen=True)
class ClassifierTrainConfig:
    """Settings of :func:`train_shape_head` (validated)."""

    epochs: int = 150
    batch_size: int = 256
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.2
    """Share of each dataset's records, taken from its end (its last stations), held out."""
    seed: int = 0
    refit: bool = True
    """Retrain the chosen head on training and validation rows together before writing it."""
    head: ShapeHeadConfig = field(default_factory=ShapeHeadConfig)

    def __post_init__(self) -> None:
        check_finite_fields(self)
        for name in ("epochs", "batch_size"):
            check_int("ClassifierTrainConfig", name, getattr(self, name), 1)
        for name in ("learning_rate", "weight_decay"):
            if getattr(self, name) < 0 or (name == "learning_rate" and self.learning_rate == 0):
                raise ValueError(
                    f"ClassifierTrainConfig.{name} must be "
                    f"{'> 0' if name == 'learning_rate' else '>= 0'}, got {getattr(self, name)!r}"
                )
        check_bool("ClassifierTrainConfig", "refit", self.refit)
        if not 0 < self.val_fraction < 1:
            raise ValueError(
                f"ClassifierTrainConfig.val_fraction must be in (0, 1), got {self.val_fraction!r}"
            )


@dataclass(frozen=True)
class Features:
    """What the head learns from, one row per segment."""

    descriptors: np.ndarray
    """(n, N_DESCRIPTORS) float32."""
    global_feature: np.ndarray
    """(n, F) float32: the frozen PointNet's max-pooled feature."""
    labels: np.ndarray
    """(n,) int64 class index."""

    @classmethod
    def concat(cls, parts: Sequence[Features]) -> Features:
        """The rows of ``parts``, in order."""
        return cls(
            *(
                np.concatenate([getattr(p, name) for p in parts])
                for name in ("descriptors", "global_feature", "labels")
            )
        )


@torch.inference_mode()
def global_features(detector: Detector, clouds: Sequence[np.ndarray]) -> np.ndarray:
    """(B, F) PointNet global features of clouds, computed as :meth:`Detector.score_batch` does."""
    n = detector.config.n_points
    sampled = torch.from_numpy(np.stack([canonical_resample(np.asarray(c), n) for c in clouds]))
    normalized = classifier_input(
        sampled.to(detector.device), detector.net.config.classifier.n_points
    )
    return detector.net.classifier(normalized).global_feature.cpu().numpy()


FEATURE_BATCH = 64
"""Clouds whose features are computed together."""

FEATURE_TASK_RECORDS = 16 * FEATURE_BATCH
"""Records per task when the features are computed on Ray workers (whole batches, so that
every batch, and so every value, is the serial run's)."""


def dataset_features(
    detector: Detector,
    dataset,
    config: ShapeHeadConfig,
    batch: int = FEATURE_BATCH,
    progress: bool = False,
) -> Features:
    """:class:`Features` of every record of ``dataset`` (an ``inspect-clouds`` dataset);
    ``progress`` shows a bar."""
    return _record_features(detector, dataset, range(len(dataset)), config, batch, progress)


def _record_features(
    detector: Detector,
    dataset,
    records: range,
    config: ShapeHeadConfig,
    batch: int = FEATURE_BATCH,
    progress: bool = False,
) -> Features:
    """:class:`Features` of ``dataset``'s ``records``, ``batch`` clouds at a time."""
    desc, glob, labels = [], [], []
    starts = range(records.start, records.stop, batch)
    for start in tqdm(starts, desc=f"features {dataset.root.name}", disable=not progress):
        part = [dataset[i] for i in range(start, min(start + batch, records.stop))]
        clouds = [record.points for record in part]
        desc.append(descriptors_batch(clouds, config.descriptors))
        glob.append(global_features(detector, clouds))
        labels += [record.label for record in part]
    return Features(np.concatenate(desc), np.concatenate(glob), np.asarray(labels, np.int64))


def all_features(
    detector: Detector,
    datasets: Sequence,
    config: ShapeHeadConfig,
    parallel: RayConfig | None = None,
    progress: bool = False,
) -> Features:
    """:class:`Features` of every record of ``datasets``, in order, on Ray workers where
    ``parallel`` asks for them (a task of :data:`FEATURE_TASK_RECORDS` records at a time, one
    torch thread a worker: the same values as a serial run on one thread)."""
    parallel = parallel or RayConfig()
    if not parallel.enabled:
        return Features.concat(
            [dataset_features(detector, ds, config, progress=progress) for ds in datasets]
        )
    tasks = [
        (str(ds.root), range(start, min(start + FEATURE_TASK_RECORDS, len(ds))), config)
        for ds in datasets
        for start in range(0, len(ds), FEATURE_TASK_RECORDS)
    ]
    results = ordered_map(_feature_task, tasks, parallel, partial(_worker_detector, detector))
    with closing(results):
        parts = list(tqdm(results, "features", len(tasks), disable=not progress))
    return Features.concat(parts)


def _worker_detector(detector: Detector) -> Detector:
    torch.set_num_threads(1)
    return detector


def _feature_task(detector: Detector, task: tuple[str, range, ShapeHeadConfig]) -> Features:
    from detector.dataset import Dataset

    root, records, config = task
    return _record_features(detector, Dataset(root), records, config)


def tail_split(sizes: Sequence[int], val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Train and validation indices into the concatenation of datasets of ``sizes``: the last
    ``val_fraction`` of each dataset validates."""
    train, val, offset = [], [], 0
    for n in sizes:
        n_val = max(1, int(round(n * val_fraction)))
        train.append(np.arange(offset, offset + n - n_val))
        val.append(np.arange(offset + n - n_val, offset + n))
        offset += n
    return np.concatenate(train), np.concatenate(val)


def _inputs(features: Features, rows: np.ndarray, head: ShapeHead) -> torch.Tensor:
    glob = torch.from_numpy(features.global_feature[rows])
    return head.inputs(torch.from_numpy(features.descriptors[rows]), glob)


def train_shape_head(
    features: Features, train_idx: np.ndarray, config: ClassifierTrainConfig, bar: str = ""
) -> ShapeHead:
    """A head trained on rows ``train_idx`` of ``features`` with Adam and cross-entropy
    (each class weighted by the inverse of its share); each of its ``config.head.members``
    MLPs is trained as if alone, member ``j`` from seed ``config.seed + j``; deterministic.
    ``bar``: the label of a progress bar over the epochs (empty: no bar)."""
    heads = _train_members(features, train_idx, config, range(config.head.members), bar)
    return heads[0] if len(heads) == 1 else ShapeHead.ensemble(heads)


def _train_members(
    features: Features,
    train_idx: np.ndarray,
    config: ClassifierTrainConfig,
    members: range,
    bar: str = "",
) -> list[ShapeHead]:
    """Single-MLP heads ``j`` in ``members`` of :func:`train_shape_head`'s ensemble.

    Member ``j`` starts from the weights ``torch.manual_seed(config.seed + j)`` gives and
    draws its batches from a generator of that seed; the members are trained together, as
    one :class:`~detector.stacked_mlp.StackedMLP` (each with its own loss, batches and
    AdamW state, so as if alone: the same weights to float rounding), with subnormal floats
    flushed to zero (:func:`_subnormals_flushed`).
    """
    single = replace(config.head, members=1)
    heads = []
    for j in members:
        torch.manual_seed(config.seed + j)
        heads.append(ShapeHead(single))
    x = _inputs(features, train_idx, heads[0])
    y = torch.from_numpy(features.labels[train_idx])
    heads[0].set_standardisation(x.numpy())
    for head in heads[1:]:  # the same rows, the same standardisation
        head.input_mean.copy_(heads[0].input_mean)
        head.input_scale.copy_(heads[0].input_scale)
    x = heads[0].standardised(x)
    counts = torch.bincount(y, minlength=single.n_classes).float().clamp_min(1)
    stacked = StackedMLP([head.members[0] for head in heads])
    generators = [torch.Generator().manual_seed(config.seed + j) for j in members]
    with _subnormals_flushed():
        _fit(stacked, x, y, counts.sum() / counts / single.n_classes, generators, config, bar)
    stacked.copy_to([head.members[0] for head in heads])
    return [head.eval() for head in heads]


@contextmanager
def _subnormals_flushed() -> Iterator[None]:
    """Flush subnormal floats to zero on the CPU inside the block (then back to the default).

    Adam's moments of units that stop learning decay into subnormal floats, which the CPU
    computes 10-100x slower: flushed, the shipped head's training gives the same weights to
    the bit in 0.6x the time.
    """
    flushing = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if flushing:
            torch.set_flush_denormal(False)


def _fit(
    stacked: StackedMLP,
    x: torch.Tensor,
    y: torch.Tensor,
    class_weight: torch.Tensor,
    generators: list[torch.Generator],
    config: ClassifierTrainConfig,
    bar: str,
) -> None:
    """AdamW on class-weighted cross-entropy, cosine schedule; member ``e`` draws its batches
    of standardised rows ``x`` from ``generators[e]``."""
    optimizer = torch.optim.AdamW(
        stacked.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, config.epochs)
    for _ in tqdm(range(config.epochs), desc=bar, disable=not bar):
        orders = torch.stack([torch.randperm(len(y), generator=g) for g in generators])
        for start in range(0, len(y), config.batch_size):
            batch = orders[:, start : start + config.batch_size]  # (members, rows)
            target = y[batch]
            losses = torch.nn.functional.cross_entropy(
                stacked(x[batch]).flatten(0, 1),
                target.flatten(),
                weight=class_weight,
                reduction="none",
            ).view(batch.shape)
            # each member's class-weighted mean, as CrossEntropyLoss(weight=...) takes it
            loss = (losses.sum(dim=1) / class_weight[target].sum(dim=1)).sum()
            if not math.isfinite(float(loss.detach())):
                raise ValueError("the classification loss is not finite; check the features")
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        schedule.step()


@torch.inference_mode()
def head_report(head: ShapeHead, features: Features, rows: np.ndarray) -> dict:
    """Accuracy, per-class recall and the confusion matrix of ``head`` on ``rows``."""
    pred = head(_inputs(features, rows, head)).argmax(dim=1).numpy()
    return classification_report(features.labels[rows], pred, head.config.n_classes)


def choose_head(
    features: Features, sizes: Sequence[int], config: ClassifierTrainConfig, progress: bool = False
) -> tuple[ShapeHead, dict]:
    """Train a descriptors-only MLP and one with the global feature (member 0 of each
    ensemble), keep the inputs of the better on the validation split, and complete that
    ensemble to ``config.head.members``. Returns the head and a report of both candidates
    and of the ensemble (with the seconds each step took); ``progress`` shows bars."""
    train_idx, val_idx = tail_split(sizes, config.val_fraction)
    candidates, report = {}, {}
    started = time.monotonic()
    for name, use in (("descriptors", False), ("descriptors+global", True)):
        head_config = replace(
            config.head,
            members=1,
            use_global_feature=use,
            global_dim=features.global_feature.shape[1],
        )
        label = f"candidate {name}" if progress else ""
        head = train_shape_head(features, train_idx, replace(config, head=head_config), label)
        candidates[name] = head
        report[name] = {
            "train": head_report(head, features, train_idx),
            "validation": head_report(head, features, val_idx),
        }
    chosen = max(report, key=lambda k: report[k]["validation"]["accuracy"])
    head = candidates[chosen]
    seconds = {"candidates": time.monotonic() - started}
    if config.head.members > 1:
        members = range(1, config.head.members)
        label = f"members {members.start}-{members.stop - 1}" if progress else ""
        rest = _train_members(
            features, train_idx, replace(config, head=head.config), members, label
        )
        head = ShapeHead.ensemble([head, *rest])
    seconds["ensemble"] = time.monotonic() - started - seconds["candidates"]
    summary = {
        "chosen": chosen,
        "candidates": report,
        "ensemble": {
            "members": config.head.members,
            "validation": head_report(head, features, val_idx),
        },
        "n_train": int(len(train_idx)),
        "n_validation": int(len(val_idx)),
        "config": {**asdict(config), "head": head.config.to_dict()},
        "seconds": seconds,
    }
    return head, summary


def with_head(detector: Detector, head: ShapeHead) -> Detector:
    """A detector with ``detector``'s damage networks and classifier and ``head`` as its shape
    head (replacing any it had)."""
    net = DetectorNet(replace(detector.net.config, shape_head=head.config))
    state = {k: v for k, v in detector.net.state_dict().items() if not k.startswith("shape_head.")}
    net.load_state_dict(state | {f"shape_head.{k}": v for k, v in head.state_dict().items()})
    return Detector(
        net.to(detector.device), detector.threshold, detector.thresholds, detector.metadata
    )


def train_classifier(
    detector: Detector,
    data: Sequence[str | Path],
    out: str | Path,
    config: ClassifierTrainConfig,
    progress: bool = False,
    parallel: RayConfig | None = None,
) -> Path:
    """Train and choose the head on datasets ``data``; write ``out/detector.pt`` and
    ``out/report.json`` (which also gives the seconds of each step). Returns the checkpoint
    path; ``progress`` shows a bar for each step; ``parallel``: the features on Ray workers
    (:func:`all_features`)."""
    from detector.checkpoint import save_detector
    from detector.dataset import Dataset

    if not data:
        raise ValueError("data: need at least one dataset folder")
    datasets = [Dataset(d) for d in data]
    started = time.monotonic()
    features = all_features(detector, datasets, config.head, parallel, progress)
    features_seconds = time.monotonic() - started
    head, summary = choose_head(features, [len(ds) for ds in datasets], config, progress)
    seconds = {"features": features_seconds, **summary["seconds"]}
    if config.refit:
        refit_started = time.monotonic()
        rows = np.arange(len(features.labels))
        label = "refit on all rows" if progress else ""
        head = train_shape_head(features, rows, replace(config, head=head.config), label)
        seconds["refit"] = time.monotonic() - refit_started
    summary["seconds"] = seconds | {"total": time.monotonic() - started}
    summary |= {"data": [str(d) for d in data], "refit_on_all_rows": config.refit}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(summary, indent=2) + "\n")
    keys = ("chosen", "data", "n_train", "n_validation", "refit_on_all_rows")
    metadata = {k: v for k, v in detector.metadata.items() if k != "path"}
    metadata["shape_head"] = {k: summary[k] for k in keys}
    return save_detector(out / "detector.pt", with_head(detector, head), metadata)
