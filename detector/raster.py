"""Damage read from the LiDAR's raster: each return judged against its neighbours in the scan.

A LiDAR scan is a range image: a return's neighbours on the surface are the adjacent pixels,
so no sampling, sorting or gathering is needed to find them. For every return of a segment
(one component's returns of one scan) :func:`raster_features` fits a plane to the other
returns of square windows around it (three sizes; a least-squares fit of ``1 / r`` over the
rays' directions, exact for a plane at any tilt) and keeps how far the return lies beyond
it along its ray: a dent lies farther than its surroundings predict, a convex skin nearer.
A small convolutional network (:class:`RasterNet`) reads those residuals with how full each
window is and the incidence angle, and gives every return a damage logit; a segment's score
is the sigmoid of the mean of its :data:`TOP_K` largest, and a return's damage probability the
sigmoid of its logit through a Platt scaling fitted on validation returns
(:class:`RasterDetector`).

Sensor convention (:class:`Raster`): rays in a ``rows x cols`` grid spanning ``h_fov`` and
``v_fov`` radians, direction ``(cos el sin az, sin el, cos el cos az)`` in the sensor frame,
row-major (the project's LiDAR, ``inspect_env.lidar.LidarConfig``). A cloud whose pixels are
not known is placed in the raster from its directions (:meth:`Raster.pixels`).
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from detector.platt import LogitScaling
from detector.scan_io import check_cloud

SCALES = (2, 4, 8)
"""Half-widths (pixels) of the windows the local planes are fitted in."""

RESIDUAL_UNIT = 0.01
"""Residuals are given to the network in this unit (metres)."""

PAD = max(SCALES)
"""Pixels around a segment's bounding box kept in its crop."""

N_FEATURES = 2 * len(SCALES) + 2
"""Channels of :func:`raster_features`: residual and fill per scale, slope, mask."""


@dataclass(frozen=True)
class Raster:
    """The scanner's ray grid (the project's LiDAR by default)."""

    rows: int = 128
    cols: int = 128
    h_fov: float = math.radians(40.0)
    v_fov: float = math.radians(40.0)

    def pixels(self, points: np.ndarray) -> np.ndarray:
        """(N,) row-major pixel index of each sensor-frame point (N, 3) from its direction."""
        p = np.asarray(points, np.float64)
        r = np.linalg.norm(p, axis=1)
        az = np.arctan2(p[:, 0], p[:, 2])
        el = np.arcsin(np.clip(p[:, 1] / np.maximum(r, 1e-12), -1, 1))
        col = np.floor((az + self.h_fov / 2) / self.h_fov * self.cols).astype(np.int64)
        row = np.floor((el + self.v_fov / 2) / self.v_fov * self.rows).astype(np.int64)
        return np.clip(row, 0, self.rows - 1) * self.cols + np.clip(col, 0, self.cols - 1)

    def directions(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Unit ray directions (..., 3) of pixels ``(rows, cols)`` (broadcast; pixels outside
        the raster continue its angles)."""
        az = (np.asarray(cols) + 0.5) / self.cols * self.h_fov - self.h_fov / 2
        el = (np.asarray(rows) + 0.5) / self.rows * self.v_fov - self.v_fov / 2
        az, el = np.broadcast_arrays(az, el)
        return np.stack([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)], -1)


def segment_image(
    ranges: np.ndarray, pixels: np.ndarray, raster: Raster
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """A segment's range image cropped to its pixels' bounding box plus :data:`PAD`.

    Returns ``(image (H, W) float64, mask (H, W) bool, (row0, col0))``; ``row0, col0`` is the
    crop's corner in the raster (may be negative: the crop is padded with empty pixels).
    """
    row, col = np.divmod(np.asarray(pixels, np.int64), raster.cols)
    r0, c0 = int(row.min()) - PAD, int(col.min()) - PAD
    h, w = int(row.max()) - r0 + PAD + 1, int(col.max()) - c0 + PAD + 1
    image = np.zeros((h, w))
    mask = np.zeros((h, w), bool)
    image[row - r0, col - c0] = ranges
    mask[row - r0, col - c0] = True
    return image, mask, (r0, c0)


@functools.lru_cache(maxsize=8)
def _padded_directions(raster: Raster) -> np.ndarray:
    """Ray directions (rows + 2 PAD, cols + 2 PAD, 3) of the raster and a :data:`PAD` margin."""
    rows, cols = np.arange(-PAD, raster.rows + PAD), np.arange(-PAD, raster.cols + PAD)
    directions = raster.directions(rows[:, None], cols[None, :])
    directions.flags.writeable = False
    return directions


def _crop_directions(raster: Raster, row0: int, col0: int, shape: tuple[int, int]) -> np.ndarray:
    """Ray directions (H, W, 3) of the crop whose pixel (0, 0) is the raster's ``(row0, col0)``."""
    h, w = shape
    if (
        -PAD <= row0
        and row0 + h <= raster.rows + PAD
        and -PAD <= col0
        and col0 + w <= raster.cols + PAD
    ):
        return _padded_directions(raster)[row0 + PAD : row0 + PAD + h, col0 + PAD : col0 + PAD + w]
    return raster.directions(np.arange(row0, row0 + h)[:, None], np.arange(col0, col0 + w)[None, :])


def _window_canvas(
    image: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, tuple[int, int], tuple[int, int]]:
    """The image and mask on the valid pixels' bounding box plus :data:`PAD` on every side
    (empty where that leaves the image), its corner in the image and the box's shape."""
    rows, cols = np.nonzero(mask)
    top, left = int(rows.min()) - PAD, int(cols.min()) - PAD
    box = (int(rows.max()) - top - PAD + 1, int(cols.max()) - left - PAD + 1)
    shape = (box[0] + 2 * PAD, box[1] + 2 * PAD)
    if (top, left) == (0, 0) and image.shape == shape:
        return np.asarray(image, np.float64), mask, (top, left), box
    canvas, valid = np.zeros(shape), np.zeros(shape, bool)
    r0, c0 = max(top, 0), max(left, 0)
    r1, c1 = min(top + shape[0], image.shape[0]), min(left + shape[1], image.shape[1])
    canvas[r0 - top : r1 - top, c0 - left : c1 - left] = image[r0:r1, c0:c1]
    valid[r0 - top : r1 - top, c0 - left : c1 - left] = mask[r0:r1, c0:c1]
    return canvas, valid, (top, left), box


def _box_sums(integral: np.ndarray, s: int, box: tuple[int, int]) -> np.ndarray:
    """Sums over the ``(2s+1)^2`` windows centred on the canvas pixels ``[PAD, PAD + h) x
    [PAD, PAD + w)`` from the integral image (C, H + 1, W + 1) of a canvas."""
    (h, w), a, b = box, PAD - s, PAD + s + 1
    return (
        integral[:, b : b + h, b : b + w]
        - integral[:, a : a + h, b : b + w]
        - integral[:, b : b + h, a : a + w]
        + integral[:, a : a + h, a : a + w]
    )


def raster_features(
    image: np.ndarray, mask: np.ndarray, raster: Raster, corner: tuple[int, int] = (0, 0)
) -> np.ndarray:
    """(N_FEATURES, H, W) float32 features of a range image whose pixel ``(0, 0)`` is the
    raster's pixel ``corner`` (see the module docstring and :func:`segment_image`).

    Per scale ``s`` of :data:`SCALES`: the plane through the other valid returns of each
    pixel's ``(2s+1)^2`` window, fitted as ``1 / r = alpha . d`` over their ray directions
    ``d`` (linear least squares; exact for a plane, whatever its tilt), and the pixel's range
    less the plane's along its ray, in :data:`RESIDUAL_UNIT` (0 where fewer than 4
    neighbours); and the window's valid share. Then the tangent of the incidence angle on the
    middle scale's plane and the mask. Empty pixels are 0 in every channel.

    The window sums come from one integral image of the moments over the valid pixels'
    bounding box and a :data:`PAD` margin; the fit is solved on that box, in float64.
    """
    out = np.zeros((N_FEATURES, *image.shape), np.float32)
    if not mask.any():
        return out
    canvas, valid_canvas, (top, left), box = _window_canvas(image, mask)
    m = valid_canvas.astype(np.float64)
    d = _crop_directions(raster, corner[0] + top, corner[1] + left, m.shape)  # (H, W, 3)
    inverse = np.divide(m, canvas, out=np.zeros_like(m), where=valid_canvas)
    dx, dy, dz = d[..., 0] * m, d[..., 1] * m, d[..., 2] * m
    # window sums of m * (1, dd^T, d / r)
    stack = np.stack(
        [m, dx * dx, dy * dy, dz * dz, dx * dy, dx * dz, dy * dz, inverse * dx, inverse * dy,
         inverse * dz]
    )  # fmt: skip
    padded = np.zeros((len(stack), m.shape[0] + 1, m.shape[1] + 1))
    padded[:, 1:, 1:] = stack
    integral = torch.from_numpy(padded).cumsum(1).cumsum(2).numpy()  # 9x numpy's cumsum
    inner = (slice(PAD, PAD + box[0]), slice(PAD, PAD + box[1]))
    own = stack[(slice(None), *inner)]  # each pixel's own moments, left out of its fit
    di, valid, ranges = d[inner], valid_canvas[inner], canvas[inner]
    features = np.zeros((N_FEATURES, *box))
    for k, s in enumerate(SCALES):
        n, xx, yy, zz, xy, xz, yz, bx, by, bz = _box_sums(integral, s, box) - own
        # alpha = A^-1 b by cofactors (A symmetric)
        c00, c01, c02 = yy * zz - yz * yz, xz * yz - xy * zz, xy * yz - yy * xz
        c11, c12, c22 = xx * zz - xz * xz, xy * xz - xx * yz, xx * yy - xy * xy
        det = xx * c00 + xy * c01 + xz * c02
        ok = valid & (n >= 4) & (det > 1e-12 * np.maximum(xx * yy * zz, 1e-300))
        safe = np.where(ok, det, 1.0)
        ax = (c00 * bx + c01 * by + c02 * bz) / safe
        ay = (c01 * bx + c11 * by + c12 * bz) / safe
        az = (c02 * bx + c12 * by + c22 * bz) / safe
        along = ax * di[..., 0] + ay * di[..., 1] + az * di[..., 2]
        ok &= along > 0
        predicted = np.divide(1.0, along, out=np.zeros_like(along), where=ok)
        features[2 * k] = np.where(ok, ranges - predicted, 0.0) / RESIDUAL_UNIT
        features[2 * k + 1] = np.where(valid, n, 0.0) / ((2 * s + 1) ** 2 - 1)
        if s == SCALES[1]:
            norm = np.sqrt(ax * ax + ay * ay + az * az)
            cosine = np.divide(along, norm, out=np.ones_like(along), where=ok)
            tangent = np.sqrt(np.maximum(1.0 - cosine**2, 0.0)) / np.maximum(cosine, 1e-3)
            features[-2] = np.minimum(np.where(ok, tangent, 0.0), 10.0)
    features[-1] = valid
    # the box lies inside the image: it bounds the image's valid pixels
    out[:, top + PAD : top + PAD + box[0], left + PAD : left + PAD + box[1]] = features
    return out


def segment_features(
    points: np.ndarray, pixels: np.ndarray, raster: Raster
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """A segment's :func:`raster_features` on its crop (:func:`segment_image`) from its
    sensor-frame points (N, 3) and pixels (N,), and where each point lies in the crop
    (``(rows, cols)``, index arrays)."""
    ranges = np.linalg.norm(np.asarray(points, np.float64), axis=1)
    image, mask, (r0, c0) = segment_image(ranges, pixels, raster)
    row, col = np.divmod(np.asarray(pixels, np.int64), raster.cols)
    return raster_features(image, mask, raster, (r0, c0)), (row - r0, col - c0)


class RasterNet(nn.Module):
    """Per-pixel damage logits (B, H, W) from :func:`raster_features` (B, N_FEATURES, H, W):
    3 x 3 convolutions at dilations 1, 2, 4, then a 1 x 1 read-out."""

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        self.width = width
        layers: list[nn.Module] = []
        c = N_FEATURES
        for dilation in (1, 2, 4):
            layers += [nn.Conv2d(c, width, 3, padding=dilation, dilation=dilation), nn.ReLU()]
            c = width
        layers.append(nn.Conv2d(c, 1, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)[:, 0]


TOP_K = 20
"""A segment's score is the sigmoid of the mean of its this many largest return logits."""


def segment_score(return_logits: np.ndarray) -> float:
    """A segment's score from its returns' raw logits: the sigmoid of the mean of the
    :data:`TOP_K` largest."""
    top = np.sort(np.asarray(return_logits, np.float64))[-TOP_K:]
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
        # a copy in channels-last layout: the same logits (to rounding), 1.7x faster on a CPU
        layout = torch.channels_last
        self._scoring_net = copy.deepcopy(self.net).to(memory_format=layout)  # type: ignore[call-overload]
        self.threshold = float(threshold)
        self.raster = raster or Raster()
        self.metadata = dict(metadata or {})
        self.scaling = scaling or LogitScaling()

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

    @torch.no_grad()
    def score(self, points: np.ndarray, pixels: np.ndarray | None = None) -> RasterScore:
        """Score one segment: sensor-frame points (N, 3), ``N >= MIN_POINTS``, and their
        row-major pixel indices (None: from the points' directions, :meth:`Raster.pixels`).

        Points that share a pixel (a cloud that is not one raster scan) are each given that
        pixel's score, the features read from the last of them.
        """
        cloud = check_cloud(points)
        if pixels is None:
            pixels = self.raster.pixels(cloud)
        pixels = np.asarray(pixels, np.int64)
        if pixels.shape != (len(cloud),):
            raise ValueError(f"pixels must be ({len(cloud)},), got {pixels.shape}")
        n_pixels = self.raster.rows * self.raster.cols
        if pixels.min() < 0 or pixels.max() >= n_pixels:
            raise ValueError(
                f"pixels must lie in 0..{n_pixels - 1} "
                f"(a {self.raster.rows} x {self.raster.cols} raster)"
            )
        features, at = segment_features(cloud, pixels, self.raster)
        x = torch.from_numpy(features)[None].contiguous(memory_format=torch.channels_last)
        logits = self._scoring_net(x)[0].numpy()
        point_logits = logits[at].astype(np.float64)
        score = segment_score(point_logits)
        return RasterScore(
            score=score,
            is_damaged=score > self.threshold,
            point_scores=(1.0 / (1.0 + np.exp(-self.scaling(point_logits)))).astype(np.float32),
            point_depths=(features[0][at] * RESIDUAL_UNIT).astype(np.float32),
        )

    def score_batch(self, clouds, pixels=None, **_: object) -> list[RasterScore]:
        """:meth:`score` of each cloud (``pixels``: one array or None per cloud); other
        keywords of the learned detector's ``score_batch`` (``classify``...) are ignored."""
        pixels = [None] * len(clouds) if pixels is None else pixels
        return [self.score(c, p) for c, p in zip(clouds, pixels, strict=True)]
