"""Scoring speed of the detector architecture (untrained: speed does not depend on weights).

    python -m experiments.probes.detector_speed

prints batched clouds/s and single-cloud latency at 1,024 and 2,048 points, with and without
the thesis's Chamfer score (docs/detector-notes.md).
"""

from __future__ import annotations

import argparse

from detector.bench import run
from detector.model import PointNetConfig
from detector.scoring import Detector, DetectorNet, ModelConfig, ScoringConfig


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", default="1024,2048", help="comma-separated cloud sizes")
    parser.add_argument("--batch", type=int, default=64, help="clouds per batch")
    parser.add_argument("--repeats", type=int, default=5, help="timed batches per figure")
    args = parser.parse_args(argv)
    for n_points in (int(n) for n in args.points.split(",")):
        for chamfer in (True, False):
            model = ModelConfig(
                classifier=PointNetConfig(n_points=n_points),
                scoring=ScoringConfig(n_points=n_points, reconstruction_score=chamfer),
            )
            print(f"{n_points} points, thesis Chamfer score {'on' if chamfer else 'off'}:")
            detector = Detector(DetectorNet(model), threshold=0.01)
            for line in run(detector, n_points, args.batch, args.repeats):
                print("  " + line)


if __name__ == "__main__":
    main()
