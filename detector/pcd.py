"""Reading PCL's PCD point-cloud files (v0.5-0.7): ``ascii``, ``binary`` and ``binary_compressed``.

The format ROS and PCL write (``pcl::io::savePCDFile``, ``rosrun pcl_ros pointcloud_to_pcd``):
a text header (``FIELDS``, ``SIZE``, ``TYPE``, ``COUNT``, ``WIDTH``, ``HEIGHT``, ``VIEWPOINT``,
``POINTS``, ``DATA``) then the data. ``binary`` holds packed little-endian records, one per
point; ``binary_compressed`` holds two ``uint32`` sizes then an LZF block whose content is
field by field (every point's ``x``, then every ``y``, ...). Only ``x``, ``y``, ``z`` are kept.
No PCD reader is a well-kept dependency of this project's stack (Open3D and python-pcl are
large or unmaintained), and the format is small enough to read here.

``VIEWPOINT tx ty tz qw qx qy qz`` is the acquisition pose in the cloud's frame: its
translation is the scanner position (:attr:`PcdCloud.viewpoint`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

_DATA_KINDS = ("ascii", "binary", "binary_compressed")
_TYPES = {
    (kind, size): f"<{kind.lower()}{size}"
    for kind, sizes in (("F", (4, 8)), ("I", (1, 2, 4, 8)), ("U", (1, 2, 4, 8)))
    for size in sizes
}
"""numpy dtypes of the PCD ``TYPE`` and ``SIZE`` pairs (little-endian, as PCL writes)."""
_HEADER_LIMIT = 1 << 16
"""A header longer than this many bytes is not a PCD header."""


@dataclass(frozen=True)
class PcdCloud:
    """The ``x, y, z`` of a PCD file and where it was scanned from."""

    points: np.ndarray
    """(N, 3) float64 in the file's frame (NaN where the file has it)."""
    viewpoint: tuple[float, float, float]
    """``VIEWPOINT``'s translation: the scanner position in that frame (the origin, PCL's
    default, where the header has none)."""


def read_pcd(path: str | Path) -> PcdCloud:
    """The points and scanner position of the PCD file at ``path``.

    Raises ``ValueError`` naming the header line or the data that is wrong: a missing or
    inconsistent header field, no ``x``/``y``/``z`` field, an unknown ``DATA`` kind, or data
    shorter than the header declares (a truncated file).
    """
    header, body = _split_header(Path(path).read_bytes())
    fields = header["FIELDS"]
    missing = [axis for axis in "xyz" if axis not in fields]
    if missing:
        raise ValueError(
            f"header line FIELDS has no {', '.join(missing)} (FIELDS {' '.join(fields)})"
        )
    record = _record_dtype(header)
    columns = [fields.index(axis) for axis in "xyz"]
    n_points = _point_count(header)
    kind = header["DATA"][0].lower()
    if kind == "ascii":
        offsets = np.cumsum([0, *(record[i].shape[0] for i in range(len(fields)))])
        values = _ascii(body, n_points, int(offsets[-1]))
        points = values[:, [int(offsets[c]) for c in columns]]
    elif kind == "binary":
        if len(body) < n_points * record.itemsize:
            raise ValueError(
                f"binary data holds {len(body)} bytes, {n_points} points of {record.itemsize} "
                f"bytes need {n_points * record.itemsize} (a truncated file?)"
            )
        records = np.frombuffer(body, dtype=record, count=n_points)
        points = np.column_stack([records[f"f{c}"][:, 0] for c in columns])
    elif kind == "binary_compressed":
        points = _compressed(body, n_points, record, columns)
    else:
        raise ValueError(
            f"header line DATA is {kind!r}; PCD data is one of {', '.join(_DATA_KINDS)}"
        )
    viewpoint = (0.0, 0.0, 0.0)
    if "VIEWPOINT" in header:
        tx, ty, tz, *_ = _floats(header, "VIEWPOINT", 7)
        viewpoint = (tx, ty, tz)
    return PcdCloud(np.asarray(points, dtype=np.float64), viewpoint)


def _record_dtype(header: dict[str, list[str]]) -> np.dtype:
    """One point's record: a field per ``FIELDS`` entry (named by position, since PCL repeats
    ``_`` for padding), of its ``TYPE`` and ``SIZE``, ``COUNT`` values long."""
    fields = header["FIELDS"]
    sizes = _ints(header, "SIZE", len(fields))
    counts = _ints(header, "COUNT", len(fields)) if "COUNT" in header else [1] * len(fields)
    types = header["TYPE"]
    if len(types) != len(fields):
        raise ValueError(f"header line TYPE has {len(types)} entries for {len(fields)} FIELDS")
    return np.dtype(
        [
            (f"f{i}", _type(kind, size, name), (count,))
            for i, (name, kind, size, count) in enumerate(
                zip(fields, types, sizes, counts, strict=True)
            )
        ]
    )


def _split_header(raw: bytes) -> tuple[dict[str, list[str]], bytes]:
    """The header's lines by keyword, and the bytes after the ``DATA`` line."""
    header: dict[str, list[str]] = {}
    position = 0
    while True:
        end = raw.find(b"\n", position)
        if end < 0 or end > _HEADER_LIMIT:
            raise ValueError("not a PCD file: no 'DATA' line ends its header")
        line = raw[position:end].decode("ascii", "replace").strip()
        position = end + 1
        if not line or line.startswith("#"):
            continue
        keyword, *values = line.split()
        header[keyword.upper()] = values
        if keyword.upper() == "DATA":
            break
    for required in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "DATA"):
        if required not in header or not header[required]:
            raise ValueError(f"not a PCD file: its header has no {required} line")
    return header, raw[position:]


def _ints(header: dict[str, list[str]], key: str, n: int) -> list[int]:
    values = header.get(key, [])
    if len(values) != n or not all(v.isdigit() and int(v) > 0 for v in values):
        raise ValueError(f"header line {key} must hold {n} positive integers, got {values}")
    return [int(v) for v in values]


def _floats(header: dict[str, list[str]], key: str, n: int) -> list[float]:
    values = header[key]
    try:
        numbers = [float(v) for v in values]
    except ValueError:
        numbers = []
    if len(numbers) != n:
        raise ValueError(f"header line {key} must hold {n} numbers, got {values}")
    return numbers


def _point_count(header: dict[str, list[str]]) -> int:
    width, height = _ints(header, "WIDTH", 1)[0], _ints(header, "HEIGHT", 1)[0]
    if "POINTS" in header:
        points = _ints(header, "POINTS", 1)[0]
        if points != width * height:
            raise ValueError(
                f"header line POINTS is {points} but WIDTH x HEIGHT is {width} x {height}"
            )
    return width * height


def _type(kind: str, size: int, name: str) -> str:
    key = (kind.upper(), size)
    if key not in _TYPES:
        raise ValueError(
            f"field {name!r}: TYPE {kind} with SIZE {size} is not a PCD type "
            "(F 4/8, I or U 1/2/4/8)"
        )
    return _TYPES[key]


def _ascii(body: bytes, n_points: int, n_values: int) -> np.ndarray:
    """(n_points, n_values) float64 of the whitespace-separated ASCII data."""
    text = body.decode("ascii", "replace").split()
    if len(text) < n_points * n_values:
        raise ValueError(
            f"ascii data holds {len(text)} values, {n_points} points of {n_values} need "
            f"{n_points * n_values} (a truncated file?)"
        )
    try:
        values = np.array(text[: n_points * n_values], dtype=np.float64)
    except ValueError as error:
        raise ValueError(f"ascii data: {error}") from None
    return values.reshape(n_points, n_values)


def _compressed(body: bytes, n_points: int, record: np.dtype, columns: list[int]) -> np.ndarray:
    """(n_points, 3) of a ``binary_compressed`` body (the fields stored one after another)."""
    if len(body) < 8:
        raise ValueError("binary_compressed data is shorter than its two sizes (a truncated file?)")
    compressed, uncompressed = np.frombuffer(body[:8], dtype="<u4")
    if uncompressed != n_points * record.itemsize:
        raise ValueError(
            f"binary_compressed data unpacks to {uncompressed} bytes, {n_points} points of "
            f"{record.itemsize} bytes need {n_points * record.itemsize}"
        )
    if len(body) < 8 + compressed:
        raise ValueError(
            f"binary_compressed data holds {len(body) - 8} bytes of the {compressed} its size "
            "says (a truncated file?)"
        )
    data = lzf_decompress(body[8 : 8 + int(compressed)], int(uncompressed))
    # field i's block starts where its values would start in a record, times the point count
    widths = [record[i].itemsize for i in range(len(record.descr))]
    starts = n_points * np.cumsum([0, *widths])
    columns_out = []
    for c in columns:
        base, shape = record[c].subdtype or (record[c], ())
        block = np.frombuffer(data, dtype=base, count=n_points * shape[0], offset=int(starts[c]))
        columns_out.append(block.reshape(n_points, shape[0])[:, 0])
    return np.column_stack(columns_out)


def lzf_decompress(data: bytes, size: int) -> bytes:
    """LZF (liblzf, what PCL compresses with) ``data`` decompressed to exactly ``size`` bytes.

    A control byte below 32 starts a run of ``ctrl + 1`` literal bytes; otherwise its top
    three bits are a back-reference length (7: one more length byte follows) and the rest,
    with the next byte, the distance back minus one.
    """
    out = bytearray()
    i, n = 0, len(data)
    try:
        while i < n:
            ctrl = data[i]
            i += 1
            if ctrl < 32:  # a literal run
                if i + ctrl + 1 > n:
                    raise IndexError
                out += data[i : i + ctrl + 1]
                i += ctrl + 1
                continue
            length = ctrl >> 5
            if length == 7:
                length += data[i]
                i += 1
            distance = ((ctrl & 0x1F) << 8) + data[i] + 1
            i += 1
            if distance > len(out):
                raise ValueError("binary_compressed data: a back-reference points before the start")
            length += 2
            start = len(out) - distance
            while length > 0:  # a reference may overlap what it writes: a distance at a time
                piece = out[start : start + min(length, distance)]
                out += piece
                length -= len(piece)
    except IndexError:
        raise ValueError(
            "binary_compressed data ends inside an LZF run (a truncated file?)"
        ) from None
    if len(out) != size:
        raise ValueError(f"binary_compressed data unpacks to {len(out)} bytes, not {size}")
    return bytes(out)
