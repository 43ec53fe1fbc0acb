"""Training the raster scorer (:mod:`detector.raster`) on LiDAR captures.

Every segment of the captures (``inspect-clouds`` datasets of the project's LiDAR) becomes its
range image's features and per-return damage labels
(:func:`detector.raster_features.segment_features`). Training draws random ``crop x crop``
windows, half of them centred near a damaged return, and minimises the binary cross-entropy of
the return logits (damaged returns weighted ``pos_weight``; empty pixels ignored), AdamW with a
one-cycle schedule. The last ``val_fraction`` of each dataset's records (its last stations) is
held out: every ``eval_every`` steps the per-return average precision on it decides which
weights are kept (the last round's where it has no damaged return), and at the end
(:func:`calibrate_raster`) the return logits get a Platt scaling fitted on its returns and the
segment threshold is set to flag ``target_fpr`` of its normal segments.

The run folder gets ``last.pt`` (resumable: optimiser, schedule and RNG states) after every
round of ``eval_every`` steps, ``raster.pt`` (the best round's weights, calibrated) and
``log.csv``; rerunning the same command resumes from ``last.pt`` and gives the same weights as
a run never interrupted.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from detector.dataset import Dataset
from detector.device import DEFAULT_DEVICE, resolve_device
from detector.metrics import auroc, average_precision, threshold_at_fpr
from detector.platt import LogitScaling, fit_logit_scaling
from detector.raster import RasterDetector, RasterNet, segment_score
from detector.raster_features import N_FEATURES, Raster, segment_features
from detector.run_log import append_csv, rng_state, set_rng_state, truncate_log
from detector.validation import check_bool, check_finite_fields, check_int, check_real

_OWNER = "RasterTrainConfig"


@dataclass(frozen=True)
class RasterTrainConfig:
    """Raster scorer training settings (validated)."""

    steps: int = 9000
    batch: int = 32
    crop: int = 48
    width: int = 16
    separable: bool = False
    """Depthwise-separable dilated layers (:class:`~detector.raster.RasterNet`), the shipped
    model's architecture; False: full 3 x 3 convolutions, the first raster scorer's."""
    separable_first: bool = False
    """The first 3 x 3 layer depthwise-separable too (:class:`~detector.raster.RasterNet`)."""
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    pos_weight: float = 3.0
    seed: int = 0
    val_fraction: float = 0.2
    eval_every: int = 1000
    target_fpr: float = 0.05
    threads: int = 1
    device: str = DEFAULT_DEVICE
    """``auto``, ``cpu`` or ``cuda`` (:func:`detector.device.resolve_device`): where the network
    trains; the features, crops and random draws stay on the CPU, so a device changes only
    the arithmetic's rounding."""

    def __post_init__(self) -> None:
        resolve_device(self.device, f"{_OWNER}.device")
        check_finite_fields(self)
        for name, low in (("steps", 1), ("batch", 1), ("crop", 8), ("width", 1)):
            check_int(_OWNER, name, getattr(self, name), low)
        check_int(_OWNER, "eval_every", self.eval_every, 1)
        check_int(_OWNER, "seed", self.seed, 0)
        check_int(_OWNER, "threads", self.threads, 1)
        check_bool(_OWNER, "separable", self.separable)
        check_bool(_OWNER, "separable_first", self.separable_first)
        for name in ("learning_rate", "pos_weight"):
            check_real(_OWNER, name, getattr(self, name), positive=True)
        check_real(_OWNER, "weight_decay", self.weight_decay)
        for name in ("val_fraction", "target_fpr"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"{_OWNER}.{name} must be in (0, 1), got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SegmentImage:
    """One segment's features (C, H, W) float16 and labels (H, W) int8 (-1: no return)."""

    features: np.ndarray
    labels: np.ndarray
    damaged: bool
    tier: int

    def returns(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices (rows, cols) of its returns."""
        rows, cols = np.nonzero(self.labels >= 0)
        return rows, cols


def segment_images(dataset: Dataset, raster: Raster) -> list[SegmentImage]:
    """:class:`SegmentImage` of every record of ``dataset``, in order."""
    out = []
    for record in dataset:
        pixels = raster.pixels(record.points)
        features, at = segment_features(record.points, pixels, raster)
        labels = np.full(features.shape[1:], -1, np.int8)
        labels[at] = np.asarray(record.damage_mask, np.int8)
        out.append(SegmentImage(features.astype(np.float16), labels, record.damaged, record.tier))
    return out


def split(
    datasets: Sequence[Dataset], raster: Raster, val_fraction: float
) -> tuple[list[SegmentImage], list[SegmentImage]]:
    """Training and validation segments: the last ``val_fraction`` of each dataset validates."""
    train, val = [], []
    for dataset in datasets:
        images = segment_images(dataset, raster)
        n_val = max(1, int(round(len(images) * val_fraction)))
        train += images[:-n_val]
        val += images[-n_val:]
    return train, val


def crops(
    segments: Sequence[SegmentImage], rng: np.random.Generator, batch: int, crop: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of ``crop x crop`` windows (features, labels), each from a random segment,
    half of them centred near a damaged return where the segment has one."""
    x = np.zeros((batch, N_FEATURES, crop, crop), np.float32)
    y = np.full((batch, crop, crop), -1, np.int8)
    for b in range(batch):
        seg = segments[int(rng.integers(len(segments)))]
        h, w = seg.labels.shape
        centres = np.argwhere(seg.labels == 1) if rng.random() < 0.5 else np.zeros((0, 2))
        if not len(centres):
            centres = np.argwhere(seg.labels >= 0)
        centre = centres[int(rng.integers(len(centres)))] + rng.integers(
            -(crop // 4), crop // 4 + 1, 2
        )
        r0, c0 = int(centre[0]) - crop // 2, int(centre[1]) - crop // 2
        rs, cs, re, ce = max(r0, 0), max(c0, 0), min(r0 + crop, h), min(c0 + crop, w)
        x[b, :, rs - r0 : re - r0, cs - c0 : ce - c0] = seg.features[:, rs:re, cs:ce]
        y[b, rs - r0 : re - r0, cs - c0 : ce - c0] = seg.labels[rs:re, cs:ce]
    return torch.from_numpy(x), torch.from_numpy(y)


@torch.no_grad()
def score_segments(net: RasterNet, segments: Sequence[SegmentImage]) -> dict[str, np.ndarray]:
    """Return logits and labels (concatenated) and segment scores of ``segments``."""
    logits, labels, scores = [], [], []
    device = next(net.parameters()).device
    for seg in segments:
        features = torch.from_numpy(seg.features.astype(np.float32))[None].to(device)
        out = net(features)[0].cpu().numpy()
        at = seg.returns()
        logits.append(out[at])
        labels.append(seg.labels[at])
        scores.append(segment_score(out[at]))
    return {
        "logits": np.concatenate(logits),
        "labels": np.concatenate(labels).astype(bool),
        "scores": np.array(scores),
    }


def _ranking(scores: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """Average precision and AUROC of ``scores`` (NaN where ``labels`` lack a class)."""
    if labels.all() or not labels.any():
        return {"ap": math.nan, "auroc": math.nan}
    return {"ap": average_precision(scores, labels), "auroc": auroc(scores, labels)}


def validate(net: RasterNet, val: Sequence[SegmentImage]) -> dict[str, float]:
    """Per-return average precision and AUROC, and segment AUROC, on ``val`` (NaN where the
    validation segments lack damage)."""
    s = score_segments(net.eval(), val)
    points = _ranking(s["logits"], s["labels"])
    segments = _ranking(s["scores"], np.array([seg.damaged for seg in val]))
    return {
        "val_point_ap": points["ap"],
        "val_point_auroc": points["auroc"],
        "val_segment_auroc": segments["auroc"],
    }


def train_raster(
    data: Sequence[str | Path], out: str | Path, config: RasterTrainConfig | None = None
) -> Path:
    """Train (or resume) a raster scorer on the captures ``data``; returns ``raster.pt``."""
    from detector.checkpoint import load_raster_training, save_raster_detector

    config = config or RasterTrainConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for orphan in out.glob(".*.tmp"):  # left by a kill during an atomic save
        orphan.unlink()
    torch.set_num_threads(config.threads)
    raster = Raster()
    datasets = [Dataset(d) for d in data]
    train, val = split(datasets, raster, config.val_fraction)
    torch.manual_seed(config.seed)
    device = resolve_device(config.device, f"{_OWNER}.device")
    net = RasterNet(config.width, config.separable, config.separable_first).to(device)
    optimizer = torch.optim.AdamW(
        net.parameters(), config.learning_rate, weight_decay=config.weight_decay
    )
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, config.learning_rate, total_steps=config.steps
    )
    rng = np.random.default_rng([config.seed, 1])
    step, best, best_step, best_state, minutes_before = 0, -math.inf, 0, None, 0.0
    log_path = out / "log.csv"
    if (out / "last.pt").exists():
        saved, optimizer_state, state = load_raster_training(out / "last.pt")
        # a field added since the run started took its default there
        if {**asdict(RasterTrainConfig()), **state["config"]} != asdict(config):
            raise ValueError(
                f"{out / 'last.pt'} was trained with other settings ({state['config']}); "
                "use another --out or the same settings"
            )
        net.load_state_dict(saved.net.state_dict())
        optimizer.load_state_dict(optimizer_state)
        schedule.load_state_dict(state["schedule"])
        set_rng_state(state["rng"], rng)
        step, best, minutes_before = state["step"], state["best"], state["minutes"]
        best_step, row = state["best_step"], dict(state["log"])
        best_state = dict(state["best_state"])
        truncate_log(log_path, state["log"])
    metadata = {
        "data": [str(d) for d in data],
        "data_meta": datasets[0].meta,
        "train_config": asdict(config),
        "n_train_segments": len(train),
        "n_val_segments": len(val),
    }
    started = time.monotonic()
    pos_weight = torch.tensor(config.pos_weight, device=device)
    while step < config.steps:
        net.train()
        for _ in range(min(config.eval_every, config.steps - step)):
            x, y = crops(train, rng, config.batch, config.crop)
            x, y = x.to(device), y.to(device)
            valid = y >= 0
            loss = F.binary_cross_entropy_with_logits(
                net(x)[valid], y[valid].float(), pos_weight=pos_weight
            )
            if not torch.isfinite(loss):
                raise FloatingPointError(f"raster training loss is {loss.item()} at step {step}")
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
            step += 1
        row = {
            "epoch": step // config.eval_every + (step % config.eval_every > 0),
            "step": step,
            "train_loss": loss.item(),
            **validate(net, val),
            "minutes": minutes_before + (time.monotonic() - started) / 60,
        }
        if best_state is None or not row["val_point_ap"] <= best:  # NaN: the latest is kept
            best, best_step = row["val_point_ap"], step
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        save_raster_detector(
            out / "last.pt",
            RasterDetector(net, 0.5, raster, metadata),
            optimizer=optimizer,
            training={
                "step": step,
                "best": best,
                "best_step": best_step,
                "best_state": best_state,
                "minutes": row["minutes"],
                "log": row,
                "schedule": schedule.state_dict(),
                "rng": rng_state(rng),
                "config": asdict(config),
            },
        )
        append_csv(log_path, row)  # after the save: a resumed run writes no row twice
        print(", ".join(f"{k} {v:.4g}" for k, v in row.items()), flush=True)
    assert best_state is not None
    best_net = RasterNet(config.width, config.separable, config.separable_first)
    best_net.load_state_dict(best_state)
    record = {**metadata, "best_step": best_step, "minutes": row["minutes"]}
    chosen = RasterDetector(best_net, 0.5, raster, record)
    return save_raster_detector(out / "raster.pt", calibrate_raster(chosen, val, config.target_fpr))


def calibrate_raster(
    detector: RasterDetector, val: Sequence[SegmentImage], target_fpr: float = 0.05
) -> RasterDetector:
    """``detector`` with a Platt scaling of its return logits fitted on the returns of
    ``val`` (the identity where they lack a class), its threshold flagging ``target_fpr`` of
    the normal ``val`` segments and the validation figures in its metadata."""
    s = score_segments(detector.net, val)
    both_classes = s["labels"].any() and not s["labels"].all()
    scaling = fit_logit_scaling(s["logits"], s["labels"]) if both_classes else LogitScaling()
    damaged = np.array([seg.damaged for seg in val])
    threshold = threshold_at_fpr(s["scores"][~damaged], target_fpr)
    calibration = {
        "target_fpr": target_fpr,
        "n_normal": int((~damaged).sum()),
        "n_returns": len(s["labels"]),
        "logit_scaling": {"scale": scaling.scale, "bias": scaling.bias},
        "previous": detector.metadata.get("threshold_calibration"),
        **{f"val_point_{k}": v for k, v in _ranking(s["logits"], s["labels"]).items()},
    }
    metadata = {**detector.with_changes().metadata, "threshold_calibration": calibration}
    return detector.with_changes(threshold=threshold, metadata=metadata, scaling=scaling)


def calibrate_raster_checkpoint(
    model: str | Path,
    data: str | Path,
    out: str | Path,
    target_fpr: float = 0.05,
    device: str = DEFAULT_DEVICE,
) -> RasterDetector:
    """Load the raster scorer ``model``, calibrate it (:func:`calibrate_raster`, its network
    on ``device``) on every segment of the validation capture ``data`` and write it to ``out``
    (atomically; its other metadata, the map settings included, kept); returns what was
    written."""
    from detector.checkpoint import load_raster_detector, save_raster_detector

    if not 0.0 < target_fpr < 1.0:
        raise ValueError(f"fpr must be in (0, 1), got {target_fpr!r}")
    loaded = load_raster_detector(model).to(device)
    dataset = Dataset(data)
    segments = segment_images(dataset, loaded.raster)
    if all(seg.damaged for seg in segments) or not any(seg.damaged for seg in segments):
        raise ValueError(f"data: {dataset.root} needs damaged and normal segments to calibrate on")
    result = calibrate_raster(loaded, segments, target_fpr)
    result.metadata["threshold_calibration"]["data"] = str(dataset.root)
    save_raster_detector(out, result)
    return result
