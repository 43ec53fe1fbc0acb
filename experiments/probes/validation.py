"""Probes on the validation stations (seeds 2,000,000-2,000,003) that the README and notes quote.

``segments``: run ``greedy`` with a detector and, for every scored segment that carries returns
on a damage site, bin it by the most returns it holds on one site and print how often the
detector flagged it (why the learned detector finds fewer sites than the oracle)::

    python -m experiments.probes.validation segments --episodes 16

``confirm``: recall and false alarms of ``greedy`` and of ``confirm`` at several suspicion
levels (``ConfirmPolicy.suspect_fraction``)::

    python -m experiments.probes.validation confirm --episodes 32 --fractions 0.3,0.45,0.6,0.8

Episode ``i`` runs on validation layout ``i % 4`` with reset seed ``2,000,100 + i``, away from
the seeds training evaluates on. Never the held-out stations: these probes choose settings.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np
import torch

from agents.episode import run_episode
from agents.metrics import episode_metrics
from agents.policies import ConfirmPolicy, GreedyPolicy
from agents.policies.base import segment_flagged
from agents.pool import (
    TUNING_SEED,
    StationPool,
    start_tuning_episode,
    tuning_options,
    tuning_pool,
)
from inspect_env.env.detectors import split_segments

BINS = ((1, 10), (10, 30), (30, 100), (100, 300), (300, 10**9))


def segments(env: StationPool, episodes: int) -> None:
    rows = []  # (most returns on one site, flagged)
    policy = GreedyPolicy()
    for i in range(episodes):
        obs = start_tuning_episode(env, policy, i)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            policy.observe(obs, info)
            done = terminated or truncated
            base: Any = env.unwrapped
            scan, names = base.last_scan, base.component_names
            by_component = {names[s.component_id]: s for s in split_segments(scan)}
            for seg in info["segments"]:
                sites = scan.site_id[by_component[seg["component"]].index]
                if (sites >= 0).any():
                    rows.append((np.bincount(sites[sites >= 0]).max(), segment_flagged(seg)))
    most, flagged = np.array(rows).reshape(-1, 2).T
    print(f"{len(most)} scored segments with returns on a site, {episodes} episodes of greedy")
    for lo, hi in BINS:
        keep = (most >= lo) & (most < hi)
        if keep.any():
            label = f"{lo}+" if hi == BINS[-1][1] else f"{lo}-{hi - 1}"
            share = flagged[keep].mean()
            print(f"returns on the site {label}: {keep.sum()} segments, {share:.0%} flagged")


def confirm(env: StationPool, episodes: int, fractions: list[float]) -> None:
    policies = [("greedy", GreedyPolicy)] + [
        (f"confirm {f}", lambda f=f: ConfirmPolicy(suspect_fraction=f)) for f in fractions
    ]
    for name, make in policies:
        metrics = []
        for i in range(episodes):
            record = run_episode(env, make(), TUNING_SEED + i, options=tuning_options(i))
            base: Any = env.unwrapped
            damaged = {s.component for s in base.station.sites}
            metrics.append(episode_metrics(record, damaged))
        recall = np.nanmean([m.recall for m in metrics])
        alarms = np.mean([m.false_alarms for m in metrics])
        reported = np.mean([m.reported_false_alarms for m in metrics])
        print(f"{name}: recall {recall:.3f}, false alarms {alarms:.2f}, reported {reported:.2f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("probe", choices=("segments", "confirm"))
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--detector", default="pointnet")
    parser.add_argument("--fractions", default="0.3,0.45,0.6,0.8", help="confirm: levels")
    parser.add_argument("--budget", type=int, default=20, help="scans per episode")
    parser.add_argument("--layouts", default="runs/layouts", help="cache of the layouts")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    env = tuning_pool(args.layouts, detector=args.detector, scan_budget=args.budget)
    if args.probe == "segments":
        segments(env, args.episodes)
    else:
        confirm(env, args.episodes, [float(f) for f in args.fractions.split(",")])


if __name__ == "__main__":
    main()
