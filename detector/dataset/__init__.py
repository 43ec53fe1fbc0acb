"""The detector's point-cloud datasets, ``inspect-clouds`` version 1.

One home per concept; this package re-exports the public names:

* :mod:`detector.dataset.format`: the on-disk layout (constants, the meta, the chunk files and
  their checks; the format's specification is that module's docstring);
* :mod:`detector.dataset.record`: :class:`CloudRecord`, one cloud with its ground truth;
* :mod:`detector.dataset.writer`: :class:`DatasetWriter` (atomic chunks, deterministic
  resume), :func:`write_dataset`, :func:`resume_range`, :func:`record_rng`;
* :mod:`detector.dataset.reader`: :class:`Dataset` (lazy) and :class:`DatasetView`;
* :mod:`detector.dataset.ply`: :func:`export_ply`, a record as a coloured PLY.
"""

from detector.dataset.format import (
    CHUNK_MEMBERS,
    CONFIG_FIELDS,
    FORMAT,
    LABEL_MAP,
    LABELS,
    META_NAME,
    TIERS,
    VERSION,
)
from detector.dataset.ply import DAMAGE_RGB, SURFACE_RGB, export_ply
from detector.dataset.reader import Dataset, DatasetView
from detector.dataset.record import CloudRecord
from detector.dataset.writer import DatasetWriter, record_rng, resume_range, write_dataset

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
