"""One-file detector checkpoints: weights, architecture, label map, normalisation, thresholds.

The file is ``torch.save`` of a plain dict, loadable with ``torch.load(weights_only=True)``::

    {"format": "inspect-detector", "format_version": 3,
     "config": {PointNetConfig fields}, "state_dict": {name: tensor},
     "weights_sha256": {name: hex digest of the tensor's dtype, shape and bytes},
     "label_map": {class name: index}, "normalization": {...},
     "thresholds": {name: float}, "metadata": {..., "torch_version": str}}

Only plain containers (dict, list, tuple), str, int, float, bool, None and tensors are stored;
numpy scalars and arrays are converted to Python numbers and lists on saving. Files are written
atomically (a temporary file in the same folder, then ``os.replace``).

On loading every tensor must match its stored hash and be finite, or a :class:`CheckpointError`
names the file and the tensor. Version 1 and 2 files still load; version 1 files (no hashes)
have their tensors checked for finiteness and the zip's CRCs for overwritten bytes.
"""

from __future__ import annotations

import hashlib
import math
import os
import pickle
import re
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from detector.model import LABEL_MAP, PointNet, PointNetConfig
from detector.platt import LogitScaling
from detector.raster import RasterDetector, RasterNet
from detector.raster_features import RESIDUAL_UNIT, SCALES, Raster
from detector.scoring import Detector, DetectorNet, ModelConfig

FORMAT = "inspect-detector"
"""Marker stored under ``"format"``."""

FORMAT_VERSION = 3
"""Newest ``format_version`` this code writes and reads (2 added ``weights_sha256``; 3 lets a
detector's config hold ``shape_head``, the metric classification head, whose weights are the
state dict's ``shape_head.*`` entries)."""

RASTER_KIND = "raster"
"""``"kind"`` of a raster scorer's file (:func:`save_raster_detector`)."""

DEFAULT_THRESHOLD = "default"
"""Name under which a single float ``threshold`` is stored."""

_KEYS = ("config", "state_dict", "label_map", "normalization", "thresholds", "metadata")


class CheckpointError(ValueError):
    """A checkpoint file is corrupt, or valid but incompatible with this code."""


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint; ``model`` is in eval mode."""

    model: PointNet
    config: PointNetConfig
    label_map: dict[str, int]
    """``{class name: label index}``."""
    normalization: dict[str, Any]
    """How input clouds must be prepared, as saved (e.g. ``{"method": "unit_sphere"}``)."""
    thresholds: dict[str, float]
    """Calibrated anomaly thresholds by name (a single saved float is under ``"default"``)."""
    metadata: dict[str, Any]
    """Training record (data, seed, epochs, metrics, ``torch_version``...)."""
    path: Path
    format_version: int

    @property
    def threshold(self) -> float | None:
        """The ``"default"`` threshold, or None if there is none."""
        return self.thresholds.get(DEFAULT_THRESHOLD)


def _to_plain(value: Any, where: str) -> Any:
    """Copy ``value`` as weights-only-loadable plain data, or raise ValueError naming the key."""
    if isinstance(value, np.generic):  # before float: np.float64 subclasses float
        return value.item()
    if value is None:
        return None
    for plain in (bool, int, float, str):  # also strips subclasses (TorchVersion, IntEnum)
        if isinstance(value, plain):
            return plain(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str | int):
                raise ValueError(f"{where}: keys must be str or int, got {type(k).__name__}")
            out[k] = _to_plain(v, f"{where}[{k!r}]")
        return out
    if isinstance(value, list | tuple):
        items = [_to_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if isinstance(value, list) else tuple(items)
    raise ValueError(
        f"{where}: {type(value).__name__} cannot be stored in a checkpoint; use plain "
        "dicts, lists, str, int, float, bool, None or tensors"
    )


def _check_label_map(label_map: Mapping[str, int], n_classes: int) -> dict[str, int]:
    plain = {str(k): int(v) for k, v in label_map.items()}
    if sorted(plain.values()) != list(range(n_classes)) or len(plain) != len(label_map):
        raise ValueError(
            f"label_map must map {n_classes} names onto 0..{n_classes - 1} one to one, "
            f"got {dict(label_map)!r}"
        )
    return plain


def _thresholds(threshold: float | Mapping[str, float] | None) -> dict[str, float]:
    if threshold is None:
        return {}
    items = (
        threshold.items() if isinstance(threshold, Mapping) else [(DEFAULT_THRESHOLD, threshold)]
    )
    out = {}
    for name, value in items:
        if not isinstance(name, str) or isinstance(value, bool):
            raise ValueError(f"threshold: need str names and float values, got {name!r}: {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"threshold {name!r} must be finite, got {value!r}")
        out[name] = value
    return out


def save_checkpoint(
    path: str | os.PathLike[str],
    model: PointNet,
    config: PointNetConfig | None = None,
    *,
    label_map: Mapping[str, int] = LABEL_MAP,
    normalization: Mapping[str, Any],
    threshold: float | Mapping[str, float] | None = None,
    metadata: Mapping[str, Any],
) -> Path:
    """Write ``model`` and everything needed to use it to one file, atomically.

    Parameters
    ----------
    path : path-like
        Destination; its folder is created if missing, an existing file is replaced.
    model : PointNet
        The trained model (its state dict is saved; its mode is left alone).
    config : PointNetConfig, optional
        Must equal ``model.config`` (the default).
    label_map : Mapping[str, int]
        ``{class name: index}`` covering ``0 .. n_classes - 1``.
    normalization : Mapping
        How clouds were prepared for training, e.g. ``{"method": "unit_sphere",
        "n_points": 2048}``; plain data only.
    threshold : float or Mapping[str, float], optional
        Calibrated anomaly threshold(s) in the score's units; a float is stored as
        ``{"default": value}``.
    metadata : Mapping
        Training record: data description, seed, epochs, metrics...; plain data only.
        ``torch_version`` is added.

    Returns
    -------
    Path
        The written file.
    """
    if not isinstance(model, PointNet):
        raise ValueError(f"model must be a PointNet, got {type(model).__name__}")
    if config is not None and config != model.config:
        raise ValueError(f"config {config!r} differs from model.config {model.config!r}")
    payload = _payload(
        model,
        model.config.to_dict(),
        _check_label_map(label_map, model.config.n_classes),
        normalization,
        _thresholds(threshold),
        metadata,
    )
    return _write_atomic(Path(path), payload)


def _payload(
    module: torch.nn.Module,
    config: Mapping[str, Any],
    label_map: Mapping[str, int],
    normalization: Mapping[str, Any],
    thresholds: dict[str, float],
    metadata: Mapping[str, Any],
) -> dict:
    """The entries every checkpoint holds (see the module docstring)."""
    state_dict = {k: v.detach().cpu() for k, v in module.state_dict().items()}
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": _to_plain(dict(config), "config"),
        "state_dict": state_dict,
        "weights_sha256": weights_sha256(state_dict),
        "label_map": dict(label_map),
        "normalization": _to_plain(dict(normalization), "normalization"),
        "thresholds": thresholds,
        "metadata": _to_plain({**metadata, "torch_version": torch.__version__}, "metadata"),
    }


def _tensor_sha256(tensor: torch.Tensor) -> str:
    """Hex SHA-256 of a tensor's dtype, shape and bytes."""
    flat = tensor.detach().cpu().contiguous().reshape(-1)
    digest = hashlib.sha256(f"{flat.dtype} {tuple(tensor.shape)}".encode())
    digest.update(flat.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def weights_sha256(state_dict: Mapping[str, torch.Tensor]) -> dict[str, str]:
    """``{tensor name: hex SHA-256}`` of a state dict, as stored under ``"weights_sha256"``."""
    return {name: _tensor_sha256(t) for name, t in state_dict.items()}


def _tensors(value: Any, where: str):
    """``(name, tensor)`` for every tensor inside nested dicts, lists and tuples."""
    if isinstance(value, torch.Tensor):
        yield where, value
    elif isinstance(value, Mapping):
        for k, v in value.items():
            yield from _tensors(v, f"{where}[{k!r}]" if where else str(k))
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            yield from _tensors(v, f"{where}[{i}]")


def _check_tensors(path: Path, data: dict) -> None:
    """Raise :class:`CheckpointError` for a weight that fails its hash or any non-finite tensor."""
    state_dict = data["state_dict"]
    if not isinstance(state_dict, Mapping):
        raise _incompatible(path, "state_dict is not a dict")
    if data["format_version"] >= 2:
        stored = data.get("weights_sha256")
        if not isinstance(stored, Mapping) or set(stored) != set(state_dict):
            raise _corrupt(path, "its weights_sha256 does not list exactly the stored tensors")
        for name, tensor in state_dict.items():
            if not isinstance(tensor, torch.Tensor) or _tensor_sha256(tensor) != stored[name]:
                raise _corrupt(path, f"tensor {name!r} does not match its stored SHA-256")
    for name, tensor in _tensors({k: data.get(k) for k in ("state_dict", "optimizer")}, ""):
        if tensor.is_floating_point() or tensor.is_complex():
            bad = int((~torch.isfinite(tensor)).sum())
            if bad:
                raise _corrupt(
                    path, f"tensor {name} has {bad} non-finite values of {tensor.numel()}"
                )
    if data["format_version"] < 2:  # no hashes: at least the zip's CRCs catch overwritten bytes
        with zipfile.ZipFile(path) as archive:
            member = archive.testzip()
        if member is not None:
            raise _corrupt(path, f"zip member {member} fails its CRC check")


def _corrupt(path: Path, why: str) -> CheckpointError:
    return CheckpointError(f"checkpoint {path} is corrupt: {why}")


def _load_state(path: Path, module: torch.nn.Module, state_dict: Any) -> None:
    """Load ``state_dict`` into ``module`` strictly, or raise :class:`CheckpointError`."""
    try:
        module.load_state_dict(state_dict, strict=True)
    except (RuntimeError, TypeError, AttributeError) as e:
        detail = " ".join(str(e).split())
        raise _incompatible(path, f"state dict does not match the config: {detail}") from e


def _write_atomic(path: Path, payload: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _incompatible(path: Path, why: str) -> CheckpointError:
    return CheckpointError(f"checkpoint {path} is incompatible: {why}")


def load_checkpoint(
    path: str | os.PathLike[str], *, map_location: str | torch.device = "cpu"
) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint` and rebuild its model.

    Parameters
    ----------
    path : path-like
        The file.
    map_location : str or torch.device
        Device for the model's tensors.

    Returns
    -------
    Checkpoint
        Model in eval mode, config, label map, normalisation, thresholds, metadata.

    Raises
    ------
    FileNotFoundError
        No file at ``path``.
    CheckpointError
        The file is corrupt (truncated, not a torch file) or incompatible (wrong format
        marker, a newer ``format_version``, a config this code rejects, a state dict that does
        not match the config).
    """
    path = Path(path)
    data = _read_payload(path, map_location)
    if data.get("kind", "pointnet") != "pointnet":
        raise _incompatible(path, f"it holds a {data['kind']!r}; load it with detector.load()")
    if not isinstance(data["config"], dict):
        raise _incompatible(path, "config is not a dict")
    try:
        config = PointNetConfig(**data["config"])
    except (TypeError, ValueError) as e:
        raise _incompatible(path, f"config rejected: {e}") from e
    model = PointNet(config)
    _load_state(path, model, data["state_dict"])
    try:
        label_map = _check_label_map(data["label_map"], config.n_classes)
        thresholds = _thresholds(data["thresholds"])
        normalization, metadata = dict(data["normalization"]), dict(data["metadata"])
    except (AttributeError, TypeError, ValueError) as e:
        raise _incompatible(path, str(e)) from e
    model.to(map_location).eval()
    return Checkpoint(
        model=model,
        config=config,
        label_map=label_map,
        normalization=normalization,
        thresholds=thresholds,
        metadata=metadata,
        path=path,
        format_version=data["format_version"],
    )


def _read_payload(path: Path, map_location: str | torch.device, check_tensors: bool = True) -> dict:
    """The checked top level of a checkpoint file (format, version, entries), and its
    tensors' hashes and finiteness unless ``check_tensors`` is False."""
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file at {path}")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        text = " ".join(str(e).split())
        if isinstance(e, pickle.UnpicklingError) and zipfile.is_zipfile(path):
            # A whole torch file whose pickle names classes outside the weights-only allowlist.
            found = re.search(r"Unsupported global: GLOBAL (\S+)", text)
            what = found.group(1) if found else "objects beyond plain containers and tensors"
            raise _incompatible(
                path, f"it stores {what}, which weights-only loading refuses"
            ) from e
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(
            f"checkpoint {path} is corrupt or not a torch file ({type(e).__name__}: {first})"
        ) from e

    if not isinstance(data, dict):
        raise _incompatible(path, f"expected a dict, found {type(data).__name__}")
    marker = data.get("format")
    if marker != FORMAT:
        raise _incompatible(path, f"format marker is {marker!r}, expected {FORMAT!r}")
    version = data.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise _incompatible(path, f"format_version {version!r} is not a positive int")
    if version > FORMAT_VERSION:
        raise _incompatible(
            path,
            f"format_version {version} is newer than the supported {FORMAT_VERSION}; "
            "update the detector package",
        )
    missing = [k for k in _KEYS if k not in data]
    if missing:
        raise _incompatible(path, f"missing entries {missing}")
    if check_tensors:
        _check_tensors(path, data)
    return data


def save_detector(
    path: str | os.PathLike[str],
    detector: Detector,
    metadata: Mapping[str, Any],
    *,
    optimizer: torch.optim.Optimizer | None = None,
    training: Mapping[str, Any] | None = None,
) -> Path:
    """Write a whole :class:`~detector.scoring.Detector` (both networks, thresholds) atomically.

    ``optimizer`` and ``training`` (epoch, best loss...) make the file resumable by
    :func:`load_training_state`; a shipped model leaves them out.
    """
    net = detector.net
    normalization = {
        "classifier": "unit_sphere (centroid, farthest point at 1)",
        "patches": "metric, sensor frame",
    }
    payload = _payload(
        net,
        net.config.to_dict(),
        LABEL_MAP,
        normalization,
        _thresholds(detector.thresholds),
        metadata,
    )
    payload["kind"] = "detector"
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
        payload["training"] = _to_plain(dict(training or {}), "training")
    return _write_atomic(Path(path), payload)


def _detector_payload(path: Path, map_location: str | torch.device) -> tuple[dict, DetectorNet]:
    data = _read_payload(path, map_location)
    if data.get("kind") == RASTER_KIND:
        raise _incompatible(path, "it holds a raster scorer; load it with detector.load_raster()")
    if data.get("kind") != "detector":
        raise _incompatible(path, "it holds a bare PointNet; load it with load_checkpoint()")
    try:
        net = DetectorNet(ModelConfig.from_dict(data["config"]))
    except (KeyError, TypeError, ValueError) as e:
        raise _incompatible(path, f"config rejected: {e}") from e
    _load_state(path, net, data["state_dict"])
    return data, net


def load_detector(path: str | os.PathLike[str], *, map_location: str = "cpu") -> Detector:
    """Read a detector written by :func:`save_detector` (errors as :func:`load_checkpoint`)."""
    path = Path(path)
    data, net = _detector_payload(path, map_location)
    thresholds = _thresholds(data["thresholds"])
    if DEFAULT_THRESHOLD not in thresholds:
        raise _incompatible(path, "it has no calibrated 'default' threshold")
    metadata = {**dict(data["metadata"]), "path": str(path)}
    return Detector(net.to(map_location), thresholds[DEFAULT_THRESHOLD], thresholds, metadata)


def load_training_state(
    path: str | os.PathLike[str], net: DetectorNet, optimizer: torch.optim.Optimizer
) -> dict[str, Any]:
    """Restore ``net`` and ``optimizer`` from a resumable checkpoint; returns its training state."""
    path = Path(path)
    data, saved = _detector_payload(path, "cpu")
    if "optimizer" not in data:
        raise _incompatible(path, "it is not resumable (no optimizer state)")
    if saved.config != net.config:
        raise _incompatible(path, "its model config differs from the one asked for")
    net.load_state_dict(saved.state_dict())
    optimizer.load_state_dict(data["optimizer"])
    return dict(data["training"])


def save_raster_detector(
    path: str | os.PathLike[str],
    detector: RasterDetector,
    *,
    training: Mapping[str, Any] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
) -> Path:
    """Write a :class:`~detector.raster.RasterDetector` (network, raster, threshold, metadata)
    atomically; ``optimizer`` and ``training`` make it resumable (:func:`load_raster_training`)."""
    raster = detector.raster
    config = {
        "width": detector.net.width,
        "separable": detector.net.separable,
        "separable_first": detector.net.separable_first,
        "raster": {k: getattr(raster, k) for k in ("rows", "cols", "h_fov", "v_fov")},
        "scales": list(SCALES),
        "residual_unit": RESIDUAL_UNIT,
        "logit_scaling": {"scale": detector.scaling.scale, "bias": detector.scaling.bias},
    }
    normalization = {"features": "range residuals against local planes in the raster"}
    payload = _payload(
        detector.net,
        config,
        LABEL_MAP,
        normalization,
        _thresholds(detector.threshold),
        detector.metadata,
    )
    payload["kind"] = RASTER_KIND
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
        payload["training"] = _to_plain(dict(training or {}), "training")
    return _write_atomic(Path(path), payload)


def checkpoint_kind(path: str | os.PathLike[str]) -> str:
    """``"detector"``, ``"raster"`` or ``"pointnet"``: what a checkpoint file holds (errors as
    :func:`load_checkpoint` for a missing, unreadable or foreign file; its weights are checked
    when it is loaded, not here)."""
    return str(_read_payload(Path(path), "cpu", check_tensors=False).get("kind", "pointnet"))


def _raster_payload(path: Path) -> tuple[dict, RasterDetector]:
    data = _read_payload(path, "cpu")
    if data.get("kind") != RASTER_KIND:
        raise _incompatible(
            path, f"it holds a {data.get('kind', 'pointnet')!r}, not a raster scorer"
        )
    config = data["config"]
    if config.get("scales") != list(SCALES) or config.get("residual_unit") != RESIDUAL_UNIT:
        raise _incompatible(
            path,
            f"its features (scales {config.get('scales')}, unit {config.get('residual_unit')}) "
            f"are not this code's (scales {list(SCALES)}, unit {RESIDUAL_UNIT})",
        )
    try:
        net = RasterNet(
            int(config["width"]),
            bool(config.get("separable", False)),
            bool(config.get("separable_first", False)),
        )
        raster = Raster(**config["raster"])
        scaling = LogitScaling(**config.get("logit_scaling", {}))  # files before it: identity
    except (KeyError, TypeError, ValueError) as e:
        raise _incompatible(path, f"config rejected: {e}") from e
    _load_state(path, net, data["state_dict"])
    thresholds = _thresholds(data["thresholds"])
    if DEFAULT_THRESHOLD not in thresholds:
        raise _incompatible(path, "it has no calibrated 'default' threshold")
    metadata = {**dict(data["metadata"]), "path": str(path)}
    return data, RasterDetector(net, thresholds[DEFAULT_THRESHOLD], raster, metadata, scaling)


def load_raster_detector(path: str | os.PathLike[str]) -> RasterDetector:
    """Read a raster scorer written by :func:`save_raster_detector` (CPU; errors as
    :func:`load_checkpoint`)."""
    return _raster_payload(Path(path))[1]


def load_raster_training(path: str | os.PathLike[str]) -> tuple[RasterDetector, dict, dict]:
    """A resumable raster scorer file's detector, optimizer state dict and training state."""
    path = Path(path)
    data, detector = _raster_payload(path)
    if "optimizer" not in data:
        raise _incompatible(path, "it is not resumable (no optimizer state)")
    return detector, data["optimizer"], dict(data["training"])
