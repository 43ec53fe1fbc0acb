"""Command line: ``python -m inspect_env COMMAND`` (the commands are listed below; ``python -m
inspect_env COMMAND --help`` gives a command's options)."""

from __future__ import annotations

import json
import sys

import numpy as np

from detector.cli import CommandParser
from detector.device import DEFAULT_DEVICE, DEVICES
from detector.parallel import add_ray_arguments, from_args
from inspect_env.baselines import BaselineConfig
from inspect_env.captures import CaptureConfig
from inspect_env.env.config import InspectStationConfig
from inspect_env.env.detectors import DETECTOR_CHOICES


def main(argv: list[str] | None = None) -> int:
    parser = CommandParser(prog="python -m inspect_env", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    bench = sub.add_parser("bench", help="print LiDAR and station-build benchmark figures")
    bench.add_argument("--repeats", type=int, default=50, help="timed calls per figure")

    soak = sub.add_parser("soak", help="resident memory over a long run of the env")
    soak.add_argument("--steps", type=int, default=10_000, help="env steps in all")
    soak.add_argument("--warmup", type=int, default=500, help="steps before the first figure")
    soak.add_argument("--detector", default="oracle", help=DETECTOR_CHOICES)

    bench_env = sub.add_parser("bench-env", help="print InspectStation-v1 benchmark figures")
    bench_env.add_argument("--steps", type=int, default=2000, help="steps per timing")
    bench_env.add_argument("--resets", type=int, default=30, help="resets per timing")
    bench_env.add_argument("--random-resets", type=int, default=3, help="station='random' resets")
    bench_env.add_argument(
        "--learned",
        default="pointnet,raster",
        help="learned detectors to time, comma-separated (pointnet, raster), or 'none'",
    )

    record = sub.add_parser("record", help="run an InspectStation-v1 episode and record it")
    record.add_argument("--out", default="runs/episodes", help="folder for episode-NNNN.npz")
    record.add_argument("--seed", type=int, default=0, help="reset seed")
    record.add_argument("--detector", default="oracle", help=DETECTOR_CHOICES)
    env = InspectStationConfig
    record.add_argument(
        "--station", default=env.station, help="shipped name, JSON path or 'random'"
    )
    record.add_argument("--action-mode", default=env.action_mode, help="viewpoint or joint")
    record.add_argument("--budget", type=int, default=env.scan_budget, help="scan budget")

    replay = sub.add_parser("replay", help="re-render a recorded episode to MP4 or GIF")
    replay.add_argument("episode", help="an episode .npz file (see `record`)")
    replay.add_argument("--out", default="replay.mp4", help="output .mp4 or .gif")
    replay.add_argument("--fps", type=int, default=20, help="frames per second")
    replay.add_argument("--speedup", type=float, default=20.0, help="x real time for moves")
    replay.add_argument("--width", type=int, default=None, help="pixels (default: the episode's)")
    replay.add_argument("--height", type=int, default=None, help="pixels (default: the episode's)")

    cap = sub.add_parser("capture", help="LiDAR segments of random stations (detector dataset)")
    c = CaptureConfig
    cap.add_argument("--stations", type=int, default=c.stations, help="procedural stations")
    cap.add_argument("--scans", type=int, default=c.scans_per_station, help="scans per station")
    cap.add_argument("--tiers", default=",".join(c.tiers), help="comma-separated damage tiers")
    cap.add_argument(
        "--seed", type=int, default=c.seed, help="capture seed: station j from [seed, j]"
    )
    cap.add_argument("--out", required=True, help="dataset folder (resumes if it exists)")
    add_ray_arguments(cap)

    defaults = BaselineConfig()
    base = sub.add_parser(
        "baselines", help="learned detector beside the CAD and Z-score baselines, pose error"
    )
    base.add_argument("--out", required=True, help="folder for baselines.md and baselines.json")
    base.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    base.add_argument("--stations", type=int, default=defaults.stations, help="procedural stations")
    base.add_argument(
        "--scans", type=int, default=defaults.scans_per_station, help="scans per station"
    )
    base.add_argument("--seed", type=int, default=defaults.seed, help="capture seed")
    base.add_argument(
        "--pose-error-position", type=float, default=defaults.pose_error_position, help="m"
    )
    base.add_argument(
        "--pose-error-angle", type=float, default=defaults.pose_error_angle, help="rad"
    )
    base.add_argument(
        "--device", choices=DEVICES, default=DEFAULT_DEVICE, help="where the learned detector runs"
    )
    base.add_argument("--threads", type=int, default=None, help="torch CPU threads")

    layouts = sub.add_parser("layouts", help="list shipped layouts, or write a random one")
    layouts.add_argument(
        "--random-seed",
        type=int,
        default=None,
        help="write a procedural layout for this seed to stdout as JSON",
    )

    card = sub.add_parser("env-card", help="regenerate the env card's arguments tables")
    card.add_argument("--page", default=None, help="the env card (default: docs/environment.md)")
    card.add_argument("--check", action="store_true", help="only check; exit 1 if out of date")

    args = parser.parse_args(argv)
    try:
        if args.command == "bench":
            from inspect_env.bench import run

            for line in run(args.repeats):
                print(line)
        elif args.command == "soak":
            from inspect_env.env.soak import run as run_soak

            for line in run_soak(args.steps, args.warmup, args.detector):
                print(line, flush=True)
        elif args.command == "bench-env":
            from inspect_env.env.bench import run as run_env_bench

            learned = [] if args.learned == "none" else args.learned.split(",")
            for line in run_env_bench(args.steps, args.resets, args.random_resets, learned):
                print(line, flush=True)
        elif args.command == "record":
            from inspect_env.env.replay import record_random_episode

            path = record_random_episode(
                args.out, args.seed, args.detector, args.station, args.action_mode, args.budget
            )
            print(f"wrote {path}")
        elif args.command == "replay":
            from inspect_env.env.replay import load_episode, render_episode

            episode = load_episode(args.episode)
            out = render_episode(
                episode, args.out, args.fps, args.speedup, width=args.width, height=args.height
            )
            print(f"wrote {out} ({len(episode)} steps)")
        elif args.command == "capture":
            from inspect_env.captures import capture

            config = CaptureConfig(
                stations=args.stations,
                scans_per_station=args.scans,
                tiers=tuple(args.tiers.split(",")),
                seed=args.seed,
            )
            dataset = capture(args.out, config, parallel=from_args(args))
            print(f"{len(dataset)} segments ({int(dataset.damaged.sum())} damaged) in {args.out}")
        elif args.command == "baselines":
            import detector
            from inspect_env.baselines import run as run_baselines

            if args.threads:
                import torch

                torch.set_num_threads(args.threads)
            baselines = BaselineConfig(
                stations=args.stations,
                scans_per_station=args.scans,
                seed=args.seed,
                pose_error_position=args.pose_error_position,
                pose_error_angle=args.pose_error_angle,
            )
            print(run_baselines(detector.load(args.model, args.device), baselines, args.out))
        elif args.command == "env-card":
            from inspect_env.env.card import PAGE, update_page

            page = args.page or PAGE
            current = update_page(page, check=args.check)
            if args.check and not current:
                print(f"{page} is out of date: run python -m inspect_env env-card", file=sys.stderr)
                return 1
            print(f"{page}: {'up to date' if current else 'tables rewritten'}")
        else:
            from inspect_env import random_layout, shipped_layouts

            if args.random_seed is None:
                print("\n".join(shipped_layouts()))
            else:
                layout = random_layout(np.random.default_rng(args.random_seed))
                print(json.dumps(layout.to_dict(), indent=2))
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
