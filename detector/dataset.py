"""The detector's on-disk point-cloud dataset format, ``inspect-clouds`` version 1.

A dataset is a directory holding ``meta.json`` and complete, numbered chunks; nothing else is
read (other files are ignored, so a dataset folder can also hold a README or a log).

``meta.json``
    Written first, atomically (temporary file + :func:`os.replace`)::

        {"format": "inspect-clouds", "version": 1,
         "label_map": {"cone": 0, "cube": 1, "cylinder": 2, "pyramid": 3},
         "chunk_size": 256, "seed": 0,
         "generator": {"name": "...", ...},   # the generator's full config, as JSON
         "sources": ["full", "hpr", ...],     # capture styles, index = ``source`` code
         "tiers": ["none", "easy", "medium", "hard"],   # index = ``tier`` code
         "created": "2025-01-01T00:00:00+00:00", "description": "...",
         "complete": false}

    :meth:`DatasetWriter.close` rewrites it (atomically) with ``"complete": true`` and
    ``"n_records": n``; appending to a complete dataset sets ``"complete": false`` again first.
    The *config* fields (:data:`CONFIG_FIELDS`) decide whether a writer may resume a folder.

``chunk-000000.npz``, ``chunk-000001.npz``, ...
    Chunk ``k`` holds records ``k * chunk_size`` .. ``(k + 1) * chunk_size - 1``: every chunk
    but the last holds exactly ``chunk_size`` records, the last holds 1 .. ``chunk_size``. The
    clouds are ragged, stored concatenated (``n`` records, ``M`` points in all):

    ===============  ==============  =======  ==============================================
    member           shape           dtype    meaning
    ===============  ==============  =======  ==============================================
    ``points``       (M, 3)          float32  all clouds concatenated, metres, cloud frame
    ``offsets``      (n + 1,)        int64    cloud ``j`` is ``points[offsets[j]:offsets[j+1]]``
    ``damage_mask``  (M,)            bool     per point: lies on damage (ground truth)
    ``label``        (n,)            int16    component class, index into :data:`LABELS`
    ``damaged``      (n,)            bool     cloud-level flag: the component is damaged
    ``sensor_pose``  (n, 4, 4)       float32  sensor-to-world transform of the cloud's frame
                                              (identity where not applicable)
    ``source``       (n,)            int8     capture style, index into ``meta["sources"]``
    ``tier``         (n,)            int8     damage size tier, index into :data:`TIERS`
    ``index``        (n,)            int64    global record index (``k * chunk_size + j``)
    ===============  ==============  =======  ==============================================

    Chunks are written uncompressed (:func:`numpy.savez`): a stored zip member is read with
    a plain copy, no inflate, so one member (``label``, ``offsets``, ...) is read without
    touching ``points``, and a whole chunk loads at disk speed; noisy float32 coordinates
    barely compress anyway.

Atomicity and interruption
    A chunk is written to ``.chunk-NNNNNN.npz.tmp`` in the same folder, flushed, fsynced and
    renamed with :func:`os.replace` only when complete, so a chunk file that exists is
    complete. There is no index file: the dataset *is* the meta plus the complete chunks in
    order. A gap in the numbering is an error on open. Readers ignore leftover ``.tmp`` files;
    a writer deletes them. An exception inside ``with DatasetWriter(...)`` drops the records
    buffered since the last full chunk and leaves everything already written readable.

Deterministic resume
    Opening a :class:`DatasetWriter` on an existing dataset with the same config resumes it:
    :attr:`DatasetWriter.n_done` records are already on disk and a generator restarts at that
    index (:func:`resume_range`). The contract: a generator makes record ``i`` only from its
    own random generator ``np.random.default_rng([seed, i])`` (:func:`record_rng`), never
    from a stream shared across records, so a resumed run writes exactly the records an
    uninterrupted one would. A short last chunk (of a complete dataset, or of a crash inside
    :meth:`~DatasetWriter.close`) is read back into the writer's buffer, so a complete
    dataset can be extended to a larger total and stays contiguous.

One writer per folder at a time; a :class:`Dataset` is a snapshot of the chunks present when
it was opened.
"""

from __future__ import annotations

import itertools
import json
import operator
import os
import re
import zipfile
import zlib
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, overload

import numpy as np

__all__ = [
    "CHUNK_MEMBERS",
    "CONFIG_FIELDS",
    "DAMAGE_RGB",
    "FORMAT",
    "LABELS",
    "LABEL_MAP",
    "META_NAME",
    "SURFACE_RGB",
    "TIERS",
    "VERSION",
    "CloudRecord",
    "Dataset",
    "DatasetView",
    "DatasetWriter",
    "export_ply",
    "record_rng",
    "resume_range",
    "write_dataset",
]

FORMAT = "inspect-clouds"
VERSION = 1
LABELS = ("cone", "cube", "cylinder", "pyramid")
TIERS = ("none", "easy", "medium", "hard")
LABEL_MAP = {name: code for code, name in enumerate(LABELS)}
META_NAME = "meta.json"
CHUNK_MEMBERS = (
    "points",
    "offsets",
    "damage_mask",
    "label",
    "damaged",
    "sensor_pose",
    "source",
    "tier",
    "index",
)
"""Arrays of a chunk file, in write order."""
CONFIG_FIELDS = (
    "format",
    "version",
    "label_map",
    "tiers",
    "generator",
    "seed",
    "sources",
    "chunk_size",
)
"""Meta fields that must match for a writer to resume an existing dataset."""
DAMAGE_RGB = (255, 0, 0)
"""PLY colour of points on damage."""
SURFACE_RGB = (160, 160, 160)
"""PLY colour of the other points."""

_DTYPES = {
    "points": np.dtype(np.float32),
    "offsets": np.dtype(np.int64),
    "damage_mask": np.dtype(np.bool_),
    "label": np.dtype(np.int16),
    "damaged": np.dtype(np.bool_),
    "sensor_pose": np.dtype(np.float32),
    "source": np.dtype(np.int8),
    "tier": np.dtype(np.int8),
    "index": np.dtype(np.int64),
}
_SMALL_MEMBERS = ("offsets", "label", "damaged", "source", "tier")
_MAX_SOURCES = int(np.iinfo(np.int8).max) + 1
_POSE_ATOL = 1e-3
_CHUNK_RE = re.compile(r"chunk-(\d+)\.npz")
_TMP_RE = re.compile(r"\.(chunk-\d+\.npz|meta\.json)\.tmp")
_PLY_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)


# --------------------------------------------------------------------------- records


@dataclass(frozen=True, eq=False)
class CloudRecord:
    """One point cloud with its ground truth, validated on construction.

    Parameters
    ----------
    points : np.ndarray
        ``(N, 3)`` coordinates in metres, in the cloud's frame; converted to float32, finite.
        ``N`` may be 0.
    damage_mask : np.ndarray
        ``(N,)`` per point: lies on damage; bool (or integer 0/1, converted).
    label : int
        Component class, index into :data:`LABELS`.
    damaged : bool
        Cloud-level flag; must be True when ``damage_mask`` marks any point (a damaged
        component whose damage the scan missed may have an all-False mask).
    sensor_pose : np.ndarray
        ``(4, 4)`` sensor-to-world rigid transform of the cloud's frame, converted to float32
        (identity where not applicable).
    source : int
        Capture style, index into the dataset's ``meta["sources"]`` (0 .. 127).
    tier : int
        Damage size tier, index into :data:`TIERS` (0 = ``"none"``).

    Records read from a :class:`Dataset` hold read-only views of the loaded chunk.
    """

    points: np.ndarray
    damage_mask: np.ndarray
    label: int
    damaged: bool
    sensor_pose: np.ndarray
    source: int = 0
    tier: int = 0

    def __post_init__(self) -> None:
        points = _real_array(self.points, "points")
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"CloudRecord.points must have shape (N, 3), got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("CloudRecord.points must be finite (no NaN or inf)")
        mask = _bool_array(self.damage_mask, "damage_mask")
        if mask.shape != (points.shape[0],):
            raise ValueError(
                f"CloudRecord.damage_mask must have shape ({points.shape[0]},) to match points, "
                f"got {mask.shape}"
            )
        label = _code(self.label, "label", len(LABELS), f"an index into {LABELS}")
        damaged = _flag(self.damaged, "damaged")
        if not damaged and mask.any():
            raise ValueError(
                "CloudRecord.damaged must be True when damage_mask marks any point, got False"
            )
        pose = _check_pose(_real_array(self.sensor_pose, "sensor_pose"))
        source = _code(self.source, "source", _MAX_SOURCES, 'an index into meta["sources"]')
        tier = _code(self.tier, "tier", len(TIERS), f"an index into {TIERS}")
        for name, value in (
            ("points", points),
            ("damage_mask", mask),
            ("label", label),
            ("damaged", damaged),
            ("sensor_pose", pose),
            ("source", source),
            ("tier", tier),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def _unchecked(cls, **fields: Any) -> CloudRecord:
        """Build a record from already validated chunk data, skipping ``__post_init__``."""
        record = object.__new__(cls)
        for name, value in fields.items():
            object.__setattr__(record, name, value)
        return record

    @property
    def n_points(self) -> int:
        """Number of points ``N``."""
        return int(self.points.shape[0])

    def __repr__(self) -> str:
        return (
            f"CloudRecord(n_points={self.n_points}, label={LABELS[self.label]!r}, "
            f"damaged={self.damaged}, damage_points={int(self.damage_mask.sum())}, "
            f"source={self.source}, tier={TIERS[self.tier]!r})"
        )


def _real_array(value: Any, name: str) -> np.ndarray:
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"CloudRecord.{name} must be a numeric array: {exc}") from exc
    if array.dtype.kind not in "fiu":
        raise ValueError(
            f"CloudRecord.{name} must be a real numeric array, got dtype {array.dtype}"
        )
    return array.astype(np.float32, copy=False)


def _bool_array(value: Any, name: str) -> np.ndarray:
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"CloudRecord.{name} must be a bool array: {exc}") from exc
    if array.dtype.kind == "b":
        return array
    if array.dtype.kind in "iu" and np.isin(array, (0, 1)).all():
        return array.astype(np.bool_)
    raise ValueError(
        f"CloudRecord.{name} must be a bool array (or integers 0/1), got dtype {array.dtype}"
    )


def _code(value: Any, name: str, n: int, meaning: str) -> int:
    if isinstance(value, bool | np.bool_):
        raise ValueError(f"CloudRecord.{name} must be an integer ({meaning}), got {value!r}")
    try:
        code = operator.index(value)
    except TypeError:
        raise ValueError(
            f"CloudRecord.{name} must be an integer ({meaning}), got {value!r}"
        ) from None
    if not 0 <= code < n:
        raise ValueError(f"CloudRecord.{name} must be in 0..{n - 1} ({meaning}), got {code}")
    return code


def _flag(value: Any, name: str) -> bool:
    if isinstance(value, bool | np.bool_):
        return bool(value)
    try:
        number = operator.index(value)
    except TypeError:
        number = None
    if number in (0, 1):
        return bool(number)
    raise ValueError(f"CloudRecord.{name} must be a bool, got {value!r}")


def _check_pose(pose: np.ndarray) -> np.ndarray:
    if pose.shape != (4, 4):
        raise ValueError(f"CloudRecord.sensor_pose must have shape (4, 4), got {pose.shape}")
    if not np.isfinite(pose).all():
        raise ValueError("CloudRecord.sensor_pose must be finite")
    if not np.allclose(pose[3], (0.0, 0.0, 0.0, 1.0), atol=_POSE_ATOL):
        raise ValueError(f"CloudRecord.sensor_pose bottom row must be (0, 0, 0, 1), got {pose[3]}")
    rotation = pose[:3, :3].astype(np.float64)
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=_POSE_ATOL) or (
        np.linalg.det(rotation) < 0
    ):
        raise ValueError(
            "CloudRecord.sensor_pose must be a rigid transform (rotation + translation)"
        )
    return pose


# --------------------------------------------------------------------------- file helpers


def _chunk_name(k: int) -> str:
    return f"chunk-{k:06d}.npz"


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # e.g. Windows cannot open directories
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[IO[bytes]], None]) -> None:
    """Write ``path`` through a temporary file in the same folder, then :func:`os.replace`."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _write_meta(root: Path, meta: dict[str, Any]) -> None:
    text = json.dumps(meta, indent=2, allow_nan=False) + "\n"
    atomic_write(root / META_NAME, lambda file: file.write(text.encode("utf-8")))


def _read_meta(root: Path) -> dict[str, Any]:
    path = root / META_NAME
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"{path} must hold a JSON object, got {type(meta).__name__}")
    return meta


def _validate_meta(meta: dict[str, Any], root: Path) -> dict[str, Any]:
    """Check the fields a reader relies on; errors name the field and the allowed values."""
    where = root / META_NAME
    if meta.get("format") != FORMAT:
        raise ValueError(
            f"{root} is not an {FORMAT} dataset: {META_NAME} field 'format' is "
            f"{meta.get('format')!r}, expected {FORMAT!r}"
        )
    version = meta.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"{where}: field 'version' must be a positive integer, got {version!r}")
    if version > VERSION:
        raise ValueError(
            f"{root} was written by a newer {FORMAT} format (field 'version' = {version}); "
            f"this reader supports version {VERSION} only: upgrade the package"
        )
    if meta.get("label_map") != LABEL_MAP:
        raise ValueError(
            f"{where}: field 'label_map' must be {LABEL_MAP} for version {VERSION}, "
            f"got {meta.get('label_map')!r}"
        )
    if meta.get("tiers") != list(TIERS):
        raise ValueError(
            f"{where}: field 'tiers' must be {list(TIERS)} for version {VERSION}, "
            f"got {meta.get('tiers')!r}"
        )
    chunk_size = meta.get("chunk_size")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(
            f"{where}: field 'chunk_size' must be a positive integer, got {chunk_size!r}"
        )
    sources = meta.get("sources")
    if (
        not isinstance(sources, list)
        or not 1 <= len(sources) <= _MAX_SOURCES
        or not all(isinstance(s, str) for s in sources)
    ):
        raise ValueError(
            f"{where}: field 'sources' must be a list of 1..{_MAX_SOURCES} names, got {sources!r}"
        )
    for name in ("seed", "generator"):
        if name not in meta:
            raise ValueError(f"{where}: field {name!r} is missing")
    if meta.get("complete", False) and not isinstance(meta.get("n_records"), int):
        raise ValueError(f"{where}: a complete dataset needs an integer field 'n_records'")
    return meta


def _list_chunks(root: Path) -> int:
    """Number of chunk files; raises on a gap in the numbering or an odd chunk name."""
    numbers: list[int] = []
    for path in root.iterdir():
        match = _CHUNK_RE.fullmatch(path.name)
        if match is None:
            continue
        k = int(match.group(1))
        if path.name != _chunk_name(k):
            raise ValueError(
                f"{root}: unexpected chunk file name {path.name!r} (expected {_chunk_name(k)!r})"
            )
        numbers.append(k)
    numbers.sort()
    if numbers and numbers[-1] != len(numbers) - 1:
        missing = sorted(set(range(numbers[-1] + 1)) - set(numbers))
        names = ", ".join(_chunk_name(k) for k in missing[:5])
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise ValueError(
            f"{root}: gap in the chunk numbering, missing {names}{more} (found {len(numbers)} "
            f"chunks up to {_chunk_name(numbers[-1])}); records must be contiguous"
        )
    return len(numbers)


def _read_members(path: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Read some members of a chunk (each member is read only when asked for); read-only."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            members = set(npz.files)
            arrays = {name: npz[name] for name in names if name in members}
    except (OSError, EOFError, ValueError, TypeError, zipfile.BadZipFile, zlib.error) as exc:
        # np.load calls random bytes "pickled (object) data" and a .npy file has no members
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else "no data"
        if "pickled" in text or isinstance(exc, TypeError):
            text = "not a .npz archive"
        raise ValueError(f"cannot read chunk {path}: truncated or corrupt ({text})") from exc
    missing = [name for name in names if name not in arrays]
    if missing:
        raise ValueError(f"chunk {path}: missing member(s) {missing}")
    for array in arrays.values():
        array.flags.writeable = False
    return arrays


def _check_member(
    arrays: dict[str, np.ndarray], name: str, shape: tuple[int, ...], path: Path
) -> None:
    array = arrays[name]
    if array.dtype != _DTYPES[name] or array.shape != shape:
        raise ValueError(
            f"chunk {path}: member {name!r} must be {_DTYPES[name]} of shape {shape}, "
            f"got {array.dtype} of shape {array.shape}"
        )


def _check_small(arrays: dict[str, np.ndarray], path: Path, n: int, n_sources: int) -> None:
    for name in ("label", "damaged", "source", "tier"):
        _check_member(arrays, name, (n,), path)
    _check_member(arrays, "offsets", (n + 1,), path)
    offsets = arrays["offsets"]
    if offsets[0] != 0 or (np.diff(offsets) < 0).any():
        raise ValueError(f"chunk {path}: member 'offsets' must start at 0 and never decrease")
    for name, limit in (("label", len(LABELS)), ("source", n_sources), ("tier", len(TIERS))):
        values = arrays[name]
        if values.size and (values.min() < 0 or values.max() >= limit):
            raise ValueError(f"chunk {path}: member {name!r} must be in 0..{limit - 1}")


def _check_chunk(
    arrays: dict[str, np.ndarray], path: Path, k: int, n: int, chunk_size: int, n_sources: int
) -> None:
    _check_small(arrays, path, n, n_sources)
    m = int(arrays["offsets"][-1])
    _check_member(arrays, "points", (m, 3), path)
    _check_member(arrays, "damage_mask", (m,), path)
    _check_member(arrays, "sensor_pose", (n, 4, 4), path)
    _check_member(arrays, "index", (n,), path)
    if not np.array_equal(arrays["index"], np.arange(k * chunk_size, k * chunk_size + n)):
        raise ValueError(
            f"chunk {path}: member 'index' must be {k * chunk_size}..{k * chunk_size + n - 1} "
            f"(chunk {k} of chunk_size {chunk_size})"
        )
    if not np.isfinite(arrays["points"]).all():
        raise ValueError(f"chunk {path}: member 'points' holds NaN or inf")


def _chunk_len(path: Path) -> int:
    return int(_read_members(path, ("label",))["label"].shape[0])


def _chunk_records(arrays: dict[str, np.ndarray]) -> list[CloudRecord]:
    return [_record_at(arrays, j) for j in range(arrays["label"].shape[0])]


def _record_at(arrays: dict[str, np.ndarray], j: int) -> CloudRecord:
    a, b = int(arrays["offsets"][j]), int(arrays["offsets"][j + 1])
    return CloudRecord._unchecked(
        points=arrays["points"][a:b],
        damage_mask=arrays["damage_mask"][a:b],
        label=int(arrays["label"][j]),
        damaged=bool(arrays["damaged"][j]),
        sensor_pose=arrays["sensor_pose"][j],
        source=int(arrays["source"][j]),
        tier=int(arrays["tier"][j]),
    )


def _short(value: Any, limit: int = 120) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --------------------------------------------------------------------------- writer


class DatasetWriter:
    """Write (or resume) a dataset chunk by chunk; a context manager.

    Parameters
    ----------
    root : str or Path
        Dataset folder. Created if missing; an empty folder is used as is.
    generator : dict
        The generator's full config (JSON-serialisable, with a ``"name"`` string).
    seed : int
        Non-negative base seed; record ``i`` uses ``np.random.default_rng([seed, i])``.
    sources : sequence of str
        Capture style names (1 .. 128, unique); a record's ``source`` indexes them.
    chunk_size : int
        Records per chunk file.
    description : str
        Free text stored in the meta (kept from the first run when resuming).
    overwrite : bool
        Clear an existing dataset in ``root`` (its meta and chunks; other files stay) and
        start afresh. Without it, an existing dataset with the same config is resumed and
        one with a different config raises ``ValueError`` naming the differing fields.

    Attributes
    ----------
    n_done : int
        Records already on disk when opened: a generator restarts at this index.
    meta : dict
        The dataset's meta as on disk.

    Notes
    -----
    Records are buffered and written ``chunk_size`` at a time (:meth:`flush` writes the
    buffer earlier, e.g. after each unit of work). :meth:`close` (or leaving the
    ``with`` block normally) writes the last, possibly short chunk and marks the dataset
    complete. Leaving the block by an exception writes nothing more: the dataset keeps its
    complete chunks and a later writer resumes after them. Folders holding something that is
    not an ``inspect-clouds`` dataset are never written into, not even with ``overwrite``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        generator: dict[str, Any],
        seed: int,
        sources: Sequence[str],
        chunk_size: int = 256,
        description: str = "",
        overwrite: bool = False,
    ) -> None:
        self.root = Path(root)
        self.chunk_size = _check_positive_int(chunk_size, "chunk_size")
        self.seed = _check_seed(seed)
        self.source_names = _check_sources(sources)
        if not isinstance(description, str):
            raise ValueError(f"DatasetWriter.description must be a str, got {description!r}")
        config: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "label_map": dict(LABEL_MAP),
            "tiers": list(TIERS),
            "generator": _check_generator(generator),
            "seed": self.seed,
            "sources": list(self.source_names),
            "chunk_size": self.chunk_size,
        }
        self._buffer: list[CloudRecord] = []
        self._dirty = False  # the buffer holds records not on disk
        self._closed = False
        self._next_chunk = 0

        if self.root.exists() and not self.root.is_dir():
            raise ValueError(f"DatasetWriter.root {self.root} exists and is not a directory")
        self.root.mkdir(parents=True, exist_ok=True)
        if not (self.root / META_NAME).exists():
            others = [p.name for p in self.root.iterdir() if not _TMP_RE.fullmatch(p.name)]
            if others:
                raise ValueError(
                    f"DatasetWriter.root {self.root} is a non-empty folder without {META_NAME} "
                    f"(holds {_short(sorted(others)[:5])}); refusing to write into it"
                )
            self._create(config, description)
            return
        existing = _read_meta(self.root)
        if existing.get("format") != FORMAT:
            raise ValueError(
                f"DatasetWriter.root {self.root} holds a {META_NAME} whose field 'format' is "
                f"{existing.get('format')!r}, not {FORMAT!r}; refusing to write into it"
            )
        if overwrite:
            self._clear()
            self._create(config, description)
            return
        differing = [name for name in CONFIG_FIELDS if existing.get(name) != config[name]]
        if differing:
            details = "; ".join(
                f"{name!r}: on disk {_short(existing.get(name))}, requested {_short(config[name])}"
                for name in differing
            )
            raise ValueError(
                f"cannot resume {self.root}: meta field(s) {differing} differ ({details}); "
                "pass overwrite=True to replace the dataset, or use another root"
            )
        self._resume(_validate_meta(existing, self.root))

    # -- opening

    def _create(self, config: dict[str, Any], description: str) -> None:
        self._remove_tmp()
        self.meta: dict[str, Any] = {
            **config,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "description": description,
            "complete": False,
        }
        _write_meta(self.root, self.meta)
        self.n_done = 0

    def _clear(self) -> None:
        """Remove the chunks (last first, so what is left stays a valid prefix) and tmp files."""
        chunks = sorted(
            (int(m.group(1)), p)
            for p in self.root.iterdir()
            if (m := _CHUNK_RE.fullmatch(p.name)) is not None
        )
        for _, path in reversed(chunks):
            path.unlink()
        self._remove_tmp()

    def _remove_tmp(self) -> None:
        for path in self.root.iterdir():
            if _TMP_RE.fullmatch(path.name):
                path.unlink(missing_ok=True)

    def _resume(self, meta: dict[str, Any]) -> None:
        self._remove_tmp()
        self.meta = meta
        n_chunks = _list_chunks(self.root)
        n_done = 0
        if n_chunks:
            last = self.root / _chunk_name(n_chunks - 1)
            n_last = _chunk_len(last)
            if not 1 <= n_last <= self.chunk_size:
                raise ValueError(
                    f"chunk {last}: holds {n_last} records, expected 1..{self.chunk_size}"
                )
            n_done = (n_chunks - 1) * self.chunk_size + n_last
            self._next_chunk = n_chunks
            if n_last < self.chunk_size:  # a short last chunk: carry on filling it
                arrays = _read_members(last, CHUNK_MEMBERS)
                _check_chunk(
                    arrays, last, n_chunks - 1, n_last, self.chunk_size, len(self.source_names)
                )
                self._buffer = _chunk_records(arrays)
                self._next_chunk = n_chunks - 1
        if meta.get("complete", False) and meta.get("n_records") != n_done:
            raise ValueError(
                f"{self.root}: meta field 'n_records' is {meta.get('n_records')} but the "
                f"chunks hold {n_done} records; pass overwrite=True to start again"
            )
        self.n_done = n_done

    # -- writing

    @property
    def n_records(self) -> int:
        """Records in the dataset so far (on disk plus buffered): the next record's index."""
        return self._next_chunk * self.chunk_size + len(self._buffer)

    @property
    def closed(self) -> bool:
        """True after :meth:`close` or after leaving the ``with`` block."""
        return self._closed

    def append(self, record: CloudRecord) -> None:
        """Buffer one record; writes a chunk once ``chunk_size`` records are buffered."""
        if self._closed:
            raise RuntimeError(f"DatasetWriter for {self.root} is closed")
        if not isinstance(record, CloudRecord):
            raise TypeError(f"append() takes a CloudRecord, got {type(record).__name__}")
        if record.source >= len(self.source_names):
            raise ValueError(
                f"CloudRecord.source must be in 0..{len(self.source_names) - 1} "
                f"(an index into sources {list(self.source_names)}), got {record.source}"
            )
        if self.meta.get("complete", False):  # extending a finished dataset
            self.meta = {k: v for k, v in self.meta.items() if k != "n_records"}
            self.meta["complete"] = False
            _write_meta(self.root, self.meta)
        self._buffer.append(record)
        self._dirty = True
        if len(self._buffer) == self.chunk_size:
            self._write_chunk()
            self._next_chunk += 1
            self._buffer = []
            self._dirty = False

    def flush(self) -> None:
        """Write the buffered records now, as the current (possibly short) chunk.

        An interrupt after a flush loses none of them: a later writer resumes from the short
        chunk. The chunk is rewritten as it fills, so the finished dataset's bytes do not
        depend on when (or whether) flush was called.
        """
        if self._closed:
            raise RuntimeError(f"DatasetWriter for {self.root} is closed")
        if self._buffer and self._dirty:
            self._write_chunk()
            self._dirty = False

    def _write_chunk(self) -> None:
        records = self._buffer
        n = len(records)
        start = self._next_chunk * self.chunk_size
        sizes = np.fromiter((r.points.shape[0] for r in records), dtype=np.int64, count=n)
        offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(sizes, out=offsets[1:])
        arrays = {
            "points": np.concatenate([r.points for r in records]).astype(np.float32, copy=False),
            "offsets": offsets,
            "damage_mask": np.concatenate([r.damage_mask for r in records]).astype(np.bool_),
            "label": np.array([r.label for r in records], dtype=np.int16),
            "damaged": np.array([r.damaged for r in records], dtype=np.bool_),
            "sensor_pose": np.stack([r.sensor_pose for r in records]).astype(np.float32),
            "source": np.array([r.source for r in records], dtype=np.int8),
            "tier": np.array([r.tier for r in records], dtype=np.int8),
            "index": np.arange(start, start + n, dtype=np.int64),
        }
        path = self.root / _chunk_name(self._next_chunk)
        atomic_write(path, lambda file: np.savez(file, **arrays))

    def close(self) -> None:
        """Write the last (possibly short) chunk and mark the dataset complete; idempotent."""
        if self._closed:
            return
        if self._buffer and self._dirty:
            self._write_chunk()
        self._dirty = False
        n = self.n_records
        if not (self.meta.get("complete", False) and self.meta.get("n_records") == n):
            self.meta = {**self.meta, "complete": True, "n_records": n}
            _write_meta(self.root, self.meta)
        self._closed = True

    def _abort(self) -> None:
        """Drop the buffered records; what is on disk stays as it is."""
        self._buffer = []
        self._dirty = False
        self._closed = True

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self._abort()

    def __repr__(self) -> str:
        return (
            f"DatasetWriter({str(self.root)!r}, n_done={self.n_done}, "
            f"n_records={self.n_records}, closed={self._closed})"
        )


def _check_positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"DatasetWriter.{name} must be a positive integer, got {value!r}")
    return int(value)


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"DatasetWriter.seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _check_sources(sources: Any) -> tuple[str, ...]:
    if isinstance(sources, str) or not isinstance(sources, Sequence):
        raise ValueError(f"DatasetWriter.sources must be a sequence of names, got {sources!r}")
    names = tuple(sources)
    if not 1 <= len(names) <= _MAX_SOURCES:
        raise ValueError(
            f"DatasetWriter.sources must hold 1..{_MAX_SOURCES} names, got {len(names)}"
        )
    if not all(isinstance(s, str) and s for s in names) or len(set(names)) != len(names):
        raise ValueError(
            f"DatasetWriter.sources must be unique non-empty strings, got {_short(list(names))}"
        )
    return names


def _check_generator(generator: Any) -> dict[str, Any]:
    if not isinstance(generator, dict):
        raise ValueError(f"DatasetWriter.generator must be a dict, got {type(generator).__name__}")
    try:
        normalised = json.loads(json.dumps(generator, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"DatasetWriter.generator must be JSON-serialisable: {exc}") from exc
    name = normalised.get("name")
    if not isinstance(name, str) or not name:
        raise ValueError(
            f"DatasetWriter.generator must have a non-empty 'name' string, got {name!r}"
        )
    return normalised


def resume_range(writer: DatasetWriter, total: int) -> range:
    """Indices a generator still has to make: ``range(writer.n_done, total)``.

    Record ``i`` must come from its own generator :func:`record_rng` ``(seed, i)`` alone, so a
    resumed run writes the same records as an uninterrupted one.

    Raises
    ------
    ValueError
        If ``total`` is negative or smaller than the records already on disk.
    """
    if isinstance(total, bool) or not isinstance(total, int | np.integer) or total < 0:
        raise ValueError(f"total must be a non-negative integer, got {total!r}")
    if total < writer.n_done:
        raise ValueError(
            f"total ({total}) is smaller than the {writer.n_done} records already in {writer.root}"
        )
    return range(writer.n_done, int(total))


def record_rng(seed: int, index: int) -> np.random.Generator:
    """The random generator of record ``index``: ``np.random.default_rng([seed, index])``."""
    return np.random.default_rng([seed, index])


def write_dataset(
    root: str | os.PathLike[str], records: Iterable[CloudRecord], **writer_kwargs: Any
) -> Dataset:
    """Write ``records`` with a :class:`DatasetWriter` and open the result.

    When the writer resumes an existing dataset, the first ``n_done`` items of ``records``
    (already on disk) are skipped. ``writer_kwargs`` go to :class:`DatasetWriter`.
    """
    with DatasetWriter(root, **writer_kwargs) as writer:
        for record in itertools.islice(iter(records), writer.n_done, None):
            writer.append(record)
    return Dataset(root)


# --------------------------------------------------------------------------- reading


class _Records:
    """Record API shared by :class:`Dataset` and :class:`DatasetView`."""

    def __len__(self) -> int:
        raise NotImplementedError

    def _record(self, i: int) -> CloudRecord:
        raise NotImplementedError

    @overload
    def __getitem__(self, i: int) -> CloudRecord: ...

    @overload
    def __getitem__(self, i: slice) -> DatasetView: ...

    def __getitem__(self, i: int | slice) -> CloudRecord | DatasetView:
        if isinstance(i, slice):
            return self.subset(range(len(self))[i])
        if isinstance(i, bool | np.bool_):
            raise TypeError("record index must be an integer, not a bool")
        try:
            position = operator.index(i)
        except TypeError:
            raise TypeError(
                f"record index must be an integer or a slice (use subset() for index arrays), "
                f"got {type(i).__name__}"
            ) from None
        n = len(self)
        if position < 0:
            position += n
        if not 0 <= position < n:
            raise IndexError(f"record index {i} out of range for {n} records")
        return self._record(position)

    def __iter__(self) -> Iterator[CloudRecord]:
        for i in range(len(self)):
            yield self._record(i)

    def _positions(self, indices: Any) -> np.ndarray:
        """Local positions (non-negative int64) from an index sequence or a bool mask."""
        n = len(self)
        array = np.asarray(indices)
        if array.ndim != 1:
            raise ValueError(f"indices must be 1-D, got shape {array.shape}")
        if array.dtype.kind == "b":
            if array.shape != (n,):
                raise ValueError(f"a bool indices mask must have shape ({n},), got {array.shape}")
            return np.flatnonzero(array).astype(np.int64)
        if array.size == 0:
            return np.zeros(0, dtype=np.int64)
        if array.dtype.kind not in "iu":
            raise ValueError(f"indices must be integers or a bool mask, got dtype {array.dtype}")
        positions = array.astype(np.int64)
        positions = np.where(positions < 0, positions + n, positions)
        if positions.min() < 0 or positions.max() >= n:
            raise IndexError(f"indices out of range for {n} records")
        return positions

    def subset(self, indices: Sequence[int] | np.ndarray | range) -> DatasetView:
        """A lightweight view of some records, in the given order (repeats allowed).

        Parameters
        ----------
        indices : sequence of int, int array, range or bool mask
            Positions in this collection (negative ones count from the end).
        """
        raise NotImplementedError


class Dataset(_Records):
    """Read a dataset lazily.

    Opening reads ``meta.json``, validates the format and version, lists the chunks, checks
    their numbering is contiguous and reads the record count of the last chunk; no point data
    is loaded. ``ds[i]`` loads the chunk holding record ``i`` (the last ``cache_chunks``
    chunks stay in memory, least recently used dropped first), so iterate in order or use a
    larger cache for random access.

    Parameters
    ----------
    root : str or Path
        Dataset folder.
    cache_chunks : int
        Chunks kept in memory.

    Attributes
    ----------
    meta : dict
        The dataset's meta.
    complete : bool
        The writer finished (``meta["complete"]``).
    chunk_size : int
    source_names : tuple of str
        ``meta["sources"]``: the names of the ``source`` codes.

    Raises
    ------
    FileNotFoundError
        If ``root`` is not a directory.
    ValueError
        If it is not an ``inspect-clouds`` dataset, is a newer version, or has a gap.
    """

    def __init__(self, root: str | os.PathLike[str], *, cache_chunks: int = 4) -> None:
        self.root = Path(root)
        if isinstance(cache_chunks, bool) or not isinstance(cache_chunks, int) or cache_chunks < 1:
            raise ValueError(
                f"Dataset.cache_chunks must be a positive integer, got {cache_chunks!r}"
            )
        if not self.root.is_dir():
            raise FileNotFoundError(f"dataset root {self.root} is not a directory")
        if not (self.root / META_NAME).is_file():
            raise ValueError(f"{self.root} is not an {FORMAT} dataset: it has no {META_NAME}")
        self.meta = _validate_meta(_read_meta(self.root), self.root)
        self.complete = bool(self.meta.get("complete", False))
        self.chunk_size: int = self.meta["chunk_size"]
        self.source_names: tuple[str, ...] = tuple(self.meta["sources"])
        self.n_chunks = _list_chunks(self.root)
        self._n_last = 0
        if self.n_chunks:
            last = self._chunk_path(self.n_chunks - 1)
            self._n_last = _chunk_len(last)
            if not 1 <= self._n_last <= self.chunk_size:
                raise ValueError(
                    f"chunk {last}: holds {self._n_last} records, expected 1..{self.chunk_size}"
                )
        self._len = max(self.n_chunks - 1, 0) * self.chunk_size + self._n_last
        if self.complete and self.meta["n_records"] != self._len:
            hint = (
                "a chunk file is missing?"
                if self._len < self.meta["n_records"]
                else f"an extra chunk file, up to {_chunk_name(self.n_chunks - 1)}?"
            )
            raise ValueError(
                f"{self.root}: meta field 'n_records' is {self.meta['n_records']} but the chunks "
                f"hold {self._len} records ({hint})"
            )
        self._cache_chunks = cache_chunks
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._small: dict[str, np.ndarray] | None = None

    def _chunk_path(self, k: int) -> Path:
        return self.root / _chunk_name(k)

    def _chunk_n(self, k: int) -> int:
        return self._n_last if k == self.n_chunks - 1 else self.chunk_size

    def _chunk(self, k: int) -> dict[str, np.ndarray]:
        arrays = self._cache.get(k)
        if arrays is not None:
            self._cache.move_to_end(k)
            return arrays
        path = self._chunk_path(k)
        arrays = _read_members(path, CHUNK_MEMBERS)
        _check_chunk(arrays, path, k, self._chunk_n(k), self.chunk_size, len(self.source_names))
        self._cache[k] = arrays
        while len(self._cache) > self._cache_chunks:
            self._cache.popitem(last=False)
        return arrays

    def __len__(self) -> int:
        return self._len

    def _record(self, i: int) -> CloudRecord:
        return _record_at(self._chunk(i // self.chunk_size), i % self.chunk_size)

    def subset(self, indices: Sequence[int] | np.ndarray | range) -> DatasetView:
        return DatasetView(self, self._positions(indices))

    def _small_arrays(self) -> dict[str, np.ndarray]:
        """Per-record small arrays, read from each chunk's small members only."""
        if self._small is None:
            parts: dict[str, list[np.ndarray]] = {
                name: [] for name in ("labels", "damaged", "sources", "tiers", "sizes")
            }
            for k in range(self.n_chunks):
                arrays = self._cache.get(k)
                if arrays is None:
                    path = self._chunk_path(k)
                    arrays = _read_members(path, _SMALL_MEMBERS)
                    _check_small(arrays, path, self._chunk_n(k), len(self.source_names))
                parts["labels"].append(arrays["label"])
                parts["damaged"].append(arrays["damaged"])
                parts["sources"].append(arrays["source"])
                parts["tiers"].append(arrays["tier"])
                parts["sizes"].append(np.diff(arrays["offsets"]))
            dtypes = {
                "labels": np.int16,
                "damaged": np.bool_,
                "sources": np.int8,
                "tiers": np.int8,
                "sizes": np.int64,
            }
            small = {
                name: np.concatenate(chunks) if chunks else np.zeros(0, dtype=dtypes[name])
                for name, chunks in parts.items()
            }
            for array in small.values():
                array.flags.writeable = False
            self._small = small
        return self._small

    @property
    def labels(self) -> np.ndarray:
        """``(n,)`` int16 component class of every record (read-only)."""
        return self._small_arrays()["labels"]

    @property
    def damaged(self) -> np.ndarray:
        """``(n,)`` bool cloud-level damage flag of every record (read-only)."""
        return self._small_arrays()["damaged"]

    @property
    def sources(self) -> np.ndarray:
        """``(n,)`` int8 source code of every record, index into :attr:`source_names`."""
        return self._small_arrays()["sources"]

    @property
    def tiers(self) -> np.ndarray:
        """``(n,)`` int8 damage tier code of every record, index into :data:`TIERS`."""
        return self._small_arrays()["tiers"]

    @property
    def sizes(self) -> np.ndarray:
        """``(n,)`` int64 number of points of every record (read-only)."""
        return self._small_arrays()["sizes"]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_cache"] = OrderedDict()  # workers reload what they need
        return state

    def __repr__(self) -> str:
        return (
            f"Dataset({str(self.root)!r}, n={self._len}, chunks={self.n_chunks}, "
            f"complete={self.complete})"
        )


class DatasetView(_Records):
    """Some records of a :class:`Dataset`, by index (a train/val split); same record API.

    Attributes
    ----------
    dataset : Dataset
        The dataset viewed.
    indices : np.ndarray
        ``(n,)`` int64 record indices into ``dataset`` (read-only).
    """

    def __init__(self, dataset: Dataset, indices: np.ndarray) -> None:
        self.dataset = dataset
        self.indices = np.array(indices, dtype=np.int64)
        self.indices.flags.writeable = False

    @property
    def meta(self) -> dict[str, Any]:
        """The dataset's meta."""
        return self.dataset.meta

    @property
    def complete(self) -> bool:
        """Whether the viewed dataset is complete."""
        return self.dataset.complete

    @property
    def source_names(self) -> tuple[str, ...]:
        """Names of the ``source`` codes."""
        return self.dataset.source_names

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def _record(self, i: int) -> CloudRecord:
        return self.dataset._record(int(self.indices[i]))

    def subset(self, indices: Sequence[int] | np.ndarray | range) -> DatasetView:
        return DatasetView(self.dataset, self.indices[self._positions(indices)])

    @property
    def labels(self) -> np.ndarray:
        """``(n,)`` int16 component class of every record in the view."""
        return self.dataset.labels[self.indices]

    @property
    def damaged(self) -> np.ndarray:
        """``(n,)`` bool cloud-level damage flag of every record in the view."""
        return self.dataset.damaged[self.indices]

    @property
    def sources(self) -> np.ndarray:
        """``(n,)`` int8 source code of every record in the view."""
        return self.dataset.sources[self.indices]

    @property
    def tiers(self) -> np.ndarray:
        """``(n,)`` int8 damage tier code of every record in the view."""
        return self.dataset.tiers[self.indices]

    @property
    def sizes(self) -> np.ndarray:
        """``(n,)`` int64 number of points of every record in the view."""
        return self.dataset.sizes[self.indices]

    def __repr__(self) -> str:
        return f"DatasetView({self.dataset!r}, n={len(self)})"


# --------------------------------------------------------------------------- PLY export


def export_ply(
    record: CloudRecord,
    path: str | os.PathLike[str],
    *,
    binary: bool = True,
    world: bool = False,
) -> Path:
    """Write a record as a PLY point cloud (by hand, atomically) for viewing.

    Vertices carry ``x y z`` (float) and ``red green blue`` (uchar): damage points
    :data:`DAMAGE_RGB`, the others :data:`SURFACE_RGB`.

    Parameters
    ----------
    record : CloudRecord
        The cloud.
    path : str or Path
        Output file (parent folders are created).
    binary : bool
        ``binary_little_endian`` if True, else ASCII (9 significant digits: exact float32).
    world : bool
        Write world coordinates (``sensor_pose`` applied) instead of the cloud's frame.

    Returns
    -------
    Path
        The file written.
    """
    if not isinstance(record, CloudRecord):
        raise TypeError(f"export_ply() takes a CloudRecord, got {type(record).__name__}")
    path = Path(path)
    points = record.points
    if world:
        pose = record.sensor_pose.astype(np.float64)
        points = (points @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
    colors = np.where(record.damage_mask[:, None], DAMAGE_RGB, SURFACE_RGB).astype(np.uint8)
    n = points.shape[0]
    header = "\n".join(
        [
            "ply",
            f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
            f"comment {FORMAT} label={LABELS[record.label]} damaged={record.damaged} "
            f"tier={TIERS[record.tier]} frame={'world' if world else 'cloud'}",
            f"element vertex {n}",
            "property float x",
            "property float y",
            "property float z",
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            "end_header",
        ]
    )

    def write(file: IO[bytes]) -> None:
        file.write((header + "\n").encode("ascii"))
        if binary:
            vertices = np.empty(n, dtype=_PLY_DTYPE)
            for axis, name in enumerate("xyz"):
                vertices[name] = points[:, axis]
            for channel, name in enumerate(("red", "green", "blue")):
                vertices[name] = colors[:, channel]
            file.write(vertices.tobytes())
        else:
            lines = (
                f"{x:.9g} {y:.9g} {z:.9g} {r} {g} {b}\n"
                for (x, y, z), (r, g, b) in zip(points.tolist(), colors.tolist(), strict=True)
            )
            file.write("".join(lines).encode("ascii"))

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, write)
    return path
