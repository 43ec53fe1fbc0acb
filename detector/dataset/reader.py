"""Reading a dataset: :class:`Dataset` (lazy, chunk by chunk) and :class:`DatasetView`.

Both share one record API (:class:`_Records`: indexing, slicing, ``subset``, the per-record
arrays). A chunk that cannot be read, or whose members disagree, raises ``ValueError`` naming
the chunk; a record is never built from part of a chunk.
"""

from __future__ import annotations

import operator
import os
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, overload

import numpy as np

from detector.dataset.format import (
    FORMAT,
    META_NAME,
    SMALL_MEMBERS,
    check_small,
    chunk_name,
    count_chunks,
    read_chunk,
    read_members,
    read_meta,
    validate_meta,
)
from detector.dataset.record import CloudRecord, record_at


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

    def _column(self, name: str) -> np.ndarray:
        """One per-record array (``labels``, ``damaged``, ``sources``, ``tiers``, ``sizes``)."""
        raise NotImplementedError

    @property
    def labels(self) -> np.ndarray:
        """``(n,)`` int16 component class of every record (index into ``LABELS``)."""
        return self._column("labels")

    @property
    def damaged(self) -> np.ndarray:
        """``(n,)`` bool cloud-level damage flag of every record."""
        return self._column("damaged")

    @property
    def sources(self) -> np.ndarray:
        """``(n,)`` int8 source code of every record, index into ``source_names``."""
        return self._column("sources")

    @property
    def tiers(self) -> np.ndarray:
        """``(n,)`` int8 damage tier code of every record (index into ``TIERS``)."""
        return self._column("tiers")

    @property
    def sizes(self) -> np.ndarray:
        """``(n,)`` int64 number of points of every record."""
        return self._column("sizes")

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
        self.meta = validate_meta(read_meta(self.root), self.root)
        self.complete = bool(self.meta.get("complete", False))
        self.chunk_size: int = self.meta["chunk_size"]
        self.source_names: tuple[str, ...] = tuple(self.meta["sources"])
        self.n_chunks, self._n_last = count_chunks(self.root, self.chunk_size)
        self._len = max(self.n_chunks - 1, 0) * self.chunk_size + self._n_last
        if self.complete and self.meta["n_records"] != self._len:
            hint = (
                "a chunk file is missing?"
                if self._len < self.meta["n_records"]
                else f"an extra chunk file, up to {chunk_name(self.n_chunks - 1)}?"
            )
            raise ValueError(
                f"{self.root}: meta field 'n_records' is {self.meta['n_records']} but the chunks "
                f"hold {self._len} records ({hint})"
            )
        self._cache_chunks = cache_chunks
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._small: dict[str, np.ndarray] | None = None

    def _chunk_path(self, k: int) -> Path:
        return self.root / chunk_name(k)

    def _chunk_n(self, k: int) -> int:
        return self._n_last if k == self.n_chunks - 1 else self.chunk_size

    def _chunk(self, k: int) -> dict[str, np.ndarray]:
        arrays = self._cache.get(k)
        if arrays is not None:
            self._cache.move_to_end(k)
            return arrays
        n_sources = len(self.source_names)
        arrays = read_chunk(self._chunk_path(k), k, self._chunk_n(k), self.chunk_size, n_sources)
        self._cache[k] = arrays
        while len(self._cache) > self._cache_chunks:
            self._cache.popitem(last=False)
        return arrays

    def __len__(self) -> int:
        return self._len

    def _record(self, i: int) -> CloudRecord:
        return record_at(self._chunk(i // self.chunk_size), i % self.chunk_size)

    def subset(self, indices: Sequence[int] | np.ndarray | range) -> DatasetView:
        return DatasetView(self, self._positions(indices))

    def _column(self, name: str) -> np.ndarray:
        """Per-record small arrays (read-only), read once from each chunk's small members."""
        if self._small is None:
            parts: dict[str, list[np.ndarray]] = {
                key: [] for key in ("labels", "damaged", "sources", "tiers", "sizes")
            }
            for k in range(self.n_chunks):
                arrays = self._cache.get(k)
                if arrays is None:
                    path = self._chunk_path(k)
                    arrays = read_members(path, SMALL_MEMBERS)
                    check_small(arrays, path, self._chunk_n(k), len(self.source_names))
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
                key: np.concatenate(chunks) if chunks else np.zeros(0, dtype=dtypes[key])
                for key, chunks in parts.items()
            }
            for array in small.values():
                array.flags.writeable = False
            self._small = small
        return self._small[name]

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

    def _column(self, name: str) -> np.ndarray:
        return self.dataset._column(name)[self.indices]

    def __repr__(self) -> str:
        return f"DatasetView({self.dataset!r}, n={len(self)})"
