"""Scoring a scan from anywhere (``python -m detector score``): chunks, per-point probabilities.

The detector was trained on LiDAR segments of at most 16,384 returns (one 128 x 128 raster)
spanning 0.6-3.7 m, points in the sensor frame. A user's cloud may be far larger, so:

1. The cloud is moved so that the scanner sits at the origin (``sensor``; the patches' normals
   are turned towards it).
2. It is split into spatial chunks by recursive median cuts across its longest axis until a
   chunk holds at most ``chunk_points`` points and spans at most ``chunk_extent`` metres.
3. Each chunk is scored together with its surroundings: the points within ``margin`` x the
   chunk's span of its bounding box join it as context (so no crater is cut in half at a
   chunk border), and only the chunk's own points take their probabilities from that run, so
   every point of the cloud gets exactly one probability. The context's own scores there
   count towards the chunk's score (``context_scores=False`` leaves them unscored: each return
   scored once, what the environment does).
4. The cloud's score is the highest chunk score (a cloud is flagged when any chunk is).

A cloud within both limits is one chunk and is scored exactly as ``Detector.score`` scores it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from detector.atomic import atomic_write
from detector.scoring import MIN_POINTS
from detector.validation import check_finite_fields, check_int, check_real

if TYPE_CHECKING:
    from detector.scoring import Detector

CHUNK_POINTS = 16384
"""Default largest chunk: the most returns of a training segment (one 128 x 128 raster)."""

CHUNK_EXTENT = 4.0
"""Default largest chunk span, metres (training segments span up to about 3.7 m)."""

SEGMENT_CHUNK_POINTS = 2048
SEGMENT_CHUNK_EXTENT = CHUNK_EXTENT
"""How a LiDAR segment of the environment is best cut (at most this many returns and metres of
span per chunk): the patches are cut from a fixed 1,024-point resample of what is scored, so a
large segment's patches are coarse and a grazed site in it is smoothed away. Chosen on the
validation split of the survey captures (``docs/detector-notes.md``, "Scoring survey segments
in chunks"); the environment and ``python -m detector eval`` use it."""

_OWNER = "ScanScoringConfig"


@dataclass(frozen=True)
class ScanScoringConfig:
    """How a user's cloud is cut and scored (validated; see the module docstring)."""

    sensor: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Scanner position in the cloud's frame, metres."""
    chunk_points: int = CHUNK_POINTS
    chunk_extent: float = CHUNK_EXTENT
    margin: float = 0.1
    """Context around a chunk, as a fraction of its longest span."""
    batch: int = 16
    """Chunks scored together."""

    def __post_init__(self) -> None:
        check_finite_fields(self)
        if len(self.sensor) != 3:
            raise ValueError(f"ScanScoringConfig.sensor must be 3 numbers, got {self.sensor!r}")
        check_int(_OWNER, "chunk_points", self.chunk_points, 2 * MIN_POINTS)
        check_real(_OWNER, "chunk_extent", self.chunk_extent, positive=True)
        if not 0 <= self.margin <= 1:
            raise ValueError(f"ScanScoringConfig.margin must be in [0, 1], got {self.margin!r}")
        check_int(_OWNER, "batch", self.batch, 1)


@dataclass(frozen=True)
class ScanScore:
    """A scored user cloud."""

    points: np.ndarray
    """(N, 3) the cloud as given (its own frame)."""
    point_scores: np.ndarray
    """(N,) damage probability of every point."""
    chunk: np.ndarray
    """(N,) index of the chunk each point was scored in."""
    chunk_scores: np.ndarray
    """(C,) each chunk's cloud score."""
    score: float
    """The cloud's score: the highest chunk score."""
    threshold: float
    config: ScanScoringConfig
    checkpoint: str
    """The detector's checkpoint file ("" where it was not loaded from one)."""
    resamples: int = 1
    """Resamples every chunk was scored from (the detector's ``ScoringConfig.resamples``)."""

    @property
    def is_damaged(self) -> bool:
        return self.score > self.threshold


def split_chunks(
    points: np.ndarray, max_points: int = CHUNK_POINTS, max_extent: float = CHUNK_EXTENT
) -> list[np.ndarray]:
    """Indices of spatial chunks of ``points`` (N, 3) that partition it (see module docstring).

    Deterministic: a chunk is cut at the median of its longest axis (a partition, O(n) per
    cut), and chunks of fewer than ``2 * MIN_POINTS`` points are never cut.
    """
    out: list[np.ndarray] = []
    stack = [np.arange(len(points))]
    while stack:
        index = stack.pop()
        part = points[index]
        span = np.ptp(part, axis=0)
        too_big = len(index) > max_points or span.max() > max_extent
        if not too_big or len(index) < 2 * MIN_POINTS:
            out.append(index)
            continue
        half = len(index) // 2
        order = np.argpartition(part[:, int(span.argmax())], half)
        stack += [index[order[half:]], index[order[:half]]]  # low half popped first
    return out


@dataclass(frozen=True)
class ChunkedScore:
    """One cloud scored chunk by chunk (:func:`score_in_chunks`)."""

    point_scores: np.ndarray
    """(N,) damage probability of every point."""
    point_depths: np.ndarray
    """(N,) depth below the reconstructed local surface, metres."""
    chunk: np.ndarray
    """(N,) index of the chunk each point was scored in."""
    chunk_scores: np.ndarray
    """(C,) each chunk's cloud score."""

    @property
    def score(self) -> float:
        """The cloud's score: its highest chunk score."""
        return float(self.chunk_scores.max())


def score_in_chunks(
    detector: Detector,
    clouds: Sequence[np.ndarray],
    chunk_points: int = CHUNK_POINTS,
    chunk_extent: float = CHUNK_EXTENT,
    margin: float = 0.1,
    batch: int | None = None,
    context_scores: bool = True,
) -> list[ChunkedScore]:
    """Score every point of each cloud (N_i, 3), sensor frame, chunk by chunk (module
    docstring, steps 2-3), the chunks of all clouds ``batch`` at a time (None: all in one
    :meth:`~detector.scoring.Detector.score_batch` call). Damage scores only (no classifier).

    ``context_scores``: the point networks also score each chunk's context, and the chunk's
    score and resample gate read those scores too (a second look at the returns near its
    border, which the segment scores gain from); False scores each return once, in its own
    chunk (a quarter less of the point networks' work: the environment's choice). A point's
    probability is the same either way (its own chunk's), unless the gate decides otherwise.
    """
    check_int("score_in_chunks", "chunk_points", chunk_points, 2 * MIN_POINTS)
    check_real("score_in_chunks", "chunk_extent", chunk_extent, positive=True)
    jobs = [
        (k, own, context)
        for k, cloud in enumerate(clouds)
        for own, context in chunks_with_context(cloud, chunk_points, chunk_extent, margin)
    ]
    step = len(jobs) if batch is None else batch
    results = []
    for start in range(0, len(jobs), max(step, 1)):
        part = jobs[start : start + step]
        results += detector.score_batch(
            [clouds[k][context] for k, _, context in part],
            classify=False,
            scored_points=None if context_scores else [len(own) for _, own, _ in part],
        )
    scores = [np.zeros(len(c), np.float32) for c in clouds]
    depths = [np.zeros(len(c), np.float32) for c in clouds]
    chunk_of = [np.zeros(len(c), np.int64) for c in clouds]
    chunk_scores: list[list[float]] = [[] for _ in clouds]
    for (k, own, _), result in zip(jobs, results, strict=True):
        scores[k][own] = result.point_scores[: len(own)]  # the chunk's own points come first
        depths[k][own] = result.point_depths[: len(own)]
        chunk_of[k][own] = len(chunk_scores[k])
        chunk_scores[k].append(result.score)
    return [
        ChunkedScore(scores[k], depths[k], chunk_of[k], np.array(chunk_scores[k]))
        for k in range(len(clouds))
    ]


def score_scan(
    detector: Detector, points: np.ndarray, config: ScanScoringConfig | None = None
) -> ScanScore:
    """Score every point of a cloud (N, 3) of any size with ``detector`` (module docstring)."""
    from detector.scan_io import check_cloud

    config = config or ScanScoringConfig()
    cloud = check_cloud(points)
    local = (cloud - np.asarray(config.sensor, np.float64)).astype(np.float32)
    (scored,) = score_in_chunks(
        detector, [local], config.chunk_points, config.chunk_extent, config.margin, config.batch
    )
    return ScanScore(
        points=cloud,
        point_scores=scored.point_scores,
        chunk=scored.chunk,
        chunk_scores=scored.chunk_scores,
        score=scored.score,
        threshold=float(detector.threshold),
        config=config,
        checkpoint=str(detector.metadata.get("path", "")),
        resamples=detector.config.resamples,
    )


def chunks_with_context(
    points: np.ndarray,
    max_points: int = CHUNK_POINTS,
    max_extent: float = CHUNK_EXTENT,
    margin: float = 0.1,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The chunks of ``points`` (N, 3) as :func:`score_in_chunks` scores them: for each, the
    indices of its own points and of what is scored with it (its own points first, then the
    context within ``margin`` x its longest span)."""
    chunks = split_chunks(points, max_points, max_extent)
    boxes = np.array([[points[c].min(axis=0), points[c].max(axis=0)] for c in chunks])
    return [(own, _with_context(points, chunks, boxes, c, margin)) for c, own in enumerate(chunks)]


def _with_context(
    points: np.ndarray, chunks: list[np.ndarray], boxes: np.ndarray, i: int, margin: float
) -> np.ndarray:
    """Indices of chunk ``i`` (first, in order) and then, sorted, of the other points within
    ``margin`` x its longest span of its bounding box. ``boxes`` (C, 2, 3) are the chunks'
    bounding boxes: only the chunks whose box meets the padded one are searched."""
    lo, hi = boxes[i]
    pad = margin * float((hi - lo).max())
    if pad <= 0 or len(chunks) == 1:
        return chunks[i]
    meets = np.all((boxes[:, 0] <= hi + pad) & (boxes[:, 1] >= lo - pad), axis=1)
    meets[i] = False
    if not meets.any():
        return chunks[i]
    candidates = np.concatenate([chunks[j] for j in np.flatnonzero(meets)])
    near = np.all((points[candidates] >= lo - pad) & (points[candidates] <= hi + pad), axis=1)
    return np.concatenate([chunks[i], np.sort(candidates[near])])


def checkpoint_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a checkpoint file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def summary(result: ScanScore, scan: str | Path, dropped: int = 0) -> dict:
    """The JSON summary of a scored scan: score, threshold, flag, counts, checkpoint hash;
    ``dropped``: the file's points removed before scoring (NaN or infinite)."""
    checkpoint = result.checkpoint
    return {
        "scan": str(scan),
        "n_points": int(len(result.points)),
        "n_points_dropped": dropped,
        "score": result.score,
        "threshold": result.threshold,
        "flagged": result.is_damaged,
        "fraction_above_0.5": float((result.point_scores > 0.5).mean()),
        "n_chunks": int(len(result.chunk_scores)),
        "resamples": result.resamples,
        "chunk_scores": [float(s) for s in result.chunk_scores],
        "checkpoint": checkpoint,
        "checkpoint_sha256": checkpoint_sha256(checkpoint) if checkpoint else None,
        "config": {**asdict(result.config), "sensor": list(result.config.sensor)},
    }


def write_scored(
    result: ScanScore, scan: str | Path, out: str | Path, dropped: int = 0
) -> tuple[Path, dict]:
    """Write ``<name>-scored.ply`` and ``<name>.json`` of a scored scan under ``out``
    (``dropped``: as :func:`summary`'s).

    Returns the PLY's path and the summary written to the JSON file.
    """
    from detector.scan_io import write_scored_ply

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = Path(scan).stem
    ply = write_scored_ply(out / f"{name}-scored.ply", result.points, result.point_scores)
    data = summary(result, scan, dropped)
    text = json.dumps(data, indent=2) + "\n"
    atomic_write(out / f"{name}.json", lambda f: f.write(text.encode("utf-8")))
    return ply, data
