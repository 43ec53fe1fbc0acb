"""The raster scorer's features: each return of a segment judged against its neighbours in
the scan's range image.

A LiDAR scan is a range image: a return's neighbours on the surface are the adjacent pixels,
so no sampling, sorting or gathering is needed to find them. For every return of a segment
(one component's returns of one scan) :func:`raster_features` fits a plane to the other
returns of square windows around it (three sizes; a least-squares fit of ``1 / r`` over the
rays' directions, exact for a plane at any tilt) and keeps how far the return lies beyond
it along its ray: a dent lies farther than its surroundings predict, a convex skin nearer.
With how full each window is, the incidence angle and the mask, these are the
:data:`N_FEATURES` channels the network of :mod:`detector.raster` reads.

Sensor convention (:class:`Raster`): rays in a ``rows x cols`` grid spanning ``h_fov`` and
``v_fov`` radians, direction ``(cos el sin az, sin el, cos el cos az)`` in the sensor frame,
row-major (the project's LiDAR, ``inspect_env.lidar.LidarConfig``). A cloud whose pixels are
not known is placed in the raster from its directions (:meth:`Raster.pixels`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from detector.compiled import jit

SCALES = (2, 4, 8)
"""Half-widths (pixels) of the windows the local planes are fitted in."""

_SCALES = np.array(SCALES, np.int64)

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
    image, mask, corner, _ = _segment_crop(ranges, pixels, raster)
    return image, mask, corner


def index_array(values: np.ndarray) -> np.ndarray:
    """``values`` as an int32 or int64 array (the kernels read either; other dtypes are
    converted to int64)."""
    values = np.asarray(values)
    return values if values.dtype in (np.int32, np.int64) else values.astype(np.int64)


def _segment_crop(
    ranges: np.ndarray, pixels: np.ndarray, raster: Raster
) -> tuple[np.ndarray, np.ndarray, tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """:func:`segment_image` and where each return lies in the crop (``(rows, cols)``), from
    two compiled passes over the returns; pixels outside the raster are a ``ValueError``."""
    pixels, ranges = index_array(pixels), np.asarray(ranges, np.float64)
    if pixels.ndim != 1 or len(pixels) == 0 or ranges.shape != pixels.shape:
        raise ValueError(
            f"a segment needs one range per pixel, at least one: got ranges {ranges.shape} "
            f"and pixels {pixels.shape}"
        )
    rows, cols = np.empty(len(pixels), np.int64), np.empty(len(pixels), np.int64)
    low, high, first_row, last_row, first_col, last_col = _pixel_places(
        pixels, raster.cols, rows, cols
    )
    if low < 0 or high >= raster.rows * raster.cols:
        raise ValueError(
            f"pixels must lie in 0..{raster.rows * raster.cols - 1} "
            f"(a {raster.rows} x {raster.cols} raster)"
        )
    r0, c0 = int(first_row) - PAD, int(first_col) - PAD
    shape = (int(last_row) - r0 + PAD + 1, int(last_col) - c0 + PAD + 1)
    image, mask = np.zeros(shape), np.zeros(shape, bool)
    _fill_image(ranges, rows, cols, r0, c0, image, mask)
    return image, mask, (r0, c0), (rows, cols)


@jit
def _ranges(points):  # pragma: no cover
    """(N,) float64 range of each point (N, 3), summed as ``np.linalg.norm(p, axis=1)`` sums
    it (``(x^2 + y^2) + z^2`` in float64), so the same to the bit; the square roots in a loop
    of their own, which vectorises."""
    out = np.empty(points.shape[0])
    for k in range(points.shape[0]):
        x, y, z = np.float64(points[k, 0]), np.float64(points[k, 1]), np.float64(points[k, 2])
        out[k] = (x * x + y * y) + z * z
    for k in range(out.shape[0]):
        out[k] = np.sqrt(out[k])
    return out


@jit
def _pixel_places(pixels, cols, rows_out, columns_out):  # pragma: no cover
    """Write the row and column of each row-major pixel of ``pixels`` (N,), N >= 1, into
    ``rows_out`` and ``columns_out``, and return ``(lowest pixel, highest pixel, first row,
    last row, first column, last column)`` (the places are meaningless where the lowest pixel
    is negative). The row is ``pixel * (1 / cols)`` truncated and corrected by one where that
    rounds across a multiple: the same as ``pixel // cols`` for pixels >= 0, without an
    integer division a return. The first and last rows are the lowest and highest pixels'."""
    inverse = 1.0 / cols
    low, high = pixels[0], pixels[0]
    col0, col1 = cols, -1
    for k in range(pixels.shape[0]):
        p = pixels[k]
        low, high = min(low, p), max(high, p)
        row = np.int64(p * inverse)
        if row * cols > p:
            row -= 1
        elif (row + 1) * cols <= p:
            row += 1
        col = p - row * cols
        rows_out[k], columns_out[k] = row, col
        col0, col1 = min(col0, col), max(col1, col)
    return low, high, low // cols, high // cols, col0, col1


@jit
def _fill_image(ranges, rows, columns, row0, col0, image, mask):  # pragma: no cover
    """Write each return's range into ``image`` and ``mask`` at its place less ``(row0,
    col0)``, and shift ``rows`` and ``columns`` by as much (in place)."""
    for k in range(rows.shape[0]):
        row, col = rows[k] - row0, columns[k] - col0
        image[row, col] = ranges[k]
        mask[row, col] = True
        rows[k], columns[k] = row, col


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
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """The image and mask on the valid pixels' bounding box plus :data:`PAD` on every side
    (empty where that leaves the image), and its corner in the image."""
    rows, cols = np.nonzero(mask)
    top, left = int(rows.min()) - PAD, int(cols.min()) - PAD
    shape = (int(rows.max()) - top + PAD + 1, int(cols.max()) - left + PAD + 1)
    if (top, left) == (0, 0) and image.shape == shape:
        return np.asarray(image, np.float64), mask, (top, left)
    canvas, valid = np.zeros(shape), np.zeros(shape, bool)
    r0, c0 = max(top, 0), max(left, 0)
    r1, c1 = min(top + shape[0], image.shape[0]), min(left + shape[1], image.shape[1])
    canvas[r0 - top : r1 - top, c0 - left : c1 - left] = image[r0:r1, c0:c1]
    valid[r0 - top : r1 - top, c0 - left : c1 - left] = mask[r0:r1, c0:c1]
    return canvas, valid, (top, left)


N_MOMENTS = 10
"""Window sums a plane fit needs: the count, the six of ``d d^T`` and the three of ``d / r``."""


@jit
def _plane_features(ranges, valid, directions, scales, out, top, left):  # pragma: no cover
    """:func:`raster_features` of a canvas (H, W) whose box ``[PAD, H - PAD) x [PAD, W - PAD)``
    holds every valid pixel: writes each valid pixel ``(i, j)``'s features into ``out[:, top +
    i, left + j]`` (the rest of ``out`` must be zero). The sums have a fixed order: the
    integral image down the rows, then along them; a window's sum ``((I[b, b] - I[a, b]) -
    I[b, a]) + I[a, a]``, less the pixel's own moments (``docs/dev/compiled-kernels.md``)."""
    height, width = ranges.shape
    integral = np.zeros((height + 1, width + 1, N_MOMENTS))
    column = np.zeros((width + 1, N_MOMENTS))  # the image summed down the rows so far
    for i in range(height):
        for j in range(width):
            if valid[i, j]:
                dx, dy, dz = directions[i, j, 0], directions[i, j, 1], directions[i, j, 2]
                inverse = 1.0 / ranges[i, j]
                moments = (1.0, dx * dx, dy * dy, dz * dz, dx * dy, dx * dz, dy * dz,
                           inverse * dx, inverse * dy, inverse * dz)  # fmt: skip
                for c in range(N_MOMENTS):
                    column[j + 1, c] += moments[c]
            for c in range(N_MOMENTS):
                integral[i + 1, j + 1, c] = integral[i + 1, j, c] + column[j + 1, c]
    sums = np.empty(N_MOMENTS)
    for i in range(PAD, height - PAD):
        for j in range(PAD, width - PAD):
            if not valid[i, j]:
                continue
            dx, dy, dz = directions[i, j, 0], directions[i, j, 1], directions[i, j, 2]
            inverse = 1.0 / ranges[i, j]
            own = (1.0, dx * dx, dy * dy, dz * dz, dx * dy, dx * dz, dy * dz,
                   inverse * dx, inverse * dy, inverse * dz)  # fmt: skip
            fi, fj = top + i, left + j
            for k in range(len(scales)):
                s = scales[k]
                for c in range(N_MOMENTS):
                    sums[c] = (
                        integral[i + s + 1, j + s + 1, c]
                        - integral[i - s, j + s + 1, c]
                        - integral[i + s + 1, j - s, c]
                        + integral[i - s, j - s, c]
                    ) - own[c]
                n, xx, yy, zz, xy, xz, yz, bx, by, bz = (
                    sums[0], sums[1], sums[2], sums[3], sums[4],
                    sums[5], sums[6], sums[7], sums[8], sums[9],
                )  # fmt: skip
                c00, c01, c02 = yy * zz - yz * yz, xz * yz - xy * zz, xy * yz - yy * xz
                c11, c12, c22 = xx * zz - xz * xz, xy * xz - xx * yz, xx * yy - xy * xy
                det = xx * c00 + xy * c01 + xz * c02
                ok = n >= 4 and det > 1e-12 * max(xx * yy * zz, 1e-300)
                # the plane's alpha is (ax, ay, az) / det; det > 0 where ok
                ax = c00 * bx + c01 * by + c02 * bz
                ay = c01 * bx + c11 * by + c12 * bz
                az = c02 * bx + c12 * by + c22 * bz
                along = ax * dx + ay * dy + az * dz
                ok = ok and along > 0
                residual = (ranges[i, j] - det / along) / RESIDUAL_UNIT if ok else 0.0
                out[2 * k, fi, fj] = residual
                out[2 * k + 1, fi, fj] = n / ((2 * s + 1) ** 2 - 1)
                if k == 1:
                    tangent = 0.0
                    if ok:
                        cosine = along / np.sqrt(ax * ax + ay * ay + az * az)
                        tangent = np.sqrt(max(1.0 - cosine * cosine, 0.0)) / max(cosine, 1e-3)
                    out[N_FEATURES - 2, fi, fj] = min(tangent, 10.0)
            out[N_FEATURES - 1, fi, fj] = 1.0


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
    bounding box and a :data:`PAD` margin; the fit is solved in float64 (a compiled kernel,
    :mod:`detector.compiled`).
    """
    out = np.zeros((N_FEATURES, *image.shape), np.float32)
    if not mask.any():
        return out
    canvas, valid, (top, left) = _window_canvas(image, mask)
    _canvas_features(canvas, valid, raster, (corner[0] + top, corner[1] + left), out, top, left)
    return out


def _canvas_features(
    canvas: np.ndarray,
    valid: np.ndarray,
    raster: Raster,
    corner: tuple[int, int],
    out: np.ndarray,
    top: int,
    left: int,
) -> None:
    """Write the features of a canvas (its valid pixels at least :data:`PAD` from its edges,
    its pixel ``(0, 0)`` the raster's ``corner``) into ``out`` shifted by ``(top, left)``."""
    directions = np.ascontiguousarray(_crop_directions(raster, *corner, canvas.shape))
    _plane_features(canvas, valid, directions, _SCALES, out, top, left)


def segment_features(
    points: np.ndarray, pixels: np.ndarray, raster: Raster
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """A segment's :func:`raster_features` on its crop (:func:`segment_image`) from its
    sensor-frame points (N, 3) and pixels (N,), and where each point lies in the crop
    (``(rows, cols)``, index arrays)."""
    crop = SegmentCrop.of(points, pixels, raster, PAD)
    out = np.zeros((N_FEATURES, *crop.shape), np.float32)
    crop.write_features(out)
    return out, crop.at


@dataclass(frozen=True)
class SegmentCrop:
    """A segment's range image (:func:`segment_image`) with where its returns lie, ready to
    write its features on its box plus ``margin`` pixels (at most :data:`PAD`)."""

    raster: Raster
    image: np.ndarray
    mask: np.ndarray
    corner: tuple[int, int]
    at: tuple[np.ndarray, np.ndarray]
    """Each return's ``(rows, cols)`` in the features' crop."""
    trim: int
    """Pixels of the image's :data:`PAD` margin the features leave out on each side."""

    @classmethod
    def of(cls, points: np.ndarray, pixels: np.ndarray, raster: Raster, margin: int) -> SegmentCrop:
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"a segment's points must be (N, 3), got {points.shape}")
        if points.dtype not in (np.float32, np.float64):
            points = points.astype(np.float64)
        image, mask, corner, (rows, cols) = _segment_crop(_ranges(points), pixels, raster)
        trim = PAD - margin
        return cls(raster, image, mask, corner, (rows - trim, cols - trim), trim)

    @property
    def shape(self) -> tuple[int, int]:
        """The features' crop (H, W): the box plus ``margin`` on each side."""
        return self.image.shape[0] - 2 * self.trim, self.image.shape[1] - 2 * self.trim

    def write_features(self, out: np.ndarray) -> None:
        """Write the features into ``out`` (N_FEATURES, *shape; zero beforehand, any strides)."""
        _canvas_features(
            self.image, self.mask, self.raster, self.corner, out, -self.trim, -self.trim
        )
