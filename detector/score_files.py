"""``python -m detector score SCAN [SCAN ...] --out DIR``: cloud files scored one by one.

Each file is read (:func:`detector.scan_io.read_scan`), scored in chunks
(:func:`detector.scan_scoring.score_scan`) with the scanner where ``sensor`` says or, when it
is None, where the file records it (a PCD's ``VIEWPOINT``, else the origin), and written as
``<name>-scored.ply`` and ``<name>.json`` under ``out`` (:func:`~detector.scan_scoring.
write_scored`). A file that cannot be read or scored is reported and skipped; the others are
still scored. Two files of one name would write the same outputs, so they are refused first.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from detector.scan_io import read_scan
from detector.scan_scoring import CHUNK_POINTS, ScanScoringConfig, score_scan, write_scored

if TYPE_CHECKING:
    from detector.scoring import Detector


@dataclass(frozen=True)
class FileScores:
    """What :func:`score_files` wrote and refused."""

    summaries: list[dict]
    """The JSON summary of every file scored, in the order given."""
    errors: list[str]
    """One message per file refused, naming it and the problem."""


def score_files(
    model: Detector,
    scans: Sequence[str | Path],
    out: str | Path,
    sensor: tuple[float, float, float] | None = None,
    chunk_points: int = CHUNK_POINTS,
    drop_nonfinite: bool = False,
) -> FileScores:
    """Score every file of ``scans`` and write its outputs under ``out`` (module docstring).

    Raises ``ValueError`` before anything is scored when two files share an output name.
    """
    by_name: dict[str, Path] = {}
    for scan in map(Path, scans):
        if (other := by_name.setdefault(scan.stem, scan)) != scan:
            raise ValueError(
                f"{other} and {scan} would both write {scan.stem}-scored.ply and "
                f"{scan.stem}.json: score them into different --out folders"
            )
    summaries, errors = [], []
    for scan in map(Path, scans):
        try:
            cloud = read_scan(scan, drop_nonfinite=drop_nonfinite)
            at = sensor or cloud.scanner or (0.0, 0.0, 0.0)
            config = ScanScoringConfig(sensor=at, chunk_points=chunk_points)
            result = score_scan(model, cloud.points, config)
        except (ValueError, FileNotFoundError) as error:
            errors.append(str(error))
            continue
        summaries.append(write_scored(result, scan, out, dropped=cloud.dropped)[1])
    return FileScores(summaries, errors)
