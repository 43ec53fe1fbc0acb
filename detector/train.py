"""Training the detector: the thesis's multi-output PointNet plus the patch autoencoder.

One optimiser trains both networks of a :class:`~detector.scoring.DetectorNet` on a dataset in
the ``inspect-clouds`` format:

* classifier loss: cross-entropy over the four shapes (all clouds) + ``chamfer_weight`` x the
  thesis's Chamfer reconstruction loss (undamaged clouds, normalised to unit size);
* patch loss: mean absolute height error of the patch autoencoder on the patches of undamaged
  clouds (metric scale), with random in-plane rotations and mirror flips as augmentation;
* point loss: binary cross-entropy of the point head's damage logits against the per-point
  damage masks (all clouds), on the autoencoder's residuals (no gradient into the autoencoder,
  which learns normal surface only).

With ``chunk_points`` above 0 the networks learn from the spatial chunks the environment scores
(:func:`detector.scan_scoring.chunks_with_context`: each segment cut into chunks of at most that
many returns, each with its context) instead of whole segments, so the patches have the
density they have when scored; a chunk is damaged when any of its returns lies on damage. The
threshold is then calibrated on the validation segments scored in chunks, and the checkpoint's
``map_chunk_points`` / ``map_chunk_extent`` tell the environment to score so.

The last ``val_fraction`` of the records (whole stations, since captures are written station by
station) is held out: it drives early stopping and calibrates the threshold (the
``1 - target_fpr`` quantile of its normal clouds' scores). Every epoch writes ``last.pt`` (with
the optimiser state and the numpy, torch and Python RNG states, for resuming) and, when
validation improves, ``best.pt``; then ``log.csv`` gets the epoch's line. Rerunning the same
command resumes from ``last.pt`` bit-identically to a run that was never interrupted; the log is
first made to end at ``last.pt``'s epoch (a kill between the save and the log line loses no
line, and none is repeated), and temporary files of an interrupted save are removed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from detector.chamfer import chamfer_distance
from detector.constants import MIN_POINTS
from detector.dataset import LABELS, Dataset
from detector.device import DEFAULT_DEVICE, resolve_device
from detector.metrics import threshold_at_fpr, threshold_mean_std, threshold_percentile
from detector.model import PointNet
from detector.patch_model import surface_height
from detector.patches import Patches, extract_patches
from detector.run_log import append_csv, rng_state, set_rng_state, truncate_log
from detector.scan_scoring import SEGMENT_CHUNK_EXTENT, chunks_with_context, score_in_chunks
from detector.scoring import (
    Detector,
    DetectorNet,
    ModelConfig,
    classifier_input,
    patch_heights,
    point_outputs,
)
from detector.validation import check_finite_fields


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (validated)."""

    epochs: int = 30
    batch_size: int = 32
    learning_rate: float = 1e-3
    chamfer_weight: float = 1.0
    patience: int = 5
    val_fraction: float = 0.2
    target_fpr: float = 0.05
    jitter: float = 0.0005
    point_weight: float = 1.0
    """Weight of the point head's cross-entropy in the loss."""
    damage_pos_weight: float = 5.0
    """Weight of damaged points in that cross-entropy (they are a few per cent of points)."""
    seed: int = 0
    max_minutes: float = 30.0
    """Stop after this much wall time (the epoch in progress finishes)."""
    chunk_points: int = 0
    """Train on scoring chunks of at most this many returns (module docstring); 0: whole
    segments."""
    chunk_extent: float = SEGMENT_CHUNK_EXTENT
    """Largest chunk span, metres (with ``chunk_points``)."""
    init: str = ""
    """Checkpoint whose damage networks the training starts from (fine-tuning; its model
    configuration replaces ``model``, its shape head is left out); "": from scratch."""
    device: str = DEFAULT_DEVICE
    """``auto`` (CUDA where torch sees a GPU, else CPU), ``cpu`` or ``cuda``."""

    def __post_init__(self) -> None:
        check_finite_fields(self)
        resolve_device(self.device, "TrainConfig.device")
        checks = {
            "epochs": self.epochs >= 1,
            "batch_size": self.batch_size >= 2,
            "learning_rate": self.learning_rate > 0,
            "chamfer_weight": self.chamfer_weight >= 0,
            "patience": self.patience >= 1,
            "val_fraction": 0.0 < self.val_fraction < 1.0,
            "target_fpr": 0.0 < self.target_fpr < 1.0,
            "jitter": self.jitter >= 0,
            "point_weight": self.point_weight >= 0,
            "damage_pos_weight": self.damage_pos_weight > 0,
            "max_minutes": self.max_minutes > 0,
            "chunk_points": self.chunk_points == 0 or self.chunk_points >= 2 * MIN_POINTS,
            "chunk_extent": self.chunk_extent > 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"TrainConfig.{name} is out of range: {getattr(self, name)!r}")


def _random_pick(count: int, n: int, rng: np.random.Generator) -> np.ndarray:
    return rng.choice(count, size=n, replace=count < n)


def _masked_batch(
    clouds: list[np.ndarray],
    masks: list[np.ndarray],
    n: int,
    rng: np.random.Generator,
    jitter: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random resamples (B, n, 3) of clouds with their damage masks (B, n)."""
    picks = [_random_pick(len(c), n, rng) for c in clouds]
    sampled = np.stack([c[i] for c, i in zip(clouds, picks, strict=True)]).astype(np.float32)
    if jitter > 0:
        sampled += rng.normal(0.0, jitter, sampled.shape).astype(np.float32)
    mask = np.stack([m[i] for m, i in zip(masks, picks, strict=True)])
    return torch.from_numpy(sampled), torch.from_numpy(mask)


def resample_batch(
    clouds: list[np.ndarray], n: int, rng: np.random.Generator, jitter: float = 0.0
) -> torch.Tensor:
    """Random resamples ``(B, n, 3)`` of ``clouds`` (with replacement only where a cloud has
    fewer than ``n`` points), plus Gaussian ``jitter`` (metres) when it is above 0."""
    return _masked_batch(clouds, [np.zeros(len(c), bool) for c in clouds], n, rng, jitter)[0]


def point_loss(
    net: DetectorNet,
    patches: Patches,
    sampled: torch.Tensor,
    mask: torch.Tensor,
    config: ModelConfig,
    pos_weight: float,
) -> torch.Tensor:
    """Cross-entropy of the point head's logits on clouds (B, n, 3) against masks (B, n).

    ``patches`` are the clouds' patches; the autoencoder's heights get no gradient.
    """
    with torch.no_grad():
        heights = patch_heights(net, patches, config.scoring.patches)
    _, logits = point_outputs(net, patches, heights, sampled)
    return F.binary_cross_entropy_with_logits(
        logits, mask.float(), pos_weight=torch.tensor(pos_weight, device=logits.device)
    )


def patch_loss(
    net: DetectorNet,
    patches: Patches,
    config: ModelConfig,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Mean absolute height error of the patch autoencoder on ``patches``, metres."""
    b, p, k, _ = patches.local.shape
    local = patches.local.reshape(b * p, k, 3)
    # drawn on the CPU (the generator's device), so every device sees the same augmentation
    angle = torch.rand(b * p, generator=generator).to(local.device) * (2 * math.pi)
    cos, sin = torch.cos(angle), torch.sin(angle)
    coin = torch.rand(b * p, generator=generator).to(local.device)
    flip = torch.where(coin < 0.5, -1.0, 1.0)
    x, y = local[..., 0], local[..., 1] * flip[:, None]
    xy = torch.stack([cos[:, None] * x - sin[:, None] * y, sin[:, None] * x + cos[:, None] * y], -1)
    augmented = torch.cat([xy, local[..., 2:]], dim=-1)
    heights = net.patch_ae(config.scoring.patches.context(augmented))
    return (surface_height(heights, xy) - local[..., 2]).abs().mean()


def classifier_loss(
    classifier: PointNet,
    sampled: torch.Tensor,
    labels: torch.Tensor,
    normal: torch.Tensor,
    chamfer_weight: float,
) -> tuple[torch.Tensor, float]:
    """Cross-entropy (+ Chamfer on normal clouds) and the batch's accuracy."""
    normalized = classifier_input(sampled, classifier.config.n_points)
    out = classifier(normalized)
    loss = F.cross_entropy(out.logits, labels) + out.regularizer
    if out.reconstruction is not None and chamfer_weight > 0 and normal.any():
        loss = (
            loss
            + chamfer_weight
            * chamfer_distance(normalized[normal], out.reconstruction[normal]).mean()
        )
    accuracy = float((out.logits.argmax(-1) == labels).float().mean())
    return loss, accuracy


def _load(dataset: Dataset):
    records = [dataset[i] for i in range(len(dataset))]
    clouds = [np.asarray(r.points, dtype=np.float32) for r in records]
    masks = [np.asarray(r.damage_mask, dtype=bool) for r in records]
    return clouds, masks, np.asarray(dataset.labels, dtype=np.int64), np.asarray(dataset.damaged)


def _chunk_samples(clouds, masks, labels, indices: np.ndarray, config: TrainConfig):
    """The scoring chunks (with context) of records ``indices``: clouds, masks, labels, damaged."""
    out_clouds, out_masks, out_labels = [], [], []
    for i in indices:
        for _, context in chunks_with_context(clouds[i], config.chunk_points, config.chunk_extent):
            out_clouds.append(clouds[i][context])
            out_masks.append(masks[i][context])
            out_labels.append(labels[i])
    damaged = np.array([m.any() for m in out_masks], dtype=bool)
    return out_clouds, out_masks, np.asarray(out_labels, dtype=np.int64), damaged


def train(
    data: str | Path,
    out: str | Path,
    model: ModelConfig | None = None,
    config: TrainConfig | None = None,
    show_progress: bool = True,
    on_epoch: Callable[[dict], None] | None = None,
) -> Path:
    """Train (or resume training) a detector on ``data``; returns the path of ``best.pt``.

    ``on_epoch(row)`` is called with each epoch's ``log.csv`` row once it is on disk (a sweep
    reports it to Ray Tune).
    """
    from detector.checkpoint import load_training_state, save_detector

    model = model or ModelConfig()
    config = config or TrainConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    dataset = Dataset(data)
    record_clouds, record_masks, record_labels, record_damaged = _load(dataset)
    n_records = len(record_clouds)
    n_val = max(2, int(round(n_records * config.val_fraction)))
    train_records = np.arange(n_records - n_val)
    val_records = np.arange(n_records - n_val, n_records)
    clouds, masks, labels, damaged = record_clouds, record_masks, record_labels, record_damaged
    train_idx, val_idx = train_records, val_records
    if config.chunk_points:
        parts = [
            _chunk_samples(record_clouds, record_masks, record_labels, r, config)
            for r in (train_records, val_records)
        ]
        clouds, masks = parts[0][0] + parts[1][0], parts[0][1] + parts[1][1]
        labels, damaged = (np.concatenate([parts[0][k], parts[1][k]]) for k in (2, 3))
        train_idx = np.arange(len(parts[0][0]))
        val_idx = np.arange(len(parts[0][0]), len(clouds))
    device = resolve_device(config.device, "TrainConfig.device")
    if config.init:
        model, initial = _initial_weights(config.init)
    net = DetectorNet(model)
    if config.init:
        net.load_state_dict(initial)
    net = net.to(device)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    start_epoch, best, stale, minutes_before = 0, math.inf, 0, 0.0
    rng = np.random.default_rng([config.seed, 0])
    log_path = out / "log.csv"
    for orphan in out.glob(".*.tmp"):  # left by a kill during an atomic save
        orphan.unlink()
    if (out / "last.pt").exists():
        state = load_training_state(out / "last.pt", net, optimizer)
        start_epoch, best, stale = state["epoch"] + 1, state["best"], state["stale"]
        minutes_before = state.get("minutes", 0.0)
        if "rng" in state:
            set_rng_state(state["rng"], rng)
        else:  # written before the RNG states were saved
            rng = np.random.default_rng([config.seed, start_epoch])
        if "log" in state:
            truncate_log(log_path, state["log"])
    started = time.monotonic()
    n = model.scoring.n_points
    for epoch in range(start_epoch, config.epochs):
        net.train()
        order = rng.permutation(train_idx)
        steps = [order[i : i + config.batch_size] for i in range(0, len(order), config.batch_size)]
        steps = [s for s in steps if len(s) >= 2]
        totals = np.zeros(4)
        bar = tqdm(steps, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not show_progress)
        for batch in bar:
            sampled, mask = _masked_batch(
                [clouds[i] for i in batch], [masks[i] for i in batch], n, rng, config.jitter
            )
            sampled, mask = sampled.to(device), mask.to(device)
            normal = torch.from_numpy(~damaged[batch]).to(device)
            c_loss, accuracy = classifier_loss(
                net.classifier,
                sampled,
                torch.from_numpy(labels[batch]).to(device),
                normal,
                config.chamfer_weight,
            )
            patches = extract_patches(sampled, model.scoring.patches)
            p_loss = torch.zeros((), device=device)
            if normal.any():
                p_loss = patch_loss(net, patches.rows(normal), model)
            h_loss = point_loss(net, patches, sampled, mask, model, config.damage_pos_weight)
            # patch error is in metres: ~1 mm -> 0.1
            loss = c_loss + 100.0 * p_loss + config.point_weight * h_loss
            _check_finite(loss.item(), epoch, f"training loss (step {bar.n + 1})", config)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            totals += [c_loss.item(), p_loss.item(), accuracy, h_loss.item()]
            bar.set_postfix(
                cls=f"{totals[0] / (bar.n + 1):.3f}",
                patch_mm=f"{1000 * totals[1] / (bar.n + 1):.2f}",
                point=f"{totals[3] / (bar.n + 1):.3f}",
            )
        net.eval()
        val = _validate(net, clouds, masks, labels, damaged, val_idx, model, config)
        _check_finite(val["loss"], epoch, "validation loss", config)
        train_means = totals / max(len(steps), 1)
        improved = val["loss"] < best
        best, stale = (val["loss"], 0) if improved else (best, stale + 1)
        row = {
            "epoch": epoch + 1,
            "train_classifier_loss": train_means[0],
            "train_patch_mae_m": train_means[1],
            "train_accuracy": train_means[2],
            "train_point_loss": train_means[3],
            **{f"val_{k}": v for k, v in val.items()},
            "minutes": minutes_before + (time.monotonic() - started) / 60,
        }
        detector = calibrate(
            net, record_clouds, record_labels, record_damaged, train_records, val_records, config
        )
        metadata = {
            "data": str(data),
            "data_meta": dataset.meta,
            "seed": config.seed,
            "epoch": epoch + 1,
            "train_config": asdict(config),
            "log": row,
            **detector.metadata,
            **_chunk_metadata(config),
        }
        save_detector(
            out / "last.pt",
            detector,
            metadata,
            optimizer=optimizer,
            training={
                "epoch": epoch,
                "best": best,
                "stale": stale,
                "minutes": row["minutes"],
                "log": row,
                "rng": rng_state(rng),
            },
        )
        if improved:
            save_detector(out / "best.pt", detector, metadata)
        append_csv(log_path, row)  # after the save: a resumed run writes no row twice
        if on_epoch is not None:
            on_epoch(row)
        timed_out = row["minutes"] > config.max_minutes
        if stale >= config.patience or timed_out:
            break
    return out / "best.pt"


@torch.inference_mode()
def _validate(
    net, clouds, masks, labels, damaged, val_idx, model: ModelConfig, config: TrainConfig
):
    rng = np.random.default_rng(config.seed + 1)
    gen = torch.Generator().manual_seed(config.seed + 1)
    c_losses, p_losses, h_losses, correct = [], [], [], 0.0
    for i in range(0, len(val_idx), config.batch_size):
        batch = val_idx[i : i + config.batch_size]
        sampled, mask = _masked_batch(
            [clouds[j] for j in batch], [masks[j] for j in batch], model.scoring.n_points, rng, 0.0
        )
        device = next(net.parameters()).device
        sampled, mask = sampled.to(device), mask.to(device)
        normal = torch.from_numpy(~damaged[batch]).to(device)
        patches = extract_patches(sampled, model.scoring.patches)
        h_loss = point_loss(net, patches, sampled, mask, model, config.damage_pos_weight)
        h_losses.append(float(h_loss) * len(batch))
        c_loss, accuracy = classifier_loss(
            net.classifier,
            sampled,
            torch.from_numpy(labels[batch]).to(device),
            normal,
            config.chamfer_weight,
        )
        c_losses.append(float(c_loss) * len(batch))
        correct += accuracy * len(batch)
        if normal.any():
            p_loss = float(patch_loss(net, patches.rows(normal), model, gen))
            p_losses.append(p_loss * int(normal.sum()))
    n_normal = max(int((~damaged[val_idx]).sum()), 1)
    c = sum(c_losses) / len(val_idx)
    p = sum(p_losses) / n_normal
    h = sum(h_losses) / len(val_idx)
    return {
        "loss": c + 100.0 * p + config.point_weight * h,
        "classifier_loss": c,
        "patch_mae_m": p,
        "point_loss": h,
        "accuracy": correct / len(val_idx),
    }


def calibrate(
    net: DetectorNet, clouds, labels, damaged, train_idx, val_idx, config: TrainConfig
) -> Detector:
    """A detector whose default threshold flags ``target_fpr`` of the normal validation clouds.

    The thesis's rules on training scores are stored beside it (``thesis_mean_0.5std``,
    ``thesis_p75``), and so are the per-class mean and std of the classifier's confidence on
    normal training clouds, for the thesis's Ch. 5.1 Z-score baseline.
    """
    detector = Detector(net, threshold=math.inf)
    val_normal = [clouds[i] for i in val_idx if not damaged[i]]
    train_normal_idx = [i for i in train_idx[:: max(1, len(train_idx) // 400)] if not damaged[i]]
    train_normal = [clouds[i] for i in train_normal_idx]
    train_out = _score_all(detector, train_normal)
    val_scores = _segment_scores(detector, val_normal, config)
    train_scores = _segment_scores(detector, train_normal, config, whole=train_out)
    confidence = np.array([s.class_probs.max() for s in train_out])
    train_labels = labels[train_normal_idx]
    stats = {
        name: {
            "mean": float(confidence[train_labels == code].mean()),
            "std": float(confidence[train_labels == code].std()),
        }
        if (train_labels == code).any()
        else {"mean": 1.0, "std": 1.0}
        for code, name in enumerate(LABELS)
    }
    thresholds = {
        "default": threshold_at_fpr(val_scores, config.target_fpr),
        "thesis_mean_0.5std": threshold_mean_std(train_scores, 0.5),
        "thesis_p75": threshold_percentile(train_scores, 75.0),
    }
    return Detector(net, thresholds["default"], thresholds, {"confidence_stats": stats})


def _initial_weights(path: str) -> tuple[ModelConfig, dict[str, torch.Tensor]]:
    """The model configuration and damage-network weights of checkpoint ``path`` (no shape
    head: it is trained afterwards on the frozen detector, ``detector.train_classifier``)."""
    from detector.checkpoint import load_detector

    net = load_detector(path).net
    weights = {k: v for k, v in net.state_dict().items() if not k.startswith("shape_head.")}
    return replace(net.config, shape_head=None), weights


def _chunk_metadata(config: TrainConfig) -> dict:
    """What a checkpoint trained on chunks tells the environment (none for whole segments)."""
    if not config.chunk_points:
        return {}
    return {"map_chunk_points": config.chunk_points, "map_chunk_extent": config.chunk_extent}


def _segment_scores(detector: Detector, clouds, config: TrainConfig, whole=None) -> np.ndarray:
    """The clouds' scores as the environment computes them: in chunks with ``chunk_points``,
    else whole (``whole``: those results, where the caller has them already)."""
    if config.chunk_points:
        chunks = (config.chunk_points, config.chunk_extent)
        return np.array([s.score for s in score_in_chunks(detector, clouds, *chunks, batch=64)])
    return np.array([s.score for s in (whole or _score_all(detector, clouds))])


def _score_all(detector: Detector, clouds: list[np.ndarray], batch: int = 64):
    results = []
    for i in range(0, len(clouds), batch):
        results.extend(detector.score_batch(clouds[i : i + batch]))
    return results


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite."""


def _check_finite(loss: float, epoch: int, what: str, config: TrainConfig) -> None:
    if not math.isfinite(loss):
        raise TrainingDiverged(
            f"training diverged in epoch {epoch + 1}: {what} is {loss}; lower "
            f"TrainConfig.learning_rate (now {config.learning_rate}) and train again "
            "(last.pt and best.pt hold the last finite epoch)"
        )
