"""The thesis's way of training a bare PointNet (Ch. 4-6) and its two multi-output models."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from detector.chamfer import chamfer_distance
from detector.dataset import LABELS
from detector.model import PointNet, PointNetConfig, normalize_clouds
from detector.scoring import canonical_resample
from detector.train import resample_batch


def original_config(**overrides: Any) -> PointNetConfig:
    """The thesis's original multi-output model (Fig. 9-16): b = 64, T-nets, Keras momentum 0
    (PyTorch 1.0)."""
    return PointNetConfig(
        **{"base_width": 64, "use_tnet": True, "batchnorm_momentum": 1.0, **overrides}
    )


def tuned_config(**overrides: Any) -> PointNetConfig:
    """The thesis's tuned model (Ch. 6, Appendix C): b = 32, T-nets, 4,096 output points."""
    return PointNetConfig(**{"base_width": 32, "use_tnet": True, "n_points": 4096, **overrides})


def fit_pointnet(
    clouds: list[np.ndarray],
    labels: np.ndarray,
    normal: np.ndarray,
    config: PointNetConfig,
    epochs: int,
    batch_size: int = 32,
    learning_rate: float = 1e-3,
    chamfer_weight: float = 1.0,
    jitter: float = 0.01,
    seed: int = 0,
    show_progress: bool = True,
    normalize: bool = False,
    after_epoch: Callable[[int, PointNet], None] | None = None,
) -> PointNet:
    """Train a bare PointNet the thesis's way (Ch. 4-6), for reproducing its experiments.

    Each step resamples every cloud to ``config.n_points`` points (a new random subset, which
    also shuffles them) and adds uniform jitter in ``[-jitter, jitter]`` (the thesis's 0.01).
    The thesis feeds the clouds in the objects' own coordinates; ``normalize=True`` scales each
    to unit size first (centroid at the origin, farthest point at 1). Loss: cross-entropy, plus
    ``chamfer_weight`` x Chamfer distance on the ``normal`` clouds when the model has a decoder.
    ``after_epoch(epoch, model)`` runs after each epoch with the model in eval mode.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = PointNet(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=learning_rate)
    labels_t = torch.as_tensor(labels, dtype=torch.long)
    normal_t = torch.as_tensor(normal, dtype=torch.bool)
    for epoch in range(epochs):
        model.train()
        order = rng.permutation(len(clouds))
        steps = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
        bar = tqdm(steps, desc=f"epoch {epoch + 1}/{epochs}", disable=not show_progress)
        for batch in bar:
            if len(batch) < 2:
                continue
            sampled = resample_batch([clouds[i] for i in batch], config.n_points, rng)
            sampled += torch.empty_like(sampled).uniform_(-jitter, jitter)
            inputs = normalize_clouds(sampled)[0] if normalize else sampled
            out = model(inputs)
            loss = F.cross_entropy(out.logits, labels_t[batch]) + out.regularizer
            fit = normal_t[batch]
            if out.reconstruction is not None and chamfer_weight > 0 and fit.any():
                cd = chamfer_distance(inputs[fit], out.reconstruction[fit])
                loss = loss + chamfer_weight * cd.mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        if after_epoch is not None:
            after_epoch(epoch + 1, model.eval())
    return model.eval()


@torch.inference_mode()
def predict_pointnet(
    model: PointNet, clouds: list[np.ndarray], batch_size: int = 64, normalize: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Class probabilities (M, C) and the thesis's Chamfer score (M,) (NaN without decoder).

    Clouds are resampled canonically (order-independent) to the model's ``n_points`` and, with
    ``normalize`` (as the model was trained), scaled to unit size.
    """
    probs, chamfer = [], []
    for i in range(0, len(clouds), batch_size):
        sampled = torch.from_numpy(
            np.stack(
                [
                    canonical_resample(np.asarray(c, np.float32), model.config.n_points)
                    for c in clouds[i : i + batch_size]
                ]
            )
        )
        normalized = normalize_clouds(sampled)[0] if normalize else sampled
        out = model(normalized)
        probs.append(torch.softmax(out.logits, -1).numpy())
        if out.reconstruction is None:
            chamfer.append(np.full(len(sampled), np.nan))
        else:
            chamfer.append(chamfer_distance(normalized, out.reconstruction).numpy())
    return np.concatenate(probs), np.concatenate(chamfer)


def confidence_stats(
    model: PointNet, clouds: list[np.ndarray], labels: np.ndarray, normalize: bool = False
) -> dict:
    """Per class name, the mean and std of the top confidence on ``clouds`` of ``labels``: the
    statistics the Ch. 5.1 Z-score reads (``detector.evaluate.zscore_confidence``)."""
    confidence = predict_pointnet(model, clouds, normalize=normalize)[0].max(1)
    return {
        name: {
            "mean": float(confidence[labels == k].mean()),
            "std": float(confidence[labels == k].std()),
        }
        for k, name in enumerate(LABELS)
    }
