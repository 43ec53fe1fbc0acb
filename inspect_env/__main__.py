"""Command line: ``python -m inspect_env {demo,bench,layouts}``."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m inspect_env", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="scan a damage site of a station; write PLY, PNG, JSON")
    demo.add_argument("--station", default="gateway-mock", help="shipped layout name or JSON path")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--sites", type=int, default=3, help="number of damage sites")
    demo.add_argument("--tier", default="medium", help="damage tier: easy, medium or hard")
    demo.add_argument("--out", default="runs/demo", help="output folder")

    bench = sub.add_parser("bench", help="print LiDAR and station-build benchmark figures")
    bench.add_argument("--repeats", type=int, default=50)

    layouts = sub.add_parser("layouts", help="list shipped layouts, or write a random one")
    layouts.add_argument(
        "--random-seed",
        type=int,
        default=None,
        help="write a procedural layout for this seed to stdout as JSON",
    )

    args = parser.parse_args(argv)
    try:
        if args.command == "demo":
            from inspect_env.demo import run_demo

            summary = run_demo(args.out, args.station, args.seed, args.sites, args.tier)
            print(json.dumps(summary["scan"], indent=2))
            print(f"wrote {', '.join(summary['files'])} to {args.out}")
        elif args.command == "bench":
            from inspect_env.bench import run

            for line in run(args.repeats):
                print(line)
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
