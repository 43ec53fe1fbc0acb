"""The inspect-clouds dataset format: round trip, laziness, interruption and resume, errors, PLY."""

import io
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import trimesh

from detector.dataset import (
    CHUNK_MEMBERS,
    DAMAGE_RGB,
    FORMAT,
    LABEL_MAP,
    SURFACE_RGB,
    TIERS,
    VERSION,
    CloudRecord,
    Dataset,
    DatasetView,
    DatasetWriter,
    export_ply,
    record_rng,
    resume_range,
    write_dataset,
)

GENERATOR = {"name": "test-generator", "n_points": [0, 40], "lidar": {"rows": 8, "noise": 0.002}}
SOURCES = ("full", "hpr", "slice")
SEED = 7


def random_pose(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    pose = np.eye(4)
    pose[:3, :3] = q
    pose[:3, 3] = rng.uniform(-5, 5, size=3)
    return pose


def make_record(seed: int, i: int) -> CloudRecord:
    """Record ``i`` from its own generator only (the resume contract); some tiny or empty."""
    rng = record_rng(seed, i)
    n = i % 3 if i % 4 == 0 else int(rng.integers(3, 40))  # 0, 1, 2 points every 4th record
    damaged = bool(rng.random() < 0.5)
    return CloudRecord(
        points=rng.normal(size=(n, 3)),  # float64 on purpose: stored as float32
        damage_mask=(rng.random(n) < 0.3) & damaged,
        label=int(rng.integers(0, 4)),
        damaged=damaged,
        sensor_pose=random_pose(rng) if i % 2 else np.eye(4),
        source=int(rng.integers(0, len(SOURCES))),
        tier=int(rng.integers(1, 4)) if damaged else 0,
    )


def kwargs(**changes):
    base = {"generator": GENERATOR, "seed": SEED, "sources": SOURCES, "chunk_size": 4}
    return {**base, **changes}


def write(root: Path, total: int, **changes) -> Dataset:
    with DatasetWriter(root, **kwargs(**changes)) as writer:
        for i in resume_range(writer, total):
            writer.append(make_record(writer.seed, i))
    return Dataset(root)


def assert_same_record(a: CloudRecord, b: CloudRecord) -> None:
    assert a.points.dtype == b.points.dtype == np.float32
    np.testing.assert_array_equal(a.points, b.points)
    assert a.damage_mask.dtype == b.damage_mask.dtype == np.bool_
    np.testing.assert_array_equal(a.damage_mask, b.damage_mask)
    np.testing.assert_array_equal(a.sensor_pose, b.sensor_pose)
    assert a.sensor_pose.dtype == np.float32
    assert (a.label, a.damaged, a.source, a.tier) == (b.label, b.damaged, b.source, b.tier)


def chunk_arrays(root: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for path in sorted(root.glob("chunk-*.npz")):
        with np.load(path) as npz:
            assert sorted(npz.files) == sorted(CHUNK_MEMBERS)
            out[path.name] = {name: npz[name] for name in npz.files}
    return out


def assert_same_chunks(root_a: Path, root_b: Path) -> None:
    a, b = chunk_arrays(root_a), chunk_arrays(root_b)
    assert a.keys() == b.keys()
    for name in a:
        for member in CHUNK_MEMBERS:
            assert a[name][member].dtype == b[name][member].dtype
            np.testing.assert_array_equal(a[name][member], b[name][member])


@pytest.fixture
def spy(monkeypatch):
    """Record which chunk files np.load opens and which npz members are read."""
    opened: list[str] = []
    members: list[str] = []
    real_load = np.load
    real_getitem = np.lib.npyio.NpzFile.__getitem__

    def load(file, *args, **kw):
        opened.append(Path(file).name)
        return real_load(file, *args, **kw)

    def getitem(self, key):
        members.append(key)
        return real_getitem(self, key)

    monkeypatch.setattr(np, "load", load)
    monkeypatch.setattr(np.lib.npyio.NpzFile, "__getitem__", getitem)
    return opened, members


# --------------------------------------------------------------------------- round trip


def test_round_trip(tmp_path):
    ds = write(tmp_path / "ds", 11)
    assert len(ds) == 11 and ds.complete and ds.n_chunks == 3
    assert sorted(p.name for p in ds.root.iterdir()) == [
        "chunk-000000.npz",
        "chunk-000001.npz",
        "chunk-000002.npz",
        "meta.json",
    ]
    meta = json.loads((ds.root / "meta.json").read_text())
    assert meta["format"] == FORMAT and meta["version"] == VERSION
    assert meta["label_map"] == {"cone": 0, "cube": 1, "cylinder": 2, "pyramid": 3} == LABEL_MAP
    assert meta["tiers"] == list(TIERS) and meta["sources"] == list(SOURCES)
    assert meta["generator"] == GENERATOR and meta["seed"] == SEED and meta["chunk_size"] == 4
    assert meta["complete"] is True and meta["n_records"] == 11 and "created" in meta
    expected = [make_record(SEED, i) for i in range(11)]
    assert {r.n_points for r in expected} >= {0, 1, 2}
    for i, record in enumerate(expected):
        assert_same_record(ds[i], record)
    for got, record in zip(ds, expected, strict=True):
        assert_same_record(got, record)
    assert_same_record(ds[-1], expected[-1])
    assert not ds[3].points.flags.writeable  # views of the cached chunk are read-only
    with pytest.raises(IndexError):
        ds[11]
    with pytest.raises(TypeError):
        ds[[1, 2]]
    with np.load(ds.root / "chunk-000001.npz") as npz:
        np.testing.assert_array_equal(npz["index"], [4, 5, 6, 7])
        assert npz["offsets"].shape == (5,) and npz["sensor_pose"].shape == (4, 4, 4)


def test_open_is_lazy_and_chunks_are_cached(tmp_path, spy):
    write(tmp_path / "ds", 11)
    opened, members = spy
    opened.clear()
    members.clear()
    ds = Dataset(tmp_path / "ds", cache_chunks=2)
    assert opened == ["chunk-000002.npz"] and members == ["label"]  # only the last count
    opened.clear()
    ds[0]
    ds[3]
    assert opened == ["chunk-000000.npz"] and "points" in members
    ds[5], ds[9], ds[6]  # chunks 1, 2 cached: chunk 0 dropped (LRU of 2)
    assert opened == ["chunk-000000.npz", "chunk-000001.npz", "chunk-000002.npz"]
    ds[0]
    assert opened[-1] == "chunk-000000.npz" and len(opened) == 4
    opened.clear()
    assert sum(1 for _ in Dataset(tmp_path / "ds", cache_chunks=1)) == 11
    assert opened == [f"chunk-00000{k}.npz" for k in (2, 0, 1, 2)]


def test_per_record_arrays_read_small_members_only(tmp_path, spy):
    write(tmp_path / "ds", 11)
    expected = [make_record(SEED, i) for i in range(11)]
    opened, members = spy
    members.clear()
    ds = Dataset(tmp_path / "ds")
    np.testing.assert_array_equal(ds.labels, [r.label for r in expected])
    np.testing.assert_array_equal(ds.damaged, [r.damaged for r in expected])
    np.testing.assert_array_equal(ds.sizes, [r.n_points for r in expected])
    np.testing.assert_array_equal(ds.sources, [r.source for r in expected])
    np.testing.assert_array_equal(ds.tiers, [r.tier for r in expected])
    assert ds.labels.dtype == np.int16 and ds.sizes.dtype == np.int64
    assert "points" not in members and "damage_mask" not in members
    assert not ds.labels.flags.writeable
    n_reads = len(members)
    _ = ds.labels, ds.sizes  # read once
    assert len(members) == n_reads


def test_empty_dataset(tmp_path):
    with DatasetWriter(tmp_path / "ds", **kwargs()) as writer:
        assert writer.n_done == 0
    ds = Dataset(tmp_path / "ds")
    assert len(ds) == 0 and ds.complete and ds.meta["n_records"] == 0
    assert ds.labels.shape == (0,) and ds.sizes.dtype == np.int64 and list(ds) == []


# --------------------------------------------------------------------------- interruption


class Interrupt(Exception):
    pass


def interrupted_write(root: Path, n_appended: int, total: int = 14) -> None:
    with pytest.raises(Interrupt):
        with DatasetWriter(root, **kwargs()) as writer:
            for i in resume_range(writer, total):
                if i == n_appended:
                    raise Interrupt
                writer.append(make_record(writer.seed, i))


def test_interrupted_write_keeps_complete_chunks_and_resume_matches(tmp_path):
    root = tmp_path / "ds"
    interrupted_write(root, 10)  # 2.5 chunks appended
    ds = Dataset(root)
    assert len(ds) == 8 and not ds.complete and "n_records" not in ds.meta
    assert sorted(p.name for p in root.glob("*.npz")) == ["chunk-000000.npz", "chunk-000001.npz"]
    for i in range(8):
        assert_same_record(ds[i], make_record(SEED, i))

    with DatasetWriter(root, **kwargs()) as writer:
        assert writer.n_done == 8 and writer.n_records == 8
        assert resume_range(writer, 14) == range(8, 14)
        for i in resume_range(writer, 14):
            writer.append(make_record(writer.seed, i))
    resumed = Dataset(root)
    reference = write(tmp_path / "reference", 14)
    assert len(resumed) == 14 and resumed.complete
    assert_same_chunks(root, reference.root)
    strip = {"created"}
    assert {k: v for k, v in resumed.meta.items() if k not in strip} == {
        k: v for k, v in reference.meta.items() if k not in strip
    }


def test_leftover_tmp_chunk_is_ignored_then_removed(tmp_path):
    root = tmp_path / "ds"
    interrupted_write(root, 10)
    tmp = root / ".chunk-000002.npz.tmp"
    tmp.write_bytes(b"half a zip")  # what a crash during a chunk write leaves
    (root / "notes.txt").write_text("other files are ignored")
    assert len(Dataset(root)) == 8
    with DatasetWriter(root, **kwargs()) as writer:
        assert writer.n_done == 8 and not tmp.exists()
        for i in resume_range(writer, 14):
            writer.append(make_record(writer.seed, i))
    assert_same_chunks(root, write(tmp_path / "reference", 14).root)


def test_extend_a_complete_dataset(tmp_path):
    root = tmp_path / "ds"
    write(root, 10)  # chunks of 4, 4, 2: complete
    before = (root / "chunk-000002.npz").stat().st_mtime_ns, (root / "meta.json").read_text()
    with DatasetWriter(root, **kwargs()) as writer:  # reopen and close: nothing changes
        assert writer.n_done == 10 and list(resume_range(writer, 10)) == []
    after = (root / "chunk-000002.npz").stat().st_mtime_ns, (root / "meta.json").read_text()
    assert before == after

    with pytest.raises(Interrupt):  # an interrupted extension keeps the 10 records
        with DatasetWriter(root, **kwargs()) as writer:
            writer.append(make_record(SEED, 10))
            raise Interrupt
    ds = Dataset(root)
    assert len(ds) == 10 and not ds.complete

    ds = write(root, 14)
    assert len(ds) == 14 and ds.complete and ds.meta["n_records"] == 14
    assert_same_chunks(root, write(tmp_path / "reference", 14).root)


def test_resume_range_rejects_a_smaller_total(tmp_path):
    write(tmp_path / "ds", 6)
    with DatasetWriter(tmp_path / "ds", **kwargs()) as writer:
        with pytest.raises(ValueError, match="total"):
            resume_range(writer, 5)
        with pytest.raises(ValueError, match="total"):
            resume_range(writer, -1)


def test_write_dataset_skips_records_on_disk(tmp_path):
    root = tmp_path / "ds"
    interrupted_write(root, 10)
    seen = []

    def records():
        for i in range(14):
            seen.append(i)
            yield make_record(SEED, i)

    ds = write_dataset(root, records(), **kwargs())
    assert isinstance(ds, Dataset) and len(ds) == 14 and ds.complete
    assert_same_chunks(root, write(tmp_path / "reference", 14).root)
    assert len(write_dataset(root, (make_record(SEED, i) for i in range(14)), **kwargs())) == 14


def test_closed_writer_rejects_appends(tmp_path):
    writer = DatasetWriter(tmp_path / "ds", **kwargs())
    writer.close()
    writer.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        writer.append(make_record(SEED, 0))
    with pytest.raises(TypeError):
        DatasetWriter(tmp_path / "other", **kwargs()).append("not a record")


# --------------------------------------------------------------------------- config errors


@pytest.mark.parametrize(
    ("field", "change"),
    [
        ("seed", {"seed": SEED + 1}),
        ("chunk_size", {"chunk_size": 5}),
        ("sources", {"sources": ("full", "hpr")}),
        ("generator", {"generator": {**GENERATOR, "n_points": [0, 50]}}),
    ],
)
def test_resume_with_a_different_config_names_the_field(tmp_path, field, change):
    write(tmp_path / "ds", 6)
    with pytest.raises(ValueError, match=rf"'{field}'.*overwrite=True"):
        DatasetWriter(tmp_path / "ds", **kwargs(**change))
    assert len(Dataset(tmp_path / "ds")) == 6  # untouched


def test_overwrite_replaces_the_dataset(tmp_path):
    root = tmp_path / "ds"
    write(root, 10)
    (root / "README").write_text("kept")
    with DatasetWriter(root, **kwargs(seed=SEED + 1, chunk_size=3), overwrite=True) as writer:
        assert writer.n_done == 0
        assert sorted(p.name for p in root.glob("chunk-*")) == []
        for i in resume_range(writer, 4):
            writer.append(make_record(writer.seed, i))
    ds = Dataset(root)
    assert len(ds) == 4 and ds.meta["seed"] == SEED + 1 and ds.chunk_size == 3
    assert_same_record(ds[3], make_record(SEED + 1, 3))
    assert (root / "README").read_text() == "kept"


def test_writer_refuses_foreign_folders(tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.txt").write_text("precious")
    with pytest.raises(ValueError, match="non-empty folder"):
        DatasetWriter(foreign, **kwargs(), overwrite=True)
    (foreign / "meta.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="'format'"):
        DatasetWriter(foreign, **kwargs(), overwrite=True)
    assert (foreign / "thesis.txt").read_text() == "precious"
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="not a directory"):
        DatasetWriter(tmp_path / "file", **kwargs())


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"chunk_size": 0}, "chunk_size"),
        ({"sources": "full"}, "sources"),
        ({"sources": ()}, "sources"),
        ({"sources": ("a", "a")}, "sources"),
        ({"generator": {"rows": 8}}, "generator"),
        ({"generator": {"name": "g", "bad": object()}}, "generator"),
        ({"generator": {"name": "g", "x": float("nan")}}, "generator"),
    ],
)
def test_writer_arguments_are_validated(tmp_path, change, field):
    with pytest.raises(ValueError, match=rf"DatasetWriter\.{field}"):
        DatasetWriter(tmp_path / "ds", **kwargs(**change))


def test_append_checks_source_against_the_sources(tmp_path):
    with DatasetWriter(tmp_path / "ds", **kwargs(sources=("full",))) as writer:
        record = make_record(SEED, 1)
        record = CloudRecord(record.points, record.damage_mask, 0, record.damaged, np.eye(4), 2)
        with pytest.raises(ValueError, match=r"source must be in 0\.\.0"):
            writer.append(record)


# --------------------------------------------------------------------------- open errors


def test_gap_in_chunks_raises(tmp_path):
    root = tmp_path / "ds"
    write(root, 11)
    (root / "chunk-000001.npz").unlink()
    with pytest.raises(ValueError, match=r"gap.*chunk-000001\.npz"):
        Dataset(root)
    with pytest.raises(ValueError, match=r"gap.*chunk-000001\.npz"):
        DatasetWriter(root, **kwargs())


def test_missing_last_chunk_of_a_complete_dataset_raises(tmp_path):
    root = tmp_path / "ds"
    write(root, 11)
    (root / "chunk-000002.npz").unlink()
    with pytest.raises(ValueError, match="n_records"):
        Dataset(root)


def test_extra_chunk_of_a_complete_dataset_says_extra(tmp_path):
    root = tmp_path / "ds"
    write(root, 11)
    (root / "chunk-000003.npz").write_bytes((root / "chunk-000002.npz").read_bytes())
    with pytest.raises(ValueError, match=r"n_records.*extra chunk file.*chunk-000003\.npz"):
        Dataset(root)


@pytest.mark.parametrize("damage", ["random", "truncated", "empty", "npy"])
def test_unreadable_chunk_names_the_file(tmp_path, damage):
    root = tmp_path / "ds"
    write(root, 11)
    chunk = root / "chunk-000001.npz"
    data, npy = chunk.read_bytes(), io.BytesIO()
    np.save(npy, np.zeros(3))
    content = {
        "random": np.random.default_rng(0).bytes(4096),
        "truncated": data[: len(data) // 2],
        "empty": b"",
        "npy": npy.getvalue(),
    }[damage]
    chunk.write_bytes(content)
    with pytest.raises(ValueError, match=r"cannot read chunk .*chunk-000001\.npz: truncated or"):
        len(Dataset(root).labels)


def test_non_dataset_folders_raise(tmp_path):
    with pytest.raises(FileNotFoundError):
        Dataset(tmp_path / "missing")
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match="not an inspect-clouds dataset.*meta.json"):
        Dataset(tmp_path / "plain")
    (tmp_path / "plain" / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Dataset(tmp_path / "plain")
    (tmp_path / "plain" / "meta.json").write_text(json.dumps({"format": "ply-pile"}))
    with pytest.raises(ValueError, match="not an inspect-clouds dataset.*'format'"):
        Dataset(tmp_path / "plain")


def test_future_version_raises(tmp_path):
    root = tmp_path / "ds"
    write(root, 3)
    meta = json.loads((root / "meta.json").read_text())
    (root / "meta.json").write_text(json.dumps({**meta, "version": VERSION + 1}))
    with pytest.raises(ValueError, match="newer.*'version' = 2"):
        Dataset(root)
    with pytest.raises(ValueError, match="'version'"):
        DatasetWriter(root, **kwargs())


def test_corrupt_chunk_member_raises(tmp_path):
    root = tmp_path / "ds"
    write(root, 8)
    with np.load(root / "chunk-000001.npz") as npz:
        arrays = {name: npz[name] for name in npz.files}
    arrays["label"] = arrays["label"].astype(np.int64)
    np.savez(root / "chunk-000001.npz", **arrays)
    ds = Dataset(root)
    ds[0]
    with pytest.raises(ValueError, match="'label' must be int16"):
        ds[5]


# --------------------------------------------------------------------------- records


def test_record_converts_dtypes():
    record = CloudRecord(
        points=[[0, 1, 2], [3, 4, 5]],
        damage_mask=np.array([1, 0]),
        label=np.int64(2),
        damaged=np.bool_(True),
        sensor_pose=np.eye(4, dtype=np.float64),
        source=np.int8(1),
        tier=3,
    )
    assert record.points.dtype == np.float32 and record.points.shape == (2, 3)
    assert record.damage_mask.dtype == np.bool_ and record.damage_mask.tolist() == [True, False]
    assert record.sensor_pose.dtype == np.float32
    assert type(record.label) is int and type(record.damaged) is bool and type(record.tier) is int
    assert "cylinder" in repr(record)
    with pytest.raises(AttributeError):
        record.label = 1


def good() -> dict:
    return {
        "points": np.zeros((3, 3)),
        "damage_mask": np.zeros(3, bool),
        "label": 0,
        "damaged": False,
        "sensor_pose": np.eye(4),
    }


def skewed_pose():
    pose = np.eye(4)
    pose[0, 0] = 2.0
    return pose


def bad_bottom_row():
    pose = np.eye(4)
    pose[3, 0] = 1.0
    return pose


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"points": np.zeros((3, 2))}, "points"),
        ({"points": np.zeros(3)}, "points"),
        ({"points": np.full((3, 3), np.nan)}, "points"),
        ({"points": np.array([["a", "b", "c"]] * 3)}, "points"),
        ({"damage_mask": np.zeros(2, bool)}, "damage_mask"),
        ({"damage_mask": np.full(3, 0.5)}, "damage_mask"),
        ({"damage_mask": np.array([0, 2, 0])}, "damage_mask"),
        ({"label": 4}, "label"),
        ({"label": -1}, "label"),
        ({"label": 1.0}, "label"),
        ({"label": True}, "label"),
        ({"damaged": "yes"}, "damaged"),
        ({"damage_mask": np.array([True, False, False])}, "damaged"),
        ({"sensor_pose": np.eye(3)}, "sensor_pose"),
        ({"sensor_pose": bad_bottom_row()}, "sensor_pose"),
        ({"sensor_pose": skewed_pose()}, "sensor_pose"),
        ({"sensor_pose": np.diag([1.0, 1.0, -1.0, 1.0])}, "sensor_pose"),
        ({"source": -1}, "source"),
        ({"source": 128}, "source"),
        ({"tier": 4}, "tier"),
    ],
)
def test_record_validation_names_the_field(change, field):
    with pytest.raises(ValueError, match=rf"CloudRecord\.{field}"):
        CloudRecord(**{**good(), **change})


# --------------------------------------------------------------------------- views


def test_subset_views(tmp_path):
    ds = write(tmp_path / "ds", 11)
    view = ds.subset([5, 0, -1, 5])
    assert isinstance(view, DatasetView) and len(view) == 4
    np.testing.assert_array_equal(view.indices, [5, 0, 10, 5])
    for got, i in zip(view, [5, 0, 10, 5], strict=True):
        assert_same_record(got, ds[i])
    assert_same_record(view[-1], ds[5])
    np.testing.assert_array_equal(view.labels, ds.labels[[5, 0, 10, 5]])
    np.testing.assert_array_equal(view.sizes, ds.sizes[[5, 0, 10, 5]])
    np.testing.assert_array_equal(view.damaged, ds.damaged[[5, 0, 10, 5]])
    np.testing.assert_array_equal(view.tiers, ds.tiers[[5, 0, 10, 5]])
    np.testing.assert_array_equal(view.sources, ds.sources[[5, 0, 10, 5]])
    nested = view.subset([2, 0])
    np.testing.assert_array_equal(nested.indices, [10, 5])
    assert nested.meta is ds.meta and nested.source_names == SOURCES and nested.complete
    np.testing.assert_array_equal(ds[2:9:3].indices, [2, 5, 8])
    np.testing.assert_array_equal(view[1:].indices, [0, 10, 5])
    np.testing.assert_array_equal(ds.subset(ds.labels == 1).labels, ds.labels[ds.labels == 1])
    assert len(ds.subset([])) == 0 and len(ds.subset(range(3, 7))) == 4

    rng = np.random.default_rng(0)
    order = rng.permutation(len(ds))
    train, val = ds.subset(order[:8]), ds.subset(order[8:])
    assert sorted(train.indices.tolist() + val.indices.tolist()) == list(range(11))
    with pytest.raises(IndexError):
        ds.subset([11])
    with pytest.raises(IndexError):
        view[4]
    with pytest.raises(ValueError, match="indices"):
        ds.subset([0.5])
    with pytest.raises(ValueError, match="indices"):
        ds.subset(np.ones(3, bool))


def test_dataset_pickles_without_its_cache(tmp_path):
    ds = write(tmp_path / "ds", 11)
    ds[0]
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._cache == {} and len(clone) == 11
    assert_same_record(clone[9], ds[9])


# --------------------------------------------------------------------------- PLY


def partly_damaged_record() -> CloudRecord:
    """The first odd-index (posed) record with some points on damage and some not."""
    for i in range(1, 200, 2):
        record = make_record(SEED, i)
        if 0 < record.damage_mask.sum() < record.n_points:
            return record
    raise AssertionError("no partly damaged record")


def read_ply(path: Path) -> tuple[str, np.ndarray, np.ndarray]:
    """(format line, points, RGBA colours) of a PLY point cloud, read by trimesh."""
    header = path.read_bytes().split(b"\n", 2)[1].decode("ascii")
    cloud = trimesh.load(path, file_type="ply", process=False)
    return header, np.asarray(cloud.vertices), np.asarray(cloud.colors)


@pytest.mark.parametrize("binary", [True, False])
def test_export_ply(tmp_path, binary):
    record = partly_damaged_record()
    path = export_ply(record, tmp_path / "out" / "cloud.ply", binary=binary)
    assert path == tmp_path / "out" / "cloud.ply" and not list(path.parent.glob(".*"))
    header, points, colors = read_ply(path)
    assert header == ("format binary_little_endian 1.0" if binary else "format ascii 1.0")
    np.testing.assert_allclose(points, record.points, rtol=0, atol=0 if binary else 1e-8)
    mask = record.damage_mask
    np.testing.assert_array_equal(colors[mask], [(*DAMAGE_RGB, 255)] * mask.sum())
    np.testing.assert_array_equal(colors[~mask], [(*SURFACE_RGB, 255)] * (~mask).sum())


def test_export_ply_world_frame_and_empty(tmp_path):
    record = partly_damaged_record()
    assert not np.allclose(record.sensor_pose, np.eye(4))
    _, points, _ = read_ply(export_ply(record, tmp_path / "world.ply", world=True))
    pose = record.sensor_pose.astype(np.float64)
    np.testing.assert_allclose(points, record.points @ pose[:3, :3].T + pose[:3, 3], atol=1e-5)
    empty = make_record(SEED, 0)
    assert empty.n_points == 0
    with pytest.raises(ValueError, match="CloudRecord.points is empty"):
        export_ply(empty, tmp_path / "empty.ply")
    assert not (tmp_path / "empty.ply").exists()
