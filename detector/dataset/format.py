"""The ``inspect-clouds`` on-disk format, version 1: constants, the meta, the chunk files.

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

import json
import re
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from detector.constants import LABEL_MAP as SHAPE_LABELS
from detector.constants import SHAPES, TIER_CODES

FORMAT = "inspect-clouds"
VERSION = 1
LABELS = SHAPES
TIERS = TIER_CODES
LABEL_MAP = dict(SHAPE_LABELS)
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
DTYPES: dict[str, np.dtype] = {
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
SMALL_MEMBERS = ("offsets", "label", "damaged", "source", "tier")
"""The per-record members a reader loads without the points."""
MAX_SOURCES = int(np.iinfo(np.int8).max) + 1
"""Capture styles a dataset may name (``source`` is int8)."""
_CHUNK_RE = re.compile(r"chunk-(\d+)\.npz")
_TMP_RE = re.compile(r"\.(chunk-\d+\.npz|meta\.json)\.tmp")


def chunk_name(k: int) -> str:
    """File name of chunk ``k``: ``chunk-NNNNNN.npz``."""
    return f"chunk-{k:06d}.npz"


def chunk_number(name: str) -> int | None:
    """The ``k`` of a chunk file name (any number of digits), None for other names."""
    match = _CHUNK_RE.fullmatch(name)
    return None if match is None else int(match.group(1))


def is_temporary(name: str) -> bool:
    """Whether ``name`` is a writer's temporary file (``.chunk-NNNNNN.npz.tmp``, ...)."""
    return _TMP_RE.fullmatch(name) is not None


def read_meta(root: Path) -> dict[str, Any]:
    """``root/meta.json`` as a dict (not yet validated, see :func:`validate_meta`)."""
    path = root / META_NAME
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"{path} must hold a JSON object, got {type(meta).__name__}")
    return meta


def validate_meta(meta: dict[str, Any], root: Path) -> dict[str, Any]:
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
        or not 1 <= len(sources) <= MAX_SOURCES
        or not all(isinstance(s, str) for s in sources)
    ):
        raise ValueError(
            f"{where}: field 'sources' must be a list of 1..{MAX_SOURCES} names, got {sources!r}"
        )
    for name in ("seed", "generator"):
        if name not in meta:
            raise ValueError(f"{where}: field {name!r} is missing")
    if meta.get("complete", False) and not isinstance(meta.get("n_records"), int):
        raise ValueError(f"{where}: a complete dataset needs an integer field 'n_records'")
    return meta


def list_chunks(root: Path) -> int:
    """Number of chunk files; raises on a gap in the numbering or an odd chunk name."""
    numbers: list[int] = []
    for path in root.iterdir():
        k = chunk_number(path.name)
        if k is None:
            continue
        if path.name != chunk_name(k):
            raise ValueError(
                f"{root}: unexpected chunk file name {path.name!r} (expected {chunk_name(k)!r})"
            )
        numbers.append(k)
    numbers.sort()
    if numbers and numbers[-1] != len(numbers) - 1:
        missing = sorted(set(range(numbers[-1] + 1)) - set(numbers))
        names = ", ".join(chunk_name(k) for k in missing[:5])
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise ValueError(
            f"{root}: gap in the chunk numbering, missing {names}{more} (found {len(numbers)} "
            f"chunks up to {chunk_name(numbers[-1])}); records must be contiguous"
        )
    return len(numbers)


def read_members(path: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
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
    if array.dtype != DTYPES[name] or array.shape != shape:
        raise ValueError(
            f"chunk {path}: member {name!r} must be {DTYPES[name]} of shape {shape}, "
            f"got {array.dtype} of shape {array.shape}"
        )


def check_small(arrays: dict[str, np.ndarray], path: Path, n: int, n_sources: int) -> None:
    """Check the :data:`SMALL_MEMBERS` of chunk ``path`` of ``n`` records; errors name it."""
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


def check_chunk(
    arrays: dict[str, np.ndarray], path: Path, k: int, n: int, chunk_size: int, n_sources: int
) -> None:
    """Check every member of chunk ``k`` (``path``, ``n`` records); errors name the chunk."""
    check_small(arrays, path, n, n_sources)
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


def chunk_len(path: Path) -> int:
    """Records in chunk ``path`` (reads its ``label`` member only)."""
    return int(read_members(path, ("label",))["label"].shape[0])


def read_chunk(
    path: Path, k: int, n: int, chunk_size: int, n_sources: int
) -> dict[str, np.ndarray]:
    """Every member of chunk ``k`` (``path``, ``n`` records), checked; read-only arrays.

    Raises ``ValueError`` naming the chunk when it cannot be read or is inconsistent, so no
    caller ever gets part of a cloud as if it were whole.
    """
    arrays = read_members(path, CHUNK_MEMBERS)
    check_chunk(arrays, path, k, n, chunk_size, n_sources)
    return arrays


def count_chunks(root: Path, chunk_size: int) -> tuple[int, int]:
    """(chunk files, records in the last one) of the dataset in ``root``.

    Raises ``ValueError`` on a gap in the numbering or a last chunk holding other than
    1 .. ``chunk_size`` records.
    """
    n_chunks = list_chunks(root)
    if not n_chunks:
        return 0, 0
    last = root / chunk_name(n_chunks - 1)
    n_last = chunk_len(last)
    if not 1 <= n_last <= chunk_size:
        raise ValueError(f"chunk {last}: holds {n_last} records, expected 1..{chunk_size}")
    return n_chunks, n_last
