"""Writing a dataset: :class:`DatasetWriter` (atomic chunks, deterministic resume).

Every file is written through :func:`detector.atomic.atomic_write`, so a chunk or a meta that
exists is complete; see :mod:`detector.dataset.format` for the layout and the resume contract.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from detector.atomic import atomic_write
from detector.dataset.format import (
    CONFIG_FIELDS,
    FORMAT,
    LABEL_MAP,
    MAX_SOURCES,
    META_NAME,
    TIERS,
    VERSION,
    chunk_name,
    chunk_number,
    count_chunks,
    is_temporary,
    read_chunk,
    read_meta,
    validate_meta,
)
from detector.dataset.reader import Dataset
from detector.dataset.record import CloudRecord, chunk_records
from detector.validation import check_int


def write_meta(root: Path, meta: dict[str, Any]) -> None:
    """Write ``root/meta.json`` atomically."""
    text = json.dumps(meta, indent=2, allow_nan=False) + "\n"
    atomic_write(root / META_NAME, lambda file: file.write(text.encode("utf-8")))


def _short(value: Any, limit: int = 120) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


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
        check_int("DatasetWriter", "chunk_size", chunk_size, 1)
        check_int("DatasetWriter", "seed", seed, 0)
        self.chunk_size, self.seed = int(chunk_size), int(seed)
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
            others = [p.name for p in self.root.iterdir() if not is_temporary(p.name)]
            if others:
                raise ValueError(
                    f"DatasetWriter.root {self.root} is a non-empty folder without {META_NAME} "
                    f"(holds {_short(sorted(others)[:5])}); refusing to write into it"
                )
            self._create(config, description)
            return
        existing = read_meta(self.root)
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
                "write to another folder (--out), or delete this one (overwrite=True from Python) "
                "to replace it"
            )
        self._resume(validate_meta(existing, self.root))

    # -- opening

    def _create(self, config: dict[str, Any], description: str) -> None:
        self._remove_tmp()
        self.meta: dict[str, Any] = {
            **config,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "description": description,
            "complete": False,
        }
        write_meta(self.root, self.meta)
        self.n_done = 0

    def _clear(self) -> None:
        """Remove the chunks (last first, so what is left stays a valid prefix) and tmp files."""
        chunks = sorted(
            (k, p) for p in self.root.iterdir() if (k := chunk_number(p.name)) is not None
        )
        for _, path in reversed(chunks):
            path.unlink()
        self._remove_tmp()

    def _remove_tmp(self) -> None:
        for path in self.root.iterdir():
            if is_temporary(path.name):
                path.unlink(missing_ok=True)

    def _resume(self, meta: dict[str, Any]) -> None:
        self._remove_tmp()
        self.meta = meta
        n_chunks, n_last = count_chunks(self.root, self.chunk_size)
        n_done = max(n_chunks - 1, 0) * self.chunk_size + n_last
        self._next_chunk = n_chunks
        if 0 < n_last < self.chunk_size:  # a short last chunk: carry on filling it
            last = self.root / chunk_name(n_chunks - 1)
            arrays = read_chunk(last, n_chunks - 1, n_last, self.chunk_size, len(self.source_names))
            self._buffer = chunk_records(arrays)
            self._next_chunk = n_chunks - 1
        if meta.get("complete", False) and meta.get("n_records") != n_done:
            raise ValueError(
                f"{self.root}: meta field 'n_records' is {meta.get('n_records')} but the "
                f"chunks hold {n_done} records; delete the folder (overwrite=True from Python) "
                "to start again"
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
            write_meta(self.root, self.meta)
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
        arrays: dict[str, Any] = {  # Any: np.savez's **kwds would also match allow_pickle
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
        path = self.root / chunk_name(self._next_chunk)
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
            write_meta(self.root, self.meta)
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


def _check_sources(sources: Any) -> tuple[str, ...]:
    if isinstance(sources, str) or not isinstance(sources, Sequence):
        raise ValueError(f"DatasetWriter.sources must be a sequence of names, got {sources!r}")
    names = tuple(sources)
    if not 1 <= len(names) <= MAX_SOURCES:
        raise ValueError(
            f"DatasetWriter.sources must hold 1..{MAX_SOURCES} names, got {len(names)}"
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
