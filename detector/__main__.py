"""Command line: ``python -m detector {train,sweep,eval,bench}``."""

from __future__ import annotations

import argparse
import json
import sys

from detector.parallel import add_ray_arguments


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m detector", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train (or resume) a detector on a dataset")
    train.add_argument("--out", required=True, help="run folder: last.pt, best.pt, log.csv")
    train.add_argument("--lr", type=float, default=1e-3)
    train.add_argument("--base-width", type=int, default=32, help="PointNet base width")
    _training_arguments(train)
    train.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: torch's; 1 is faster when other jobs share the cores)",
    )

    sw = sub.add_parser("sweep", help="Ray Tune search over training settings (resumes)")
    sw.add_argument("--out", default="runs/detector-sweep", help="sweep folder: best.json, tune/")
    sw.add_argument("--trials", type=int, default=8, help="trials drawn from the search space")
    sw.add_argument("--grace-epochs", type=int, default=2, help="epochs before ASHA may stop")
    _training_arguments(sw)
    add_ray_arguments(sw)

    ev = sub.add_parser("eval", help="metrics JSON, markdown table and plots for a dataset")
    ev.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    ev.add_argument("--data", required=True, help="dataset folder")
    ev.add_argument("--out", required=True, help="report folder")

    bench = sub.add_parser("bench", help="inference throughput and latency")
    bench.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    bench.add_argument("--points", type=int, default=2048)

    args = parser.parse_args(argv)
    try:
        if args.command == "train":
            from detector.train import train

            if args.threads:
                import torch

                torch.set_num_threads(args.threads)
            model, config = _training(args, base_width=args.base_width, learning_rate=args.lr)
            print(f"best model: {train(args.data, args.out, model, config)}")
        elif args.command == "sweep":
            from detector.parallel import from_args
            from detector.sweep import SweepConfig, sweep

            model, config = _training(args)
            summary = sweep(
                SweepConfig(
                    data=args.data,
                    out=args.out,
                    trials=args.trials,
                    grace_epochs=args.grace_epochs,
                    seed=args.seed,
                    model=model,
                    train=config,
                ),
                from_args(args),
            )
            print(json.dumps(summary, indent=2))
        elif args.command == "eval":
            import detector
            from detector.dataset import Dataset
            from detector.evaluate import evaluate, write_report

            result = evaluate(detector.load(args.model), Dataset(args.data))
            report = write_report(result, args.out)
            print(report.read_text())
        else:
            import detector
            from detector.bench import run

            for line in run(detector.load(args.model), args.points):
                print(line)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


def _training_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``train`` and ``sweep``: the data, the base model and training."""
    parser.add_argument("--data", required=True, help="dataset folder (inspect-clouds format)")
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--patience", type=int, default=5, help="early-stopping patience")
    parser.add_argument("--max-minutes", type=float, default=30.0)
    parser.add_argument("--points", type=int, default=1024, help="points per cloud for patches")
    parser.add_argument(
        "--classifier-points", type=int, default=512, help="points per cloud for the classifier"
    )
    parser.add_argument(
        "--top-k", type=int, default=20, help="highest point scores averaged into a cloud's score"
    )
    parser.add_argument("--seed", type=int, default=0)


def _training(args: argparse.Namespace, base_width: int = 32, learning_rate: float = 1e-3):
    """The (ModelConfig, TrainConfig) of :func:`_training_arguments` options."""
    from detector.model import PointNetConfig
    from detector.scoring import ModelConfig, ScoringConfig
    from detector.train import TrainConfig

    model = ModelConfig(
        classifier=PointNetConfig(n_points=args.classifier_points, base_width=base_width),
        scoring=ScoringConfig(n_points=args.points, top_k=args.top_k),
    )
    config = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        learning_rate=learning_rate,
        patience=args.patience,
        max_minutes=args.max_minutes,
        seed=args.seed,
    )
    return model, config


if __name__ == "__main__":
    sys.exit(main())
