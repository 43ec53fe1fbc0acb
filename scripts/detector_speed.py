"""Scoring speed of the detector architecture (untrained: speed does not depend on weights).

    python scripts/detector_speed.py

prints batched clouds/s and single-cloud latency at 1,024 and 2,048 points, with and without
the thesis's Chamfer score (docs/detector-notes.md).
"""

from __future__ import annotations

from detector.bench import run
from detector.model import PointNetConfig
from detector.scoring import Detector, DetectorNet, ModelConfig, ScoringConfig

for n_points in (1024, 2048):
    for chamfer in (True, False):
        model = ModelConfig(
            classifier=PointNetConfig(n_points=n_points),
            scoring=ScoringConfig(n_points=n_points, reconstruction_score=chamfer),
        )
        print(f"thesis Chamfer score {'on' if chamfer else 'off'}:")
        for line in run(Detector(DetectorNet(model), threshold=0.01), n_points=n_points):
            print("  " + line)
