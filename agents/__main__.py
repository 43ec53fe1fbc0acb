"""Command line: ``python -m agents COMMAND`` (``python -m agents COMMAND --help`` gives a
command's options)."""

from __future__ import annotations

import argparse
import json
import sys

from agents.rl_config import TrainConfig
from agents.survey import SurveyConfig
from detector.cli import CommandParser
from detector.parallel import add_ray_arguments, from_args
from inspect_env.env.config import InspectStationConfig
from inspect_env.env.detectors import DETECTOR_CHOICES
from inspect_env.lidar import LidarConfig


def _sites(text: str) -> int | tuple[int, int]:
    """``"3"`` -> 3, ``"1-4"`` -> (1, 4)."""
    try:
        if "-" in text:
            lo, hi = text.split("-", 1)
            return int(lo), int(hi)
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"sites per episode as N or LO-HI (e.g. 3 or 1-4), got {text!r}"
        ) from None


def _sites_text(sites: int | tuple[int, int]) -> str:
    """The ``--sites`` text of a sites setting (argparse parses a text default with
    :func:`_sites`): 3 -> ``"3"``, (1, 4) -> ``"1-4"``."""
    return f"{sites[0]}-{sites[1]}" if isinstance(sites, tuple) else str(sites)


def _env_options(text: str) -> dict:
    try:
        options = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"--env must be a JSON object: {err}") from None
    if not isinstance(options, dict):
        raise argparse.ArgumentTypeError(f"--env must be a JSON object, got {text!r}")
    return options


def main(argv: list[str] | None = None) -> int:
    parser = CommandParser(prog="python -m agents", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sv = sub.add_parser("survey", help="survey a station with one policy; write a report")
    s = SurveyConfig
    sv.add_argument(
        "--policy",
        default=s.policy,
        help="random, sweep, greedy, confirm, infogain, infogain-standoff, ppo, a .zip, or "
        "module:Class (your own planner)",
    )
    sv.add_argument("--station", default=s.station, help="shipped name, JSON path or 'random'")
    sv.add_argument("--seed", type=int, default=s.seed, help="reset seed: the damage draw")
    sv.add_argument("--out", default=s.out, help="output folder")
    sv.add_argument("--detector", default=s.detector, help=DETECTOR_CHOICES)
    sv.add_argument("--tier", default=s.damage_tier, help="damage tier: easy, medium or hard")
    sv.add_argument(
        "--sites", type=_sites, default=_sites_text(s.damage_sites), help="damage sites: N or LO-HI"
    )
    sv.add_argument(
        "--budget",
        type=int,
        default=s.scan_budget,
        help="scans: the default surveys the whole station; the benchmark's budget is "
        f"{InspectStationConfig.scan_budget} (default: {s.scan_budget})",
    )
    sv.add_argument("--no-video", action="store_true", help="skip replay.mp4")

    tr = sub.add_parser("train", help="train a stable-baselines3 policy (resumes)")
    tr.add_argument("--algo", default=TrainConfig.algo, help="ppo or dqn")
    tr.add_argument("--seed", type=int, default=TrainConfig.seed, help="training seed")
    tr.add_argument(
        "--out", default=TrainConfig.out, help="run folder (resumes from its checkpoints)"
    )
    tr.add_argument("--fresh", action="store_true", help="ignore existing checkpoints")
    tr.add_argument(
        "--learning-rate", type=float, default=TrainConfig.learning_rate, help="optimiser step"
    )
    tr.add_argument(
        "--gamma",
        type=float,
        default=TrainConfig.gamma,
        help="discount: below the default, finds early in the budget weigh more",
    )
    tr.add_argument(
        "--bc-planner",
        default=TrainConfig.bc_planner,
        help="PPO warm start: clone this scripted planner first (e.g. infogain-standoff)",
    )
    tr.add_argument(
        "--bc-episodes", type=int, default=TrainConfig.bc_episodes, help="planner episodes cloned"
    )
    tr.add_argument(
        "--bc-epochs", type=int, default=TrainConfig.bc_epochs, help="cloning passes over them"
    )
    tr.add_argument(
        "--prior-scale",
        type=float,
        default=TrainConfig.prior_scale,
        help="PPO residual on the infogain planner: its utility x this added to the logits",
    )
    tr.add_argument(
        "--prior-planner",
        type=json.loads,
        default={},
        help="JSON: the residual's infogain settings (default: infogain's, recorded in the file)",
    )
    _training_arguments(tr, n_envs=TrainConfig.n_envs)

    sw = sub.add_parser("sweep", help="PPO seeds x search space on Ray Tune, ASHA (resumes)")
    sw.add_argument("--out", default="runs/ppo-sweep", help="sweep folder: best.json, tune/")
    sw.add_argument("--seeds", type=int, default=2, help="seeds 0 .. N-1, each with every draw")
    sw.add_argument("--trials", type=int, default=4, help="draws from the search space")
    sw.add_argument("--grace-evals", type=int, default=2, help="evaluations before ASHA may stop")
    _training_arguments(sw, n_envs=1)
    add_ray_arguments(sw)

    from agents.bench_parallel import BenchConfig

    bp = sub.add_parser("bench-parallel", help="capture and evaluate: serial vs Ray workers")
    bp.add_argument("--stations", type=int, default=BenchConfig.stations, help="capture stations")
    bp.add_argument("--scans", type=int, default=BenchConfig.scans, help="scans per station")
    bp.add_argument("--episodes", type=int, default=BenchConfig.episodes, help="per policy")
    bp.add_argument("--workers", type=int, default=BenchConfig.workers, help="Ray workers")

    ev = sub.add_parser("evaluate", help="compare policies on the same stations and seeds")
    ev.add_argument(
        "--policies",
        default="random,sweep,greedy,confirm,infogain,ppo",
        help="comma-separated: the names of survey's --policy, .zip files or module:Class",
    )
    ev.add_argument("--episodes", type=int, default=20, help="per policy")
    ev.add_argument(
        "--stations",
        default="held-out",
        help="held-out (the reported comparison), validation or validation-wide (4 or 20 layouts, "
        "for tuning), or an env station",
    )
    env = InspectStationConfig
    ev.add_argument("--detector", default=env.detector, help=DETECTOR_CHOICES)
    ev.add_argument("--tier", default=env.damage_tier, help="damage tier: easy, medium or hard")
    ev.add_argument(
        "--sites",
        type=_sites,
        default=_sites_text(env.damage_sites),
        help="damage sites: N or LO-HI",
    )
    ev.add_argument(
        "--budget",
        type=int,
        default=env.scan_budget,
        help="scans an episode (the library's size with random: every view once)",
    )
    ev.add_argument(
        "--finding",
        default="map",
        help="finding rules to compare, comma-separated: map (v1's default), segment (v0's)",
    )
    ev.add_argument(
        "--seed", type=int, default=0, help="episode plan: the same seed, the same episodes"
    )
    ev.add_argument(
        "--out", default="runs/compare", help="comparison.md, comparison.json, curves.png"
    )
    add_ray_arguments(ev)
    ev.add_argument(
        "--env",
        type=_env_options,
        default={},
        help='more InspectStation-v1 options, JSON: \'{"lidar": {"rows": 64, "cols": 64}}\'',
    )

    sr = sub.add_parser("site-returns", help="most returns one library scan puts on each site")
    sr.add_argument("--stations", default="gateway-mock", help="held-out, validation or a station")
    sr.add_argument("--episodes", type=int, default=6, help="damage draws")
    sr.add_argument("--viewpoints", type=int, default=env.n_viewpoints, help="library viewpoints")
    sr.add_argument(
        "--standoffs",
        default=",".join(str(d) for d in env.viewpoint_standoffs),
        help="library stand-offs, m",
    )
    sr.add_argument("--raster", type=int, default=LidarConfig.rows, help="LiDAR rows = cols")

    args = parser.parse_args(argv)
    try:
        if args.command == "survey":
            from agents.survey import survey

            report = survey(
                SurveyConfig(
                    policy=args.policy,
                    station=args.station,
                    seed=args.seed,
                    out=args.out,
                    detector=args.detector,
                    damage_tier=args.tier,
                    damage_sites=args.sites,
                    scan_budget=args.budget,
                    video=not args.no_video,
                )
            )
            print(json.dumps(report["summary"], indent=2))
            print(f"report: {args.out}/report.md")
        elif args.command == "train":
            from agents.rl import train

            config = _train_config(
                args,
                algo=args.algo,
                seed=args.seed,
                out=args.out,
                resume=not args.fresh,
                learning_rate=args.learning_rate,
                gamma=args.gamma,
                bc_planner=args.bc_planner,
                bc_episodes=args.bc_episodes,
                bc_epochs=args.bc_epochs,
                prior_scale=args.prior_scale,
                prior_planner=args.prior_planner,
            )
            print(f"model: {train(config)}")
        elif args.command == "sweep":
            from agents.sweep import SweepConfig, sweep

            config = SweepConfig(
                base=_train_config(args),
                out=args.out,
                seeds=args.seeds,
                trials=args.trials,
                grace_evals=args.grace_evals,
            )
            print(json.dumps(sweep(config, from_args(args)), indent=2))
        elif args.command == "bench-parallel":
            from agents.bench_parallel import run

            config = BenchConfig(args.stations, args.scans, args.episodes, args.workers)
            for line in run(config):
                print(line, flush=True)
        elif args.command == "site-returns":
            from agents.site_returns import report as returns_table
            from agents.site_returns import site_returns

            standoffs = tuple(float(x) for x in args.standoffs.split(","))
            best = site_returns(
                args.stations, args.episodes, args.viewpoints, standoffs, args.raster
            )
            print("\n".join(returns_table(best)))
        else:
            from agents.evaluate import evaluate_rules, table, write_results

            policies = [p for p in args.policies.split(",") if p]
            env_kwargs = {
                "detector": args.detector,
                "damage_tier": args.tier,
                "damage_sites": args.sites,
                "scan_budget": args.budget,
                **args.env,
            }
            results = evaluate_rules(
                [r for r in args.finding.split(",") if r],
                policies,
                args.episodes,
                args.stations,
                args.seed,
                env_kwargs,
                parallel=from_args(args),
            )
            print(table(results))
            ran_on = ("workers", "address")  # how it ran is no part of the result
            kept = {k: v for k, v in vars(args).items() if k not in ran_on}
            meta = {"args": kept, "description": _describe(args)}
            write_results(results, args.out, meta)
            print(f"written: {args.out}/comparison.md")
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


def _training_arguments(parser: argparse.ArgumentParser, n_envs: int) -> None:
    """Options shared by ``train`` and ``sweep``: the env and the training schedule."""
    t = TrainConfig
    parser.add_argument("--timesteps", type=int, default=t.timesteps, help="total env steps")
    parser.add_argument("--n-envs", type=int, default=n_envs, help="training envs (subprocesses)")
    parser.add_argument(
        "--station", default=t.station, help="shipped name, JSON or 'random' (procedural)"
    )
    parser.add_argument("--detector", default=t.detector, help=DETECTOR_CHOICES)
    parser.add_argument("--arch", default=t.arch, help="viewpoint (shared scorer) or mlp")
    parser.add_argument(
        "--eval-freq", type=int, default=t.eval_freq, help="env steps between evaluations"
    )
    parser.add_argument(
        "--checkpoint-freq",
        type=int,
        default=t.checkpoint_freq,
        help="env steps between checkpoints",
    )
    parser.add_argument(
        "--pool-size",
        type=int,
        default=t.pool_size,
        help="procedural training stations (0: a new station at every reset)",
    )
    parser.add_argument("--env", type=_env_options, default={}, help="more env options, JSON")


def _train_config(args, **fields):
    """The :class:`agents.rl.TrainConfig` of :func:`_training_arguments` options (+ fields)."""
    return TrainConfig(
        timesteps=args.timesteps,
        n_envs=args.n_envs,
        station=args.station,
        detector=args.detector,
        arch=args.arch,
        eval_freq=args.eval_freq,
        checkpoint_freq=args.checkpoint_freq,
        pool_size=args.pool_size,
        env_kwargs=args.env,
        **fields,
    )


def _describe(args) -> str:
    sites = "-".join(map(str, args.sites)) if isinstance(args.sites, tuple) else args.sites
    command = (
        f"python -m agents evaluate --policies {args.policies} --episodes {args.episodes} "
        f"--stations {args.stations} --detector {args.detector} --tier {args.tier} "
        f"--sites {sites} --budget {args.budget} --seed {args.seed}"
    )
    if args.finding != "map":
        command += f" --finding {args.finding}"
    if args.env:
        command += f" --env '{json.dumps(args.env)}'"
    return (
        f"{args.episodes} episode{'s' * (args.episodes != 1)} per policy on `{args.stations}` "
        f"stations, detector "
        f"`{args.detector}`, {args.tier} damage, {sites} sites, budget {args.budget} scans, "
        f"seed {args.seed}: `{command}`"
    )


if __name__ == "__main__":
    sys.exit(main())
