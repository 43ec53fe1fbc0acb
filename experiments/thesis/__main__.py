"""Command line: ``python -m experiments.thesis {reproduce,simple-objects}``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments.thesis.reproduce import ThesisConfig
from experiments.thesis.simple_objects import SimpleObjectsConfig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.thesis", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    simple = sub.add_parser("simple-objects", help="thesis Simple Objects clouds (dataset)")
    simple.add_argument(
        "--style", default=SimpleObjectsConfig.style, help="full, targeted, random or damaged"
    )
    simple.add_argument("--per-object", type=int, default=SimpleObjectsConfig.per_object)
    simple.add_argument("--points", type=int, default=SimpleObjectsConfig.n_points)
    simple.add_argument("--seed", type=int, default=SimpleObjectsConfig.seed)
    simple.add_argument("--out", required=True, help="dataset folder (resumes if it exists)")

    thesis = sub.add_parser("reproduce", help="rerun the thesis's Ch. 4-6 experiments (CPU sizes)")
    thesis.add_argument("--out", default="docs/thesis-reproduction", help="results folder")
    thesis.add_argument(
        "--per-object",
        type=int,
        default=ThesisConfig.train_per_object,
        help="training clouds per object",
    )
    thesis.add_argument("--epochs", type=int, default=ThesisConfig.classifier_epochs)
    thesis.add_argument(
        "--ae-points",
        type=int,
        default=ThesisConfig.autoencoder_points,
        help="points the multi-output models reconstruct",
    )
    thesis.add_argument("--seed", type=int, default=ThesisConfig.seed)
    thesis.add_argument(
        "--threads", type=int, default=2, help="torch CPU threads (1 when other jobs share cores)"
    )
    thesis.add_argument(
        "--normalize",
        action="store_true",
        help="scale every cloud to unit size (the first runs; the thesis did not)",
    )
    thesis.add_argument(
        "--skip-ch4", action="store_true", help="rerun Ch. 5-6 only, keep Ch. 4 from results.json"
    )

    args = parser.parse_args(argv)
    try:
        if args.command == "simple-objects":
            from experiments.thesis.simple_objects import generate_simple_objects

            config = SimpleObjectsConfig(
                style=args.style, per_object=args.per_object, n_points=args.points, seed=args.seed
            )
            dataset = generate_simple_objects(args.out, config)
            print(f"{len(dataset)} clouds in {args.out}")
        else:
            from experiments.thesis.reproduce import reproduce

            thesis_config = ThesisConfig(
                train_per_object=args.per_object,
                classifier_epochs=args.epochs,
                autoencoder_epochs=args.epochs,
                autoencoder_points=args.ae_points,
                seed=args.seed,
                normalize=args.normalize,
            )
            reproduce(args.out, thesis_config, threads=args.threads, chapter4=not args.skip_ch4)
            print((Path(args.out) / "README.md").read_text())
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
