"""Why a planner misses the sites it misses: run it live and follow every site through its episode.

For each damage site (ground truth, read by this experiment only) it records the returns the
episode's scans put on it, the scans that saw it, the first of them, whether the evidence map
ever held an unreported candidate on it (a cluster of positive cells whose centre lies within
the match tolerance of the site) and whether the site was found. It prints the sites by returns
over the episode (as :mod:`experiments.map_site_returns` does for a record) and the missed
sites by what stopped them: never seen, seen without positive evidence, or a candidate never
reported::

    python -m experiments.missed_sites --policy infogain --episodes 24    # validation, 3-5 min

Validation stations only (``--stations`` takes any ``python -m agents evaluate`` choice, but
planner choices are made on validation).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from agents.evaluate import episode_plan, make_eval_env
from agents.policies import make_policy
from experiments.map_site_returns import band_lines

CANDIDATES = 16
"""Map clusters inspected after each scan (the planners' own ``candidates`` default)."""


@dataclass(frozen=True)
class SiteTrace:
    """One site over its episode."""

    seed: int
    site: int
    returns: int
    """Returns all scans put on the site."""
    best_scan: int
    """Most returns one scan put on it."""
    scans: int
    """Scans that put a return on it."""
    first_seen: int
    """First scan (1-based) with a return on it; 0: never seen."""
    first_candidate: int
    """First scan after which an unreported map candidate lay on it; 0: never."""
    candidate_evidence: float
    """Most evidence such a candidate had, nats."""
    found: bool

    @property
    def stopped_by(self) -> str:
        """What kept a missed site from being found (empty for a found one)."""
        if self.found:
            return ""
        if not self.first_seen:
            return "never seen"
        if not self.first_candidate:
            return "seen, no positive evidence"
        return "candidate, not reported"


def trace_sites(
    policy_name: str,
    stations: str = "validation",
    episodes: int = 24,
    seed: int = 0,
    env_kwargs: dict | None = None,
) -> list[SiteTrace]:
    """Run ``policy_name`` on the episodes ``python -m agents evaluate`` would run (the shipped
    detector unless ``env_kwargs`` says otherwise) and trace every site."""
    env = make_eval_env(stations, {"detector": "pointnet", **(env_kwargs or {})})
    policy = make_policy(policy_name)
    traces: list[SiteTrace] = []
    try:
        for reset_seed, layout in episode_plan(stations, episodes, seed):
            options = None if layout is None else {"layout_index": layout}
            traces.extend(_trace_episode(env, policy, reset_seed, options))
    finally:
        env.close()
    return traces


def _trace_episode(env, policy, seed: int, options) -> list[SiteTrace]:
    obs, _ = env.reset(seed=seed, options=options)
    policy.reset(env, seed=seed)
    base = env.unwrapped
    sites = base.station.sites
    n = len(sites)
    reach = np.array([s.radius for s in sites]) + base.config.evidence.match_tolerance
    centres = np.array([s.center_world for s in sites]).reshape(n, 3)
    returns, best, scans = np.zeros(n, int), np.zeros(n, int), np.zeros(n, int)
    first_seen, first_candidate, evidence = np.zeros(n, int), np.zeros(n, int), np.zeros(n)
    done, scan = False, 0
    while not done:
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        policy.observe(obs, info)
        scan += 1
        site_id = base.last_scan.site_id
        counts = np.bincount(site_id[site_id >= 0], minlength=n)[:n]
        returns += counts
        best = np.maximum(best, counts)
        scans += counts > 0
        first_seen[(first_seen == 0) & (counts > 0)] = scan
        for cand in base.evidence_map.candidates(CANDIDATES):
            if cand.id >= 0:
                continue  # reported: found or a false alarm, not a candidate any more
            near = np.linalg.norm(centres - cand.center_world, axis=1) <= reach
            first_candidate[near & (first_candidate == 0)] = scan
            evidence[near] = np.maximum(evidence[near], cand.evidence)
        done = bool(terminated or truncated)
    found = set(base.found_site_ids())
    return [
        SiteTrace(
            seed,
            i,
            int(returns[i]),
            int(best[i]),
            int(scans[i]),
            int(first_seen[i]),
            int(first_candidate[i]),
            float(evidence[i]),
            i in found,
        )
        for i in range(n)
    ]


def report(traces: list[SiteTrace]) -> list[str]:
    """The printable tables: sites by returns, and the missed ones by what stopped them."""
    lines = band_lines(
        np.array([t.returns for t in traces]),
        np.array([t.best_scan for t in traces]),
        np.array([t.found for t in traces]),
    )
    missed = [t for t in traces if not t.found]
    lines.append(f"{len(missed)} missed:")
    for reason in ("never seen", "seen, no positive evidence", "candidate, not reported"):
        mine = [t for t in missed if t.stopped_by == reason]
        if not mine:
            lines.append(f"  {reason}: 0")
            continue
        lines.append(
            f"  {reason}: {len(mine)} (median returns {np.median([t.returns for t in mine]):.0f}, "
            f"median first seen at scan {np.median([t.first_seen for t in mine]):.0f})"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="infogain")
    parser.add_argument("--stations", default="validation")
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--env", type=json.loads, default={}, help="env settings (JSON)")
    parser.add_argument("--out", type=Path, default=None, help="write the traces here (JSON)")
    args = parser.parse_args()
    traces = trace_sites(args.policy, args.stations, args.episodes, args.seed, args.env)
    print("\n".join(report(traces)))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps([asdict(t) for t in traces], indent=1))


if __name__ == "__main__":
    main()
