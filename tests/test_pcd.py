"""PCD files (PCL's format) read as clouds: ASCII, binary with padding, LZF-compressed."""

import json
import struct

import numpy as np
import pytest
import torch

from detector.__main__ import main
from detector.checkpoint import save_detector
from detector.pcd import lzf_decompress, read_pcd
from detector.scan_io import read_cloud, read_scan
from detector.scoring import Detector, DetectorNet
from tests.test_detector import TINY

POINTS = np.random.default_rng(0).uniform(-2, 2, size=(40, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("detector")
    return save_detector(folder / "det.pt", Detector(DetectorNet(TINY), threshold=0.5), {})


def _header(fields: str, size: str, type_: str, count: str, n: int, data: str) -> bytes:
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {fields}\nSIZE {size}\nTYPE {type_}\nCOUNT {count}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 1.5 -2 0.25 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


def _literal_lzf(data: bytes) -> bytes:
    """``data`` as a valid LZF stream of literal runs only (a run: its length - 1, then it)."""
    runs = [data[i : i + 32] for i in range(0, len(data), 32)]
    return b"".join(bytes([len(run) - 1]) + run for run in runs)


def test_an_ascii_pcd_reads_its_xyz_and_viewpoint(tmp_path):
    rows = "\n".join(f"{x!r} {y!r} {z!r} 4.2e6" for x, y, z in POINTS.tolist())
    path = tmp_path / "scan.pcd"
    path.write_bytes(
        _header("x y z rgb", "4 4 4 4", "F F F F", "1 1 1 1", 40, "ascii") + rows.encode()
    )
    np.testing.assert_array_equal(read_pcd(path).points, POINTS.astype(np.float64))
    assert read_pcd(path).viewpoint == (1.5, -2.0, 0.25)
    assert read_scan(path).scanner == (1.5, -2.0, 0.25)
    np.save(tmp_path / "scan.npy", POINTS)
    assert read_scan(tmp_path / "scan.npy").scanner is None  # an array records no scanner


def test_a_binary_pcd_with_padding_and_other_fields_reads_its_xyz(tmp_path):
    # PCL's padded layout: x y z, 4 padding bytes, then an intensity and a uint16 ring
    records = b"".join(struct.pack("<fff4xfH", *p, 7.0, 3) for p in POINTS.tolist())
    header = _header(
        "x y z _ intensity ring", "4 4 4 1 4 2", "F F F U F U", "1 1 1 4 1 1", 40, "binary"
    )
    path = tmp_path / "scan.pcd"
    path.write_bytes(header + records)
    np.testing.assert_array_equal(read_cloud(path), POINTS.astype(np.float64))
    path.write_bytes(header + records[:-5])
    with pytest.raises(
        ValueError, match=r"scan.pcd: .*binary data holds 875 bytes, 40 points of 22 bytes need 880"
    ):
        read_cloud(path)


def test_a_compressed_pcd_reads_its_fields_stored_one_after_another(tmp_path):
    intensity = np.arange(40, dtype=np.float64)  # F 8, before z: the blocks differ in width
    planes = POINTS[:, 0].tobytes() + POINTS[:, 1].tobytes() + intensity.tobytes()
    planes += POINTS[:, 2].tobytes()
    packed = _literal_lzf(planes)
    header = _header("x y intensity z", "4 4 8 4", "F F F F", "1 1 1 1", 40, "binary_compressed")
    path = tmp_path / "scan.pcd"
    path.write_bytes(header + struct.pack("<II", len(packed), len(planes)) + packed)
    np.testing.assert_array_equal(read_cloud(path), POINTS.astype(np.float64))
    path.write_bytes(header + struct.pack("<II", len(packed), len(planes)) + packed[:100])
    with pytest.raises(ValueError, match="holds 100 bytes of the .* truncated"):
        read_cloud(path)


def test_lzf_back_references_copy_what_came_before_even_where_they_overlap():
    # "abc"; 9 bytes from 3 back (length field 7 and 0 more: the copy overlaps what it
    # writes); "xy"; 3 bytes from 3 back
    stream = bytes([2]) + b"abc" + bytes([0xE0, 0, 2]) + bytes([1]) + b"xy" + bytes([0x20, 2])
    assert lzf_decompress(stream, 17) == b"abcabcabcabc" + b"xy" + b"cxy"
    with pytest.raises(ValueError, match="before the start"):
        lzf_decompress(bytes([0]) + b"a" + bytes([0x20, 5]), 4)
    with pytest.raises(ValueError, match="ends inside an LZF run"):
        lzf_decompress(bytes([5]) + b"ab", 6)
    with pytest.raises(ValueError, match="unpacks to 3 bytes, not 4"):
        lzf_decompress(bytes([2]) + b"abc", 4)


XYZ = _header("x y z", "4 4 4", "F F F", "1 1 1", 40, "ascii")


@pytest.mark.parametrize(
    ("header", "message"),
    [
        (b"VERSION 0.7\nFIELDS x y z\n", "no 'DATA' line"),
        (_header("x y", "4 4", "F F", "1 1", 40, "ascii"), "FIELDS has no z"),
        (_header("x y z", "4 4", "F F F", "1 1 1", 40, "ascii"), "SIZE must hold 3 positive"),
        (_header("x y z", "4 4 3", "F F F", "1 1 1", 40, "ascii"), "'z': TYPE F with SIZE 3"),
        (XYZ.replace(b"DATA ascii", b"DATA lzma"), "DATA is 'lzma'; PCD data is one of"),
        (XYZ.replace(b"POINTS 40", b"POINTS 41"), "POINTS is 41 but WIDTH x HEIGHT is 40 x 1"),
        (XYZ + b"1 2 3\n", "ascii data holds 3 values, 40 points of 3 need 120"),
    ],
)
def test_bad_pcd_files_are_refused_naming_the_header_line(tmp_path, header, message):
    path = tmp_path / "bad.pcd"
    path.write_bytes(header)
    with pytest.raises(ValueError, match=f"bad.pcd: cannot read it as PCD: .*{message}"):
        read_cloud(path)


def test_the_score_command_takes_the_scanner_from_a_pcds_viewpoint(tmp_path, checkpoint):
    records = b"".join(struct.pack("<fff", *p) for p in POINTS.tolist())
    scan = tmp_path / "scan.pcd"
    scan.write_bytes(_header("x y z", "4 4 4", "F F F", "1 1 1", 40, "binary") + records)
    args = ["score", str(scan), "--checkpoint", str(checkpoint), "--device", "cpu"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert json.loads((tmp_path / "a" / "scan.json").read_text())["config"]["sensor"] == [
        1.5,
        -2.0,
        0.25,
    ]
    assert main([*args, "--out", str(tmp_path / "b"), "--sensor", "0", "0", "0"]) == 0
    assert json.loads((tmp_path / "b" / "scan.json").read_text())["config"]["sensor"] == [
        0.0,
        0.0,
        0.0,
    ]


def test_an_organised_pcds_missing_returns_are_refused_or_dropped_when_asked(tmp_path, checkpoint):
    grid = POINTS.copy()
    grid[[3, 17, 18]] = np.nan  # returns the sensor missed, as an organised cloud keeps them
    records = b"".join(struct.pack("<fff", *p) for p in grid.tolist())
    header = _header("x y z", "4 4 4", "F F F", "1 1 1", 40, "binary")
    scan = tmp_path / "scan.pcd"
    scan.write_bytes(header.replace(b"WIDTH 40\nHEIGHT 1", b"WIDTH 20\nHEIGHT 2") + records)
    with pytest.raises(ValueError, match="3 of 40 points have NaN .* --drop-nonfinite"):
        read_cloud(scan)
    kept = read_scan(scan, drop_nonfinite=True)
    assert kept.dropped == 3
    np.testing.assert_array_equal(kept.points, np.delete(POINTS, [3, 17, 18], axis=0))
    args = ["score", str(scan), "--out", str(tmp_path / "o"), "--checkpoint", str(checkpoint)]
    assert main([*args, "--device", "cpu"]) == 2  # refused, naming the problem
    assert main([*args, "--device", "cpu", "--drop-nonfinite"]) == 0
    summary = json.loads((tmp_path / "o" / "scan.json").read_text())
    assert summary["n_points"] == 37 and summary["n_points_dropped"] == 3
