"""Detectors the environment can use, behind one segment-scoring interface.

The environment splits each scan into per-component segments (by the component each return
hit) and asks a :class:`SegmentDetector` to score them. Three kinds:

* ``"pointnet"`` (default): the shipped learned detector, ``detector.load()``; a checkpoint
  path loads another; any object with the detector protocol's ``score_batch(clouds)`` (clouds
  of ``(N, 3)`` float32 points in the sensor frame -> objects with ``score``, ``is_damaged``,
  ``point_scores``, and optionally ``point_logits``, the log-odds behind the probabilities,
  and ``point_depths``) is used as it is (:class:`BatchDetector`). Segments with fewer than 16
  returns are not scored.
* ``"raster"`` (:class:`RasterSegmentDetector`): the shipped raster scorer,
  ``detector.load_raster()`` (:mod:`detector.raster`), which judges each return against its
  neighbours in the scan's range image; a raster checkpoint's path loads another.
* ``"oracle"`` (:class:`OracleDetector`): ground truth; flags a segment exactly when some damage
  site has at least ``min_site_returns`` returns in it.
* ``"nominal"`` (:class:`NominalDetector`): deviation from the undamaged CAD model, the
  physically-informed reference.

Every detector also gives each return a log-odds of damage (``SegmentScore.point_log_odds``),
which the evidence map (:mod:`inspect_env.env.evidence`) fuses over scans:

* learned detector: the logit of its point probability; the map averages a cell's returns of
  one scan (the point head judges a patch at a time, so its errors are correlated);
* oracle: ``+ORACLE_LOG_ODDS`` on damage, ``-ORACLE_LOG_ODDS`` elsewhere, averaged likewise;
* nominal: the Gaussian log-likelihood ratio of the return's signed depth below the CAD
  surface (damage at :data:`NOMINAL_EVIDENCE_SIGMAS` noise deviations against none), summed
  over a cell's returns (range noise is independent per return), which is the test on the
  cell's mean depth over every look.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from detector.constants import MIN_POINTS
from detector.device import torch_threads
from detector.scan_scoring import SEGMENT_CHUNK_EXTENT, SEGMENT_CHUNK_POINTS, score_in_chunks
from inspect_env.env.evidence import logit
from inspect_env.env.task import segment_has_findable_site
from inspect_env.lidar import Scan
from inspect_env.shapes import SAGITTA
from inspect_env.station import Station

DETECTOR_NAMES = ("pointnet", "raster", "oracle", "nominal")
"""Detector names the config accepts (besides a checkpoint path or a detector object)."""

DETECTOR_CHOICES = f"{', '.join(DETECTOR_NAMES)} or a checkpoint path"
"""What a command line's ``--detector`` takes (its help)."""

MIN_DETECTOR_POINTS = MIN_POINTS
"""The learned detector cannot score clouds with fewer points (``detector.constants``)."""

NOMINAL_TOP_K = 10
"""The nominal detector's segment score is the mean of its this many deepest returns."""

POINT_LOG_ODDS_LIMIT = 10.0
"""A single return's log-odds of damage are kept within this many nats."""

ORACLE_LOG_ODDS = 4.0
"""The oracle's log-odds of a return on damage (and minus it elsewhere)."""

NOMINAL_EVIDENCE_SIGMAS = 2.0
"""Depth (in noise deviations) of the damage hypothesis behind the nominal log-odds."""

NOMINAL_CELL_THRESHOLD = 4.0
NOMINAL_DETECTION_EVIDENCE = 10.0
"""The nominal detector's map thresholds (nats), chosen on the validation stations
(``experiments/map_calibration.py``)."""

LEARNED_LOG_ODDS_OFFSET = -2.0
LEARNED_CELL_THRESHOLD = 1.5
LEARNED_DETECTION_EVIDENCE = 16.0
LEARNED_PEAK_EVIDENCE: float | None = None
"""A learned detector's map settings where its checkpoint's metadata stores none
(``map_log_odds_offset``, ``map_cell_threshold``, ``detection_evidence``,
``map_peak_evidence``): its point log-odds minus the offset are fused (the offset corrects
the point head's prior). A checkpoint's ``map_resamples`` sets how many canonical resamples
of each chunk are scored (``detector.scoring.ScoringConfig.resamples``; without it, the
detector's own setting), ``map_resample_gate`` which chunks get more than the first, and
``map_segment_threshold`` the segment score the env flags above when it scores with those
resamples (otherwise, or without it, the detector's ``threshold``, calibrated on one). The
shipped checkpoint stores its own settings, chosen on the validation stations
(``experiments/map_calibration.py``, ``docs/detector-notes.md``)."""


@dataclass(frozen=True)
class Segment:
    """The returns of one scan that hit one component."""

    component_id: int
    index: np.ndarray
    """(M,) indices into the scan's arrays, in ray order."""

    def __len__(self) -> int:
        return len(self.index)


@dataclass(frozen=True)
class SegmentScore:
    """A detector's verdict on one segment."""

    score: float
    is_damaged: bool
    point_scores: np.ndarray
    """(M,) per return, in the detector's units (``SegmentDetector.point_scale`` = 1 flag)."""
    point_log_odds: np.ndarray
    """(M,) per return, log-odds of damage (nats), what the evidence map fuses."""
    point_depths: np.ndarray | None = None
    """(M,) per return, depth below the expected surface, metres, where the detector has one."""


class SegmentDetector(Protocol):
    """What the environment needs from a detector."""

    name: str
    min_points: int
    """Segments with fewer returns are not scored."""
    point_scale: float
    """Point score that counts as full damage evidence (for colouring renders)."""
    independent_returns: bool
    """The evidence map sums a cell's point log-odds (True) or averages them (False)."""
    cell_threshold: float
    """Default fused log-odds above which a map cell is hot."""
    detection_evidence: float
    """Default total log-odds at which a blob of hot cells is reported as a detection."""
    peak_evidence: float | None
    """Default log-odds of one cell at which its blob is reported whatever its total (None:
    off)."""

    @property
    def threshold(self) -> float | None:
        """Segment score above which a segment is flagged; None where another rule flags
        (read-only here, so that a detector may fix it to a float or to None)."""
        ...

    def score_segments(
        self, station: Station, scan: Scan, segments: list[Segment]
    ) -> list[SegmentScore]:
        """One score per segment (all have at least ``min_points`` returns)."""
        ...


def split_segments(scan: Scan) -> list[Segment]:
    """Per-component segments of ``scan``, by component index."""
    order = np.argsort(scan.component_id, kind="stable")
    ids, starts, counts = np.unique(scan.component_id[order], return_index=True, return_counts=True)
    return [Segment(int(c), order[s : s + n]) for c, s, n in zip(ids, starts, counts, strict=True)]


class OracleDetector:
    """Ground truth: flags a segment holding at least ``min_site_returns`` returns of a site.

    Score: the fraction of the segment's returns on damage; point scores: 1 on damage, else 0.
    """

    name = "oracle"
    point_scale = 1.0
    threshold = None
    independent_returns = False
    cell_threshold = 1.0
    detection_evidence = ORACLE_LOG_ODDS
    """One cell seen on damage in one look is a detection."""
    peak_evidence: float | None = None

    def __init__(self, min_site_returns: int, min_points: int = 1) -> None:
        self.min_site_returns = min_site_returns
        self.min_points = min_points

    def score_segments(
        self, station: Station, scan: Scan, segments: list[Segment]
    ) -> list[SegmentScore]:
        out = []
        n_sites = len(station.sites)
        for segment in segments:
            sites = scan.site_id[segment.index]
            on_damage = sites >= 0
            out.append(
                SegmentScore(
                    score=float(on_damage.mean()),
                    is_damaged=segment_has_findable_site(sites, n_sites, self.min_site_returns),
                    point_scores=on_damage.astype(np.float32),
                    point_log_odds=np.where(on_damage, ORACLE_LOG_ODDS, -ORACLE_LOG_ODDS),
                )
            )
        return out


class NominalDetector:
    """Per-return depth below the undamaged component, thresholded against the LiDAR noise.

    Returns are placed in the world with the pose the arm *reports* (so a sensor pose error,
    ``LidarConfig.pose_error_*``, shows up as deviation); a return's point score is its depth
    below the nominal surface of its component (analytic signed distance of the four
    primitives), metres, >= 0. A segment's score is the mean of its :data:`NOMINAL_TOP_K`
    deepest returns; it is flagged above ``sigmas`` x the range noise plus the facets' largest
    deviation from curved surfaces (:data:`inspect_env.shapes.SAGITTA`).
    """

    name = "nominal"
    independent_returns = True
    cell_threshold = NOMINAL_CELL_THRESHOLD
    detection_evidence = NOMINAL_DETECTION_EVIDENCE
    peak_evidence: float | None = None

    def __init__(self, range_noise: float, sigmas: float, min_points: int = 1) -> None:
        self.threshold = sigmas * range_noise + SAGITTA
        self.point_scale = self.threshold
        self.min_points = min_points
        self.sigma = float(np.hypot(range_noise, SAGITTA))
        """Depth noise of one return: range noise and the facets' deviation together."""

    def score_segments(
        self, station: Station, scan: Scan, segments: list[Segment]
    ) -> list[SegmentScore]:
        out = []
        for segment in segments:
            points = scan.points_sensor[segment.index].astype(np.float64)
            world = points @ scan.sensor_rotation.T + scan.sensor_position
            component = station.components[segment.component_id]
            signed = -component.signed_distance(world)
            depth = np.maximum(signed, 0.0).astype(np.float32)
            k = min(NOMINAL_TOP_K, len(depth))
            score = float(np.partition(depth, len(depth) - k)[-k:].mean())
            out.append(
                SegmentScore(
                    score,
                    score > self.threshold,
                    depth,
                    self.log_likelihood_ratio(signed),
                    signed.astype(np.float32),
                )
            )
        return out

    def log_likelihood_ratio(self, signed_depth: np.ndarray) -> np.ndarray:
        """Per return: log p(depth | damage at mu) - log p(depth | none), Gaussian noise."""
        z = np.asarray(signed_depth, np.float64) / self.sigma
        mu = NOMINAL_EVIDENCE_SIGMAS
        llr = mu * z - 0.5 * mu * mu
        return np.clip(llr, -POINT_LOG_ODDS_LIMIT, POINT_LOG_ODDS_LIMIT)


class LearnedSegmentDetector:
    """What the learned detectors share: ``model`` scored on ``threads`` torch threads
    (``InspectStationConfig.detector_threads``), the evidence-map settings of its checkpoint's
    ``metadata`` (``map_log_odds_offset``, ``map_cell_threshold``, ``detection_evidence``,
    ``map_peak_evidence``; the ``LEARNED_*`` defaults for those it lacks), and its verdicts as
    :class:`SegmentScore`: point probabilities checked, their logits (the detector's own
    ``point_logits`` where it gives them) less the offset as the map's log-odds."""

    independent_returns = False
    min_points = MIN_DETECTOR_POINTS

    def __init__(self, model: Any, name: str, threads: int, metadata: dict[str, Any]) -> None:
        self.model = model
        self.name = name
        self.threads = threads
        self.log_odds_offset = float(metadata.get("map_log_odds_offset", LEARNED_LOG_ODDS_OFFSET))
        self.cell_threshold = float(metadata.get("map_cell_threshold", LEARNED_CELL_THRESHOLD))
        self.detection_evidence = float(
            metadata.get("detection_evidence", LEARNED_DETECTION_EVIDENCE)
        )
        peak = metadata.get("map_peak_evidence", LEARNED_PEAK_EVIDENCE)
        self.peak_evidence = None if peak is None else float(peak)

    def _segment_score(self, result: Any, is_damaged: bool, n: int) -> SegmentScore:
        """``result``'s verdict checked; the map's log-odds are its ``point_logits`` where it
        has them (the raster scorer's), else the logit of its probabilities, less the
        offset."""
        given = np.asarray(result.point_scores).ravel()
        if len(given) != n:
            raise ValueError(
                f"detector {self.name!r} gave {len(given)} point scores for a cloud of {n} points"
            )
        low, high = given.min(initial=0.0), given.max(initial=0.0)  # NaN if any is NaN
        if not (np.isfinite(low) and np.isfinite(high) and np.isfinite(float(result.score))):
            raise ValueError(f"detector {self.name!r} gave NaN or infinite scores")
        if low < 0.0 or high > 1.0:
            raise ValueError(
                f"detector {self.name!r} gave point scores outside [0, 1]; point_scores must be "
                "probabilities of damage"
            )
        logits = getattr(result, "point_logits", None)
        if logits is None:
            log_odds = logit(given.astype(np.float64), POINT_LOG_ODDS_LIMIT)
        else:
            logits = np.asarray(logits, np.float64).reshape(n)
            if np.isnan(logits.min(initial=0.0)):
                raise ValueError(f"detector {self.name!r} gave NaN point logits")
            log_odds = np.clip(logits, -POINT_LOG_ODDS_LIMIT, POINT_LOG_ODDS_LIMIT)
        log_odds -= self.log_odds_offset
        depths = getattr(result, "point_depths", None)
        return SegmentScore(
            float(result.score),
            is_damaged,
            np.asarray(given, np.float32),
            np.clip(log_odds, -POINT_LOG_ODDS_LIMIT, POINT_LOG_ODDS_LIMIT, out=log_odds),
            None if depths is None else np.asarray(depths, np.float32).reshape(n),
        )


class BatchDetector(LearnedSegmentDetector):
    """Adapter for any object with the detector protocol's ``score_batch`` (sensor frame).

    A :class:`detector.scoring.Detector` scores each chunk from ``resamples`` canonical
    resamples (``InspectStationConfig.detector_resamples``; None: its checkpoint's
    ``map_resamples``, else its own setting), the resamples after the first only where the
    first reaches ``resample_gate`` (``detector_resample_gate``; None: its checkpoint's
    ``map_resample_gate``, else its own); the caller's object is not changed.
    """

    context_scores = False
    """Each return is scored once, in its own chunk; a chunk's context only shapes its
    patches (``context_scores`` of :func:`~detector.scan_scoring.score_in_chunks`)."""

    def __init__(
        self,
        model: Any,
        name: str = "pointnet",
        threads: int = 1,
        chunk_points: int | None = None,
        resamples: int | None = None,
        resample_gate: float | None = None,
    ) -> None:
        from detector.scoring import Detector

        metadata = getattr(model, "metadata", None) or {}
        if isinstance(model, Detector):
            model = _with_map_scoring(model, resamples, resample_gate)
        super().__init__(model, name, threads, metadata)
        # The env needs damage scores only: skip the shipped detector's classifier.
        self._options = {"classify": False} if isinstance(model, Detector) else {}
        # The flag threshold the checkpoint stores for its map_resamples (and gate), where the
        # env scores with them; else the detector's own, calibrated on one resample.
        stored = metadata.get("map_segment_threshold")
        scored_with = getattr(getattr(model, "config", None), "resamples", None)
        if scored_with != int(metadata.get("map_resamples", 1)):
            stored = None
        threshold = float(stored if stored is not None else getattr(model, "threshold", 0) or 0)
        self.threshold = threshold if threshold > 0 else None
        self.point_scale = threshold if threshold > 0 else 1.0
        # The shipped kind is scored chunk by chunk (detector.scan_scoring.SEGMENT_CHUNK_*,
        # overridden by the checkpoint's map_chunk_points / map_chunk_extent, then by
        # chunk_points: InspectStationConfig.detector_chunk_points, 0 for whole segments).
        if chunk_points is None:
            chunk_points = int(metadata.get("map_chunk_points", SEGMENT_CHUNK_POINTS))
        self.chunk_points: int | None = (
            chunk_points if isinstance(model, Detector) and chunk_points > 0 else None
        )
        """Most returns of a chunk a segment is scored in (None: whole segments)."""
        self.chunk_extent = float(metadata.get("map_chunk_extent", SEGMENT_CHUNK_EXTENT))
        """Largest span of a chunk, metres."""
        # chunked scores carry no verdict of their own, and a stored threshold overrides it
        self._flags_from_score = self.threshold is not None and (
            stored is not None or self.chunk_points is not None
        )

    def score_segments(
        self, station: Station, scan: Scan, segments: list[Segment]
    ) -> list[SegmentScore]:
        if not segments:
            return []
        clouds = [scan.points_sensor[s.index] for s in segments]
        with torch_threads(self.threads):
            if self.chunk_points is None:
                results = self.model.score_batch(clouds, **self._options)
            else:
                results = score_in_chunks(
                    self.model,
                    clouds,
                    self.chunk_points,
                    self.chunk_extent,
                    context_scores=self.context_scores,
                )
        if len(results) != len(segments):
            raise ValueError(
                f"detector {self.name!r} returned {len(results)} scores for {len(segments)} clouds"
            )
        return [
            self._segment_score(r, self._is_damaged(r), len(s))
            for r, s in zip(results, segments, strict=True)
        ]

    def _is_damaged(self, result: Any) -> bool:
        """A segment's flag: its score above the env's threshold where the checkpoint stores
        one or the segment was scored in chunks, else the detector's own verdict."""
        if self._flags_from_score:
            return float(result.score) > float(self.threshold or 0.0)
        return bool(result.is_damaged)


class RasterSegmentDetector(LearnedSegmentDetector):
    """The raster scorer (:class:`detector.raster.RasterDetector`): each segment's returns
    judged in the scan's range image, placed there by their ray indices; map settings from
    the checkpoint's metadata as for :class:`BatchDetector`."""

    def __init__(self, model: Any, name: str = "raster", threads: int = 1) -> None:
        super().__init__(model, name, threads, model.metadata)
        self.threshold = float(model.threshold)
        self.point_scale = float(model.threshold)

    def score_segments(
        self, station: Station, scan: Scan, segments: list[Segment]
    ) -> list[SegmentScore]:
        raster, lidar = self.model.raster, scan.config
        grid = (lidar.rows, lidar.cols, lidar.h_fov, lidar.v_fov)
        if grid != (raster.rows, raster.cols, raster.h_fov, raster.v_fov):
            raise ValueError(
                f"detector {self.name!r} reads a {raster.rows} x {raster.cols} raster over "
                f"{raster.h_fov:.4f} x {raster.v_fov:.4f} rad, but the LiDAR has "
                f"rows={lidar.rows}, cols={lidar.cols}, h_fov={lidar.h_fov:.4f}, "
                f"v_fov={lidar.v_fov:.4f}; train one for this LiDAR or use detector='pointnet'"
            )
        with torch_threads(self.threads):
            results = self.model.score_batch(
                [scan.points_sensor[s.index] for s in segments],
                [scan.ray_index[s.index] for s in segments],
            )
        return [
            self._segment_score(r, bool(r.is_damaged), len(s))
            for r, s in zip(results, segments, strict=True)
        ]


def _with_map_scoring(model: Any, resamples: int | None, resample_gate: float | None) -> Any:
    """``model`` (a :class:`detector.scoring.Detector`) with the resamples and gate the env
    scores with: those given, else its checkpoint's ``map_resamples`` and
    ``map_resample_gate``, else its own."""
    metadata = model.metadata
    changes: dict[str, Any] = {}
    if resamples is None:
        resamples = metadata.get("map_resamples")
    if resamples is not None and resamples != model.config.resamples:
        changes["resamples"] = int(resamples)
    if resample_gate is None:
        resample_gate = metadata.get("map_resample_gate")
    if resample_gate is not None and resample_gate != model.config.resample_gate:
        changes["resample_gate"] = float(resample_gate)
    return model.with_scoring(**changes) if changes else model


def resolve_detector(
    value: Any,
    min_site_returns: int,
    range_noise: float,
    nominal_sigmas: float,
    threads: int = 1,
    device: str = "auto",
    chunk_points: int | None = None,
    resamples: int | None = None,
    resample_gate: float | None = None,
) -> SegmentDetector:
    """The detector a config's ``detector`` field names (see the module docstring).

    ``device`` (``auto``, ``cpu``, ``cuda``) is where a learned detector loaded here runs; a
    detector object is used where it already is. ``chunk_points``, ``resamples`` and
    ``resample_gate``: see :class:`BatchDetector` (None: the checkpoint's or the default;
    chunk_points 0: whole segments).
    """
    options: dict[str, Any] = {
        "chunk_points": chunk_points,
        "resamples": resamples,
        "resample_gate": resample_gate,
    }
    from detector.raster import RasterDetector

    if isinstance(value, RasterDetector):
        return _raster(value, type(value).__name__, threads, min_site_returns)
    if hasattr(value, "score_batch"):
        return _learned(value, type(value).__name__, threads, min_site_returns, **options)
    if value == "oracle":
        return OracleDetector(min_site_returns)
    if value == "nominal":
        return NominalDetector(range_noise, nominal_sigmas)
    import detector

    if value == "pointnet":
        try:
            model = detector.load(device=device)
        except FileNotFoundError as error:
            raise FileNotFoundError(
                f"{error}. Until the shipped detector exists, pass detector='oracle' or "
                "detector='nominal' (or a checkpoint path) to InspectStation-v1"
            ) from None
        return _learned(model, "pointnet", threads, min_site_returns, **options)
    if value == "raster":
        return _raster(detector.load_raster(device=device), "raster", threads, min_site_returns)
    if detector.checkpoint_kind(Path(value)) == "raster":
        raster = detector.load_raster(Path(value), device)
        return _raster(raster, str(value), threads, min_site_returns)
    model = detector.load(Path(value), device)
    return _learned(model, str(value), threads, min_site_returns, **options)


def labelling_min_damage_points(metadata: dict[str, Any] | None) -> int | None:
    """The returns on damage that made a training segment "damaged", as the checkpoint's
    training data recorded its labelling rule (``data_meta.generator.min_damage_points``, see
    :class:`inspect_env.captures.CaptureConfig`); None where it recorded none."""
    data_meta = (metadata or {}).get("data_meta") or {}
    generator = data_meta.get("generator") if isinstance(data_meta, dict) else None
    value = generator.get("min_damage_points") if isinstance(generator, dict) else None
    return int(value) if isinstance(value, int) and not isinstance(value, bool) else None


def check_labelling(metadata: dict[str, Any] | None, min_site_returns: int, name: str) -> None:
    """Warn when a learned detector was trained on segments labelled by another rule than the
    env's ``min_site_returns`` (both values named): its flags then answer another question."""
    trained = labelling_min_damage_points(metadata)
    if trained is not None and trained != min_site_returns:
        warnings.warn(
            f"detector {name!r} was trained on captures that call a segment damaged from "
            f"min_damage_points={trained} returns on damage, but the env finds a site from "
            f"min_site_returns={min_site_returns}; pass min_site_returns={trained} to match, "
            "or retrain on captures with the env's value",
            UserWarning,
            stacklevel=3,
        )


def _learned(
    model: Any,
    name: str,
    threads: int,
    min_site_returns: int,
    chunk_points: int | None,
    resamples: int | None,
    resample_gate: float | None,
) -> BatchDetector:
    check_labelling(getattr(model, "metadata", None), min_site_returns, name)
    return BatchDetector(model, name, threads, chunk_points, resamples, resample_gate)


def _raster(model: Any, name: str, threads: int, min_site_returns: int) -> RasterSegmentDetector:
    check_labelling(model.metadata, min_site_returns, name)
    return RasterSegmentDetector(model, name, threads)
