"""Command line: ``python -m detector COMMAND``: train, train-classifier, train-raster,
calibrate, sweep, eval, bench, score."""

from __future__ import annotations

import argparse
import json
import sys

from detector.cli import CommandParser
from detector.device import DEFAULT_DEVICE, DEVICES
from detector.model import PointNetConfig
from detector.parallel import add_ray_arguments
from detector.raster import RasterDetector
from detector.scan_scoring import CHUNK_POINTS, SEGMENT_CHUNK_EXTENT, SEGMENT_CHUNK_POINTS
from detector.scoring import Detector, ModelConfig
from detector.shape_head import ShapeHeadConfig
from detector.train import TrainConfig
from detector.train_classifier import ClassifierTrainConfig
from detector.train_raster import RasterTrainConfig

MODEL = ModelConfig()
"""The default model settings, the shipped detector's: the training options' defaults."""


def main(argv: list[str] | None = None) -> int:
    parser = CommandParser(prog="python -m detector", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    train = sub.add_parser("train", help="train (or resume) a detector on a dataset")
    train.add_argument("--out", required=True, help="run folder: last.pt, best.pt, log.csv")
    train.add_argument(
        "--lr", type=float, default=TrainConfig.learning_rate, help="Adam learning rate"
    )
    train.add_argument(
        "--base-width", type=int, default=MODEL.classifier.base_width, help="PointNet base width"
    )
    _training_arguments(train)
    train.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: torch's; 1 is faster when other jobs share the cores)",
    )

    tc = sub.add_parser(
        "train-classifier",
        help="train the metric-scale classification head on a frozen detector",
    )
    tc.add_argument(
        "--data", required=True, action="append", help="dataset folder (repeat for several)"
    )
    tc.add_argument("--out", required=True, help="run folder: detector.pt, report.json")
    tc.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    tc.add_argument("--epochs", type=int, default=ClassifierTrainConfig.epochs, help="per MLP")
    tc.add_argument(
        "--seed", type=int, default=ClassifierTrainConfig.seed, help="MLP j from seed + j"
    )
    tc.add_argument(
        "--members",
        type=int,
        default=ShapeHeadConfig.members,
        help="MLPs of the head's ensemble, each from its own seed",
    )
    tc.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    add_ray_arguments(tc)  # --workers / --address: the features on Ray workers

    tr = sub.add_parser(
        "train-raster", help="train (or resume) the raster scorer on LiDAR captures"
    )
    tr.add_argument(
        "--data", required=True, action="append", help="dataset folder (repeat for several)"
    )
    tr.add_argument("--out", required=True, help="run folder: raster.pt, last.pt, log.csv")
    raster_defaults = RasterTrainConfig()
    for name in ("steps", "width", "seed", "threads", "eval_every"):
        tr.add_argument(
            f"--{name.replace('_', '-')}",
            type=int,
            default=getattr(raster_defaults, name),
            help=f"default {getattr(raster_defaults, name)}",
        )
    tr.add_argument(
        "--pos-weight",
        type=float,
        default=raster_defaults.pos_weight,
        help=f"weight of damaged returns in the loss (default {raster_defaults.pos_weight})",
    )
    tr.add_argument(
        "--separable",
        action="store_true",
        help="depthwise-separable dilated layers, as the shipped model (a third of the "
        "multiply-adds); without it full 3 x 3 convolutions, as the first raster scorer",
    )
    tr.add_argument(
        "--separable-first",
        action="store_true",
        help="the first 3 x 3 layer depthwise-separable too (a sixth of its multiply-adds)",
    )
    _device_argument(tr)

    cal = sub.add_parser(
        "calibrate",
        help="set the default threshold on a validation capture (and move a shape head); "
        "for a raster scorer also fit its logit scaling",
    )
    cal.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    cal.add_argument("--data", required=True, help="validation capture (never held out)")
    cal.add_argument("--out", required=True, help="checkpoint written")
    cal.add_argument("--fpr", type=float, default=0.05, help="share of the normal segments flagged")
    cal.add_argument(
        "--head-from",
        default=None,
        help="take the shape head of this checkpoint (it reads only the descriptors)",
    )
    _device_argument(cal)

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
    ev.add_argument(
        "--chunk-points",
        type=int,
        default=SEGMENT_CHUNK_POINTS,
        help="score damage in spatial chunks of at most this many returns, as the env does "
        "(0: whole clouds)",
    )
    ev.add_argument(
        "--chunk-extent", type=float, default=SEGMENT_CHUNK_EXTENT, help="largest chunk span, m"
    )
    _resamples_argument(ev)
    _device_argument(ev)

    bench = sub.add_parser("bench", help="inference throughput and latency")
    bench.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    bench.add_argument("--points", type=int, default=2048, help="points per cloud")
    _resamples_argument(bench)
    _device_argument(bench)

    sc = sub.add_parser(
        "score", help="score point cloud files (PLY, PCD, NPY): coloured PLY + JSON each"
    )
    sc.add_argument(
        "scan",
        nargs="+",
        help="the clouds: .ply, .pcd, .npy ((N, 3) array), .npz (member points); a file that "
        "cannot be scored is reported and the others still are",
    )
    sc.add_argument(
        "--out", required=True, help="output folder: <name>-scored.ply, <name>.json per file"
    )
    sc.add_argument(
        "--model",
        "--checkpoint",
        dest="model",
        default=None,
        help="checkpoint (default: the shipped model; --checkpoint is the old name)",
    )
    sc.add_argument(
        "--sensor",
        type=float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="scanner position in the cloud's frame, metres (default: a PCD's VIEWPOINT, else "
        "the origin, a sensor frame)",
    )
    sc.add_argument(
        "--drop-nonfinite",
        action="store_true",
        help="remove points with NaN or infinite coordinates (an organised cloud's missing "
        "returns) instead of refusing the cloud; the summary counts them",
    )
    sc.add_argument(
        "--chunk-points",
        type=int,
        default=CHUNK_POINTS,
        help="clouds with more points are scored in spatial chunks of at most this many",
    )
    _resamples_argument(sc)
    _device_argument(sc)

    args = parser.parse_args(argv)
    try:
        if args.command == "train":
            from detector.train import train as train_detector

            if args.threads:
                import torch

                torch.set_num_threads(args.threads)
            model, config = _training(args, base_width=args.base_width, learning_rate=args.lr)
            print(f"best model: {train_detector(args.data, args.out, model, config)}")
        elif args.command == "train-classifier":
            import torch

            import detector
            from detector.parallel import from_args
            from detector.train_classifier import train_classifier

            torch.set_num_threads(args.threads)
            config = ClassifierTrainConfig(
                epochs=args.epochs, seed=args.seed, head=ShapeHeadConfig(members=args.members)
            )
            base = detector.load(args.model, "cpu")
            path = train_classifier(
                base, args.data, args.out, config, progress=True, parallel=from_args(args)
            )
            print(f"wrote {path}")
        elif args.command == "train-raster":
            from detector.train_raster import train_raster

            config = RasterTrainConfig(
                steps=args.steps,
                width=args.width,
                seed=args.seed,
                threads=args.threads,
                eval_every=args.eval_every,
                pos_weight=args.pos_weight,
                separable=args.separable,
                separable_first=args.separable_first,
                device=args.device,
            )
            print(f"wrote {train_raster(args.data, args.out, config)}")
        elif args.command == "calibrate" and _is_raster(args.model):
            from detector.train_raster import calibrate_raster_checkpoint

            if args.head_from is not None:
                raise ValueError("--head-from: a raster scorer has no shape head")
            raster = calibrate_raster_checkpoint(
                args.model, args.data, args.out, args.fpr, args.device
            )
            record = raster.metadata["threshold_calibration"]
            print(
                f"logit scaling {record['logit_scaling']['scale']:.4f} x + "
                f"{record['logit_scaling']['bias']:.4f} from {record['n_returns']:,} returns, "
                f"threshold {raster.threshold:.4f} ({args.fpr:.0%} of {record['n_normal']} "
                f"normal segments of {args.data}); wrote {args.out}; its map settings are the "
                "previous ones: choose them again (experiments/map_calibration.py)"
            )
        elif args.command == "calibrate":
            from detector.calibrate import calibrate_checkpoint

            done = calibrate_checkpoint(
                args.model, args.data, args.out, args.fpr, args.head_from, args.device
            )
            calibration = done.metadata["threshold_calibration"]
            print(
                f"default threshold {calibration['previous_default']:.4f} -> {done.threshold:.4f} "
                f"({args.fpr:.0%} of {calibration['normal_clouds']} normal segments of "
                f"{args.data}); wrote {args.out}"
            )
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
            from detector.dataset import Dataset
            from detector.evaluate import evaluate, write_report

            chunks = (args.chunk_points, args.chunk_extent) if args.chunk_points > 0 else None
            result = evaluate(_eval_detector(args.model, args), Dataset(args.data), chunks=chunks)
            report = write_report(result, args.out)
            print(report.read_text())
        elif args.command == "score":
            from detector.score_files import score_files

            scored = score_files(
                _scoring_detector(args.model, args),
                args.scan,
                args.out,
                tuple(args.sensor) if args.sensor else None,
                args.chunk_points,
                args.drop_nonfinite,
            )
            for summary in scored.summaries:
                if len(args.scan) == 1:
                    print(json.dumps(summary, indent=2))
                flag = "flagged" if summary["flagged"] else "not flagged"
                print(f"{summary['scan']}: score {summary['score']:.3f}, {flag}")
            for error in scored.errors:
                print(f"error: {error}", file=sys.stderr)
            if scored.errors:
                return 2
            print(f"wrote {len(scored.summaries)} scored cloud(s) to {args.out}")
        else:
            from detector.bench import run, run_raster

            model = _eval_detector(args.model, args)
            lines = (
                run_raster(model, args.points)
                if isinstance(model, RasterDetector)
                else run(model, args.points)
            )
            for line in lines:
                print(line)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


def _training_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``train`` and ``sweep``: the data, the base model and training."""
    parser.add_argument("--data", required=True, help="dataset folder (inspect-clouds format)")
    t, m = TrainConfig, MODEL
    parser.add_argument("--epochs", type=int, default=t.epochs, help="passes over the records")
    parser.add_argument("--batch-size", type=int, default=t.batch_size, help="clouds a step")
    parser.add_argument("--patience", type=int, default=t.patience, help="early-stopping patience")
    parser.add_argument(
        "--max-minutes",
        type=float,
        default=t.max_minutes,
        help="stop after this much wall time (the epoch in progress finishes)",
    )
    parser.add_argument(
        "--val-fraction",
        type=float,
        default=t.val_fraction,
        help="the last share of the records (whole stations) that validates",
    )
    parser.add_argument(
        "--points", type=int, default=m.scoring.n_points, help="points per cloud for patches"
    )
    parser.add_argument(
        "--classifier-points",
        type=int,
        default=m.classifier.n_points,
        help="points per cloud for the classifier",
    )
    parser.add_argument(
        "--top-k",
        type=int,
        default=m.scoring.top_k,
        help="highest point scores averaged into a cloud's score",
    )
    parser.add_argument(
        "--chunk-points",
        type=int,
        default=t.chunk_points,
        help="train on the scoring chunks of at most this many returns (0: whole segments)",
    )
    parser.add_argument("--chunk-extent", type=float, default=t.chunk_extent, help="metres")
    parser.add_argument(
        "--init",
        default=t.init,
        help="fine-tune: start from this checkpoint's damage networks (its model settings)",
    )
    parser.add_argument(
        "--seed", type=int, default=t.seed, help="initialisation, batches and augmentation"
    )
    _device_argument(parser)


def _is_raster(path: str | None) -> bool:
    import detector

    return path is not None and detector.checkpoint_kind(path) == "raster"


def _scoring_detector(path: str | None, args: argparse.Namespace) -> Detector:
    """The detector at ``path`` (None: the shipped one) on ``--device`` with ``--resamples``."""
    if _is_raster(path):
        raise ValueError(
            f"{path} is a raster scorer: `python -m detector eval`, `bench` and `calibrate` "
            f"take it; `{args.command}` takes a PointNet detector checkpoint"
        )
    return _pointnet_detector(path, args)


def _pointnet_detector(path: str | None, args: argparse.Namespace) -> Detector:
    import detector

    return detector.load(path, args.device).with_scoring(resamples=args.resamples)


def _eval_detector(path: str | None, args: argparse.Namespace) -> Detector | RasterDetector:
    """``eval``'s and ``bench``'s model: a raster scorer where ``path`` holds one
    (``--resamples`` must then be 1), else the detector on ``--device`` with ``--resamples``."""
    import detector

    if not _is_raster(path):
        return _pointnet_detector(path, args)
    if args.resamples != 1:
        raise ValueError(f"--resamples is {args.resamples}; a raster scorer takes only 1")
    return detector.load_raster(path, args.device)


def _resamples_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--resamples",
        type=int,
        default=1,
        help="score every cloud from this many shifted resamples (point scores averaged, the "
        "highest cloud score kept): better localisation at this many times the cost; the "
        "calibrated threshold is for 1",
    )


def _device_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--device",
        choices=DEVICES,
        default=DEFAULT_DEVICE,
        help="auto: CUDA where torch sees a GPU, else CPU",
    )


def _training(
    args: argparse.Namespace,
    base_width: int = MODEL.classifier.base_width,
    learning_rate: float = TrainConfig.learning_rate,
):
    """The (ModelConfig, TrainConfig) of :func:`_training_arguments` options."""
    from detector.scoring import ScoringConfig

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
        val_fraction=args.val_fraction,
        seed=args.seed,
        device=args.device,
        chunk_points=args.chunk_points,
        chunk_extent=args.chunk_extent,
        init=args.init,
    )
    return model, config


if __name__ == "__main__":
    sys.exit(main())
