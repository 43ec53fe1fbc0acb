"""A checkpoint's segment threshold set on a validation capture, optionally with another
checkpoint's shape head (``python -m detector calibrate``).

The default threshold of a trained detector flags ``fpr`` of the normal clouds of its own
validation split. A checkpoint fine-tuned on other clouds (the fused clouds of
:mod:`agents.fused_captures`) carries the threshold of those; to score single scans it needs
one set on single-scan segments: :func:`calibrate` scores the normal records of a validation
capture as ``detector eval`` does (spatial chunks, one resample, damage only) and puts the
default threshold where it flags ``fpr`` of them. The thesis's rules and the Z-score
statistics (set on training scores) are kept.

The shape head reads only the raw cloud's descriptors, never the damage networks, so the
head of one checkpoint serves another's damage networks unchanged (``head_from``).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from detector.metrics import threshold_at_fpr
from detector.scan_scoring import SEGMENT_CHUNK_EXTENT, SEGMENT_CHUNK_POINTS, score_in_chunks
from detector.scoring import Detector
from detector.train_classifier import with_head
from detector.validation import is_real

if TYPE_CHECKING:
    from detector.dataset import Dataset


def with_shape_head_of(detector: Detector, donor: Detector) -> Detector:
    """``detector`` with ``donor``'s shape head (``donor`` must have one that reads only the
    descriptors)."""
    head = donor.net.shape_head
    if head is None:
        raise ValueError("head_from: the checkpoint has no shape head")
    if head.config.use_global_feature:
        raise ValueError(
            "head_from: its shape head reads the PointNet's global feature, which belongs to "
            "its own damage networks; only a descriptors-only head can be moved"
        )
    moved = with_head(detector, head)  # a copy of the metadata: changing it changes no other
    moved.metadata["shape_head"] = donor.metadata.get("shape_head", {})
    return moved


def calibrate(
    detector: Detector,
    dataset: Dataset,
    fpr: float = 0.05,
    chunks: tuple[int, float] | None = (SEGMENT_CHUNK_POINTS, SEGMENT_CHUNK_EXTENT),
) -> Detector:
    """``detector`` whose default threshold flags ``fpr`` of ``dataset``'s normal clouds,
    scored as ``detector eval`` scores them (one resample; ``chunks`` as there)."""
    if not (is_real(fpr) and 0.0 < fpr < 1.0):
        raise ValueError(f"calibrate.fpr must be a number in (0, 1), got {fpr!r}")
    one = detector.with_scoring(resamples=1, resample_gate=None)
    normal = _normal_scores(one, dataset, chunks)
    if not len(normal):
        raise ValueError(f"data: {dataset.root} holds no normal clouds to calibrate on")
    threshold = threshold_at_fpr(normal, fpr)
    calibration = {
        "data": str(dataset.root),
        "fpr": fpr,
        "normal_clouds": int(len(normal)),
        "chunk_points": None if chunks is None else chunks[0],
        "previous_default": detector.threshold,
    }
    thresholds = {**detector.thresholds, "default": threshold}
    metadata = {**detector.metadata, "threshold_calibration": calibration}
    return Detector(detector.net, threshold, thresholds, metadata)


def _normal_scores(
    detector: Detector, dataset: Dataset, chunks: tuple[int, float] | None, batch: int = 64
) -> np.ndarray:
    """Damage scores of ``dataset``'s normal clouds, ``batch`` at a time, as
    :func:`detector.evaluate.score_dataset` scores them (damage only: no classes)."""
    normal = np.flatnonzero(~np.asarray(dataset.damaged, bool))
    scores: list[float] = []
    for start in range(0, len(normal), batch):
        clouds = [dataset[int(i)].points for i in normal[start : start + batch]]
        if chunks is None:
            scores += [out.score for out in detector.score_batch(clouds, classify=False)]
        else:
            scores += [out.score for out in score_in_chunks(detector, clouds, *chunks)]
    return np.array(scores)


def calibrate_checkpoint(
    model: str | Path | None,
    data: str | Path,
    out: str | Path,
    fpr: float = 0.05,
    head_from: str | Path | None = None,
    device: str = "cpu",
) -> Detector:
    """Load ``model`` (None: the shipped one), give it ``head_from``'s shape head if set,
    calibrate it on ``data`` and write it to ``out`` (atomically); returns what was written."""
    import detector as detector_package
    from detector.checkpoint import save_detector
    from detector.dataset import Dataset

    loaded = detector_package.load(model, device)
    if head_from is not None:
        loaded = with_shape_head_of(loaded, detector_package.load(str(head_from), device))
    result = calibrate(loaded, Dataset(data), fpr)
    metadata = {k: v for k, v in result.metadata.items() if k != "path"}  # set on loading
    save_detector(out, result, metadata)
    return result
