"""The raster scorer: a small convolutional network over each return's range-image features.

:mod:`detector.raster_features` judges every return of a segment against the planes of its
neighbours in the scan's range image. A small convolutional network (:class:`RasterNet`)
reads those residuals with how full each window is and the incidence angle, and gives every
return a damage logit; a segment's score is the sigmoid of the mean of its :data:`TOP_K`
largest, and a return's damage probability the sigmoid of its logit through a Platt scaling
fitted on validation returns (:class:`RasterDetector`). Segments scored together (a scan's,
in the environment) share one pass of the network, their crops packed on one canvas
(:meth:`RasterDetector.score_batch`).
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from detector.compiled import jit
from detector.platt import LogitScaling
from detector.raster_features import N_FEATURES, RESIDUAL_UNIT, Raster, SegmentCrop, index_array
from detector.scan_io import validate_cloud

CANVAS_PIXELS = 1 << 16
"""Most pixels of boxes :meth:`RasterDetector.score_batch` packs on one canvas (a scan's
segments together are at most the raster and its margin, about 20,000; a segment larger than
this has a canvas of its own)."""

CANVAS_QUANTUM = 16
"""A canvas's height and width are rounded up to a multiple of this many pixels (empty): the
CPU convolutions (oneDNN) build their kernels for each new input shape, about 0.8 ms a scan
where every canvas is new (the scans of new stations), and rounding keeps the shapes few
(at most 17 x 17 up to 272 pixels, each built once) for about 9 % more pixels."""


def _canvas_groups(shapes: Sequence[tuple[int, int]]) -> list[list[int]]:
    """Consecutive runs of boxes ``(h, w)`` whose areas add up to at most
    :data:`CANVAS_PIXELS` (a larger box alone)."""
    groups: list[list[int]] = []
    area = CANVAS_PIXELS + 1
    for k, (h, w) in enumerate(shapes):
        if area + h * w > CANVAS_PIXELS:
            groups.append([])
            area = 0
        groups[-1].append(k)
        area += h * w
    return groups


def _round_up(n: int, quantum: int) -> int:
    return -(-n // quantum) * quantum


def pack_boxes(
    shapes: Sequence[tuple[int, int]],
) -> tuple[tuple[int, int], list[tuple[int, int]]]:
    """Place boxes ``(h, w)`` (at least one) on one canvas without overlap: in columns as tall
    as the tallest box, tallest first, each box in the first column with room left; or the
    same in rows as wide as the widest box, whichever canvas is smaller. Returns the canvas
    ``(H, W)`` and each box's top-left ``(row, col)``."""
    (h, w), corners = _pack_in_columns([(w, h) for h, w in shapes])
    by_rows = (w, h), [(row, col) for col, row in corners]
    by_columns = _pack_in_columns(shapes)
    return min(by_columns, by_rows, key=lambda packing: packing[0][0] * packing[0][1])


def _pack_in_columns(
    shapes: Sequence[tuple[int, int]],
) -> tuple[tuple[int, int], list[tuple[int, int]]]:
    """:func:`pack_boxes` in columns only."""
    order = sorted(range(len(shapes)), key=lambda k: -shapes[k][0])
    height = shapes[order[0]][0]
    widths: list[int] = []
    filled: list[int] = []
    placed: list[tuple[int, int]] = [(0, 0)] * len(shapes)  # (row, column index)
    for k in order:
        h, w = shapes[k]
        column = next((c for c, used in enumerate(filled) if used + h <= height), len(filled))
        if column == len(filled):
            widths.append(0)
            filled.append(0)
        placed[k] = (filled[column], column)
        widths[column] = max(widths[column], w)
        filled[column] += h
    lefts = [0, *itertools.accumulate(widths)]
    return (height, lefts[-1]), [(row, lefts[column]) for row, column in placed]


class RasterNet(nn.Module):
    """Per-pixel damage logits (B, H, W) from the features (B, N_FEATURES, H, W) of
    :func:`detector.raster_features.raster_features`: a 3 x 3 convolution, then 3 x 3
    convolutions at dilations 2 and 4, then a 1 x 1 read-out. ``separable`` makes the dilated
    ones depthwise-separable (a 3 x 3 filter per channel, then a 1 x 1 mix): 2,049 weights
    instead of 5,825 at width 16, a third of the multiply-adds. ``separable_first`` makes the
    first one so too (a 3 x 3 filter per feature, then a 1 x 1 mix to ``width``): a sixth of
    its multiply-adds."""

    def __init__(
        self, width: int = 16, separable: bool = False, separable_first: bool = False
    ) -> None:
        super().__init__()
        self.width = width
        self.separable = separable
        self.separable_first = separable_first
        first: list[nn.Module] = (
            [
                nn.Conv2d(N_FEATURES, N_FEATURES, 3, padding=1, groups=N_FEATURES),
                nn.Conv2d(N_FEATURES, width, 1),
            ]
            if separable_first
            else [nn.Conv2d(N_FEATURES, width, 3, padding=1)]
        )
        layers: list[nn.Module] = [*first, nn.ReLU()]
        for dilation in (2, 4):
            if separable:
                layers += [
                    nn.Conv2d(width, width, 3, padding=dilation, dilation=dilation, groups=width),
                    nn.Conv2d(width, width, 1),
                ]
            else:
                layers.append(nn.Conv2d(width, width, 3, padding=dilation, dilation=dilation))
            layers.append(nn.ReLU())
        layers.append(nn.Conv2d(width, 1, 1))
        self.net = nn.Sequential(*layers)
        convolutions = [m for m in self.net if isinstance(m, nn.Conv2d)]
        self.radius = sum(c.dilation[0] * (c.kernel_size[0] // 2) for c in convolutions)
        """Pixels from a pixel to the farthest input its logit reads (7)."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)[:, 0]

    def inner_logits(self, features: torch.Tensor) -> torch.Tensor:
        """The logits (B, H - 2 radius, W - 2 radius) of the pixels at least :attr:`radius`
        from the edge of ``features`` (B, N_FEATURES, H, W), by unpadded convolutions: those
        of :meth:`forward` (to float32 rounding) where the input's zero padding reaches none of
        them, at less cost (no logits of the margin)."""
        x = features
        for layer in self.net:
            if isinstance(layer, nn.Conv2d):
                x = F.conv2d(
                    x, layer.weight, layer.bias, dilation=layer.dilation, groups=layer.groups
                )
            else:
                x = torch.relu_(x)
        return x[:, 0]


TOP_K = 20
"""A segment's score is the sigmoid of the mean of its this many largest return logits."""


def segment_score(return_logits: np.ndarray) -> float:
    """A segment's score from its returns' raw logits: the sigmoid of the mean of the
    :data:`TOP_K` largest."""
    logits = np.asarray(return_logits, np.float64)
    if len(logits) > TOP_K:  # the same TOP_K in the same (ascending) order as a full sort
        logits = np.partition(logits, -TOP_K)[-TOP_K:]
    top = np.sort(logits)
    return float(1.0 / (1.0 + np.exp(-top.mean())))


@dataclass(frozen=True)
class RasterScore:
    """The raster scorer's verdict on one segment."""

    score: float
    """Sigmoid of the mean of the :data:`TOP_K` largest return logits (a ranking score: the
    detector's threshold flags a share of normal validation segments)."""
    is_damaged: bool
    point_scores: np.ndarray
    """(N,) probability that each return lies on damage."""
    point_depths: np.ndarray
    """(N,) range residual against the smallest window's plane, metres (positive: farther
    than the surroundings, as a dent)."""
    point_logits: np.ndarray
    """(N,) float64 calibrated logit of each return's damage probability (``point_scores``
    before the sigmoid and its float32 rounding): the log-odds the environment's evidence map
    fuses."""


@jit
def _gather_returns(logits, residuals, rows, cols, row, col, radius):  # pragma: no cover
    """Each return's logit (float64) from the inner logits (their pixel ``(0, 0)`` the
    canvas's ``(radius, radius)``) and its depth in metres (float32, the residual channel times
    :data:`RESIDUAL_UNIT` in float32, as numpy multiplies them) at ``(rows, cols)`` of a crop
    whose corner lies at ``(row, col)`` of the canvas."""
    n = rows.shape[0]
    point_logits, depths = np.empty(n), np.empty(n, np.float32)
    unit = np.float32(RESIDUAL_UNIT)
    for k in range(n):
        i, j = rows[k] + row, cols[k] + col
        point_logits[k] = logits[i - radius, j - radius]
        depths[k] = residuals[i, j] * unit
    return point_logits, depths


class RasterDetector:
    """Scores segments of a raster scan (see the module docstring); ``threshold`` flags a
    segment's score, ``scaling`` calibrates the network's return logits (Platt scaling,
    :mod:`detector.platt`), ``metadata`` holds the training record and the map settings."""

    kind = "raster"

    def __init__(
        self,
        net: RasterNet,
        threshold: float,
        raster: Raster | None = None,
        metadata: dict | None = None,
        scaling: LogitScaling | None = None,
    ) -> None:
        self.net = net.eval()
        self.device = next(net.parameters()).device
        """Where the network runs (:meth:`to`); the features are computed on the CPU and the
        scores come back as numpy arrays either way."""
        # a copy in channels-last layout: the same logits (to rounding), 1.7x faster on a CPU
        layout = torch.channels_last
        self._scoring_net = copy.deepcopy(self.net).to(memory_format=layout)  # type: ignore[call-overload]
        self.threshold = float(threshold)
        self.raster = raster or Raster()
        self.metadata = dict(metadata or {})
        self.scaling = scaling or LogitScaling()

    def to(self, device: str | torch.device = "auto") -> RasterDetector:
        """Move the network to ``device`` (``auto``, ``cpu``, ``cuda``; see
        :func:`detector.device.resolve_device`); returns ``self``."""
        from detector.device import resolve_device

        self.device = resolve_device(device)
        self.net.to(self.device)
        self._scoring_net.to(self.device)
        return self

    def with_changes(
        self,
        *,
        threshold: float | None = None,
        metadata: dict | None = None,
        scaling: LogitScaling | None = None,
    ) -> RasterDetector:
        """A copy with the same network and raster and these parts replaced (``metadata``
        without the ``path`` its file was loaded from)."""
        kept = {k: v for k, v in self.metadata.items() if k != "path"}
        return RasterDetector(
            self.net,
            self.threshold if threshold is None else threshold,
            self.raster,
            kept if metadata is None else metadata,
            self.scaling if scaling is None else scaling,
        )

    def score(self, points: np.ndarray, pixels: np.ndarray | None = None) -> RasterScore:
        """Score one segment: sensor-frame points (N, 3), ``N >= MIN_POINTS``, and their
        row-major pixel indices (None: from the points' directions, :meth:`Raster.pixels`).

        Points that share a pixel (a cloud that is not one raster scan) are each given that
        pixel's score, the features read from the last of them.
        """
        return self.score_batch([points], [pixels])[0]

    def score_batch(
        self,
        clouds: Sequence[np.ndarray],
        pixels: Sequence[np.ndarray | None] | None = None,
        **_: object,
    ) -> list[RasterScore]:
        """:meth:`score` of each cloud (``pixels``: one array or None per cloud), in few passes
        of the network: consecutive segments' crops are packed side by side on one canvas of
        up to :data:`CANVAS_PIXELS` (:func:`pack_boxes`), their boxes the network's radius of
        empty pixels apart, so no logit reads another segment (the same scores as one at a
        time, to float32 rounding). Other keywords of the learned detector's
        ``score_batch`` (``classify``...) are ignored."""
        pixels = [None] * len(clouds) if pixels is None else pixels
        if len(pixels) != len(clouds):
            raise ValueError(
                f"pixels: one array or None per cloud, got {len(pixels)} for {len(clouds)}"
            )
        radius = self._scoring_net.radius
        crops = [
            SegmentCrop.of(*self._checked(c, p), self.raster, radius)
            for c, p in zip(clouds, pixels, strict=True)
        ]
        results: list[RasterScore] = []
        for group in _canvas_groups([crop.shape for crop in crops]):
            results += self._score_packed([crops[k] for k in group])
        return results

    @torch.no_grad()
    def _score_packed(self, crops: list[SegmentCrop]) -> list[RasterScore]:
        """The verdicts on segments' crops packed on one canvas, from one network pass."""
        radius = self._scoring_net.radius
        # neighbours share their margins: each box is placed with the margin on its top and
        # left only, and the canvas gets one more at its bottom and right
        cells = [(h - radius, w - radius) for h, w in (crop.shape for crop in crops)]
        (height, width), corners = pack_boxes(cells)
        height, width = (_round_up(n + radius, CANVAS_QUANTUM) for n in (height, width))
        canvas = np.zeros((height, width, N_FEATURES), np.float32)
        canvas = canvas.transpose(2, 0, 1)
        for crop, (row, col) in zip(crops, corners, strict=True):
            h, w = crop.shape
            crop.write_features(canvas[:, row : row + h, col : col + w])
        x = torch.from_numpy(canvas.transpose(1, 2, 0))[None].permute(0, 3, 1, 2)
        logits = self._scoring_net.inner_logits(x.to(self.device))[0].cpu().numpy()
        return [
            self._verdict(*_gather_returns(logits, canvas[0], *crop.at, row, col, radius))
            for crop, (row, col) in zip(crops, corners, strict=True)
        ]

    def _checked(
        self, points: np.ndarray, pixels: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """A segment's points (checked) and pixels (from their directions where None)."""
        cloud = validate_cloud(points)
        if pixels is None:
            pixels = self.raster.pixels(cloud)
        pixels = index_array(pixels)
        if pixels.shape != (len(cloud),):
            raise ValueError(f"pixels must be ({len(cloud)},), got {pixels.shape}")
        return cloud, pixels

    def _verdict(self, point_logits: np.ndarray, depths: np.ndarray) -> RasterScore:
        """A segment's :class:`RasterScore` from its returns' logits and depths."""
        score = segment_score(point_logits)
        calibrated = self.scaling(point_logits)
        return RasterScore(
            score=score,
            is_damaged=score > self.threshold,
            point_scores=(1.0 / (1.0 + np.exp(-calibrated))).astype(np.float32),
            point_depths=depths,
            point_logits=calibrated,
        )
