"""Probe a patch-autoencoder configuration: train the patch network alone, score a capture.

The figures in docs/detector-notes.md come from this script, e.g.::

    python -m inspect_env capture --stations 160 --scans 12 --seed 1 --out data/train
    python -m inspect_env capture --stations 40 --scans 12 --seed 2 --out data/test
    python -m experiments.probes.patch_ae data/train data/test --patches 48 --points 64 --hole 24

It prints one JSON line: steps, final height error, segment AUROC (and recall at 5 % false
positives) per tier, and per-point AUROC.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from detector.dataset import Dataset
from detector.metrics import auroc, tpr_at_fpr
from detector.model import PointNetConfig
from detector.patch_model import PatchAEConfig
from detector.patches import PatchConfig, extract_patches
from detector.scoring import Detector, DetectorNet, ModelConfig, ScoringConfig
from detector.train import patch_loss, resample_batch


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("train")
    parser.add_argument("test")
    parser.add_argument("--grid", type=int, default=8)
    parser.add_argument("--latent", type=int, default=16)
    parser.add_argument("--patches", type=int, default=48)
    parser.add_argument("--points", type=int, default=64, help="points per patch")
    parser.add_argument("--hole", type=int, default=0)
    parser.add_argument("--cloud-points", type=int, default=1024)
    parser.add_argument("--minutes", type=float, default=4.0, help="training wall time")
    parser.add_argument("--steps", type=int, default=None, help="stop after this many steps")
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    torch.manual_seed(0)
    train, test = Dataset(args.train), Dataset(args.test)
    normal = [np.asarray(train[i].points) for i in range(len(train)) if not train.damaged[i]]
    model = ModelConfig(
        classifier=PointNetConfig(n_points=256, base_width=8),
        patch_ae=PatchAEConfig(latent=args.latent, grid=args.grid),
        scoring=ScoringConfig(
            n_points=args.cloud_points, patches=PatchConfig(args.patches, args.points, args.hole)
        ),
    )
    net = DetectorNet(model)
    optimizer = torch.optim.Adam(net.patch_ae.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    start, steps, loss = time.monotonic(), 0, torch.zeros(())
    while time.monotonic() - start < 60 * args.minutes and steps != args.steps:
        batch = resample_batch(
            [normal[i] for i in rng.choice(len(normal), 32)], args.cloud_points, rng
        )
        loss = patch_loss(net, extract_patches(batch, model.scoring.patches), model)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        steps += 1
    detector = Detector(net, threshold=1.0)
    score_list: list[float] = []
    point_scores = []
    for i in range(0, len(test), 64):
        clouds = [test[j].points for j in range(i, min(i + 64, len(test)))]
        for out in detector.score_batch(clouds):
            score_list.append(out.score)
            point_scores.append(out.point_scores)
    scores, damaged, tiers = np.array(score_list), np.asarray(test.damaged), np.asarray(test.tiers)
    result = {
        "args": vars(args),
        "steps": steps,
        "height_mae_mm": 1000 * loss.item(),
        "auroc_all": auroc(scores, damaged),
    }
    for code, tier in ((1, "easy"), (2, "medium"), (3, "hard")):
        keep = ~damaged | (tiers == code)
        result[tier] = [auroc(scores[keep], damaged[keep]), tpr_at_fpr(scores[keep], damaged[keep])]
    masks = np.concatenate([test[i].damage_mask for i in range(len(test))])
    result["per_point_auroc"] = auroc(np.concatenate(point_scores), masks)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
