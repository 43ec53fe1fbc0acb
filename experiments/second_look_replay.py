"""Choose the second look's rule on the validation stations (never the held-out ones).

``record``: run a planner with the shipped detector on the validation stations of
``experiments/map_calibration.py`` (4 layouts, reset seeds from 2,000,100) and, after every
scan, rescore the map's strongest clusters and every reported detection with a checkpoint
(``env.unwrapped.rescore(..., model=...)``); the rows go to ``runs/second_look/NAME.npz``::

    python experiments/second_look_replay.py record --model assets/detector/fused.pt --episodes 24

``replay``: count sites found and false alarms an episode when a reported detection counts
only from the first scan its score reaches the hold-back threshold, and (``--promote``) an
unreported cluster counts once its score reaches the promotion threshold. The episodes are
not replayed through the env: a policy that reads detections, or one that stops when every
site is found, would have acted differently, so the env's figures (``python -m agents evaluate
--env '{"second_look": "fused"}'``) are the ones to report::

    python experiments/second_look_replay.py replay --name fused --hold 0.3,0.4,0.5 --promote 0.8
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from agents.policies import make_policy
from agents.pool import start_tuning_episode, tuning_pool
from inspect_env.env.task import match_detections

FOLDER = Path("runs/second_look")
FIELDS = ("episode", "scan", "id", "reported", "component", "score", "site")


def record(model_path: str, policy_name: str, episodes: int, name: str, candidates: int) -> Path:
    """Rows (one per cluster and scan) of ``FIELDS`` plus centres and per-episode sites."""
    import detector

    model = detector.load(model_path, "cpu")
    env = tuning_pool(detector="pointnet", scan_budget=20)
    rows, centres, sites = [], [], []
    for i in range(episodes):
        policy = make_policy(policy_name)
        obs = start_tuning_episode(env, policy, i)
        u: Any = env.unwrapped
        site_centres = np.array([s.center_world for s in u.station.sites]).reshape(-1, 3)
        radii = [s.radius for s in u.station.sites]
        sites.append(len(radii))
        done, scan = False, 0
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            policy.observe(obs, info)
            done, scan = terminated or truncated, scan + 1
            unreported = [c for c in u.evidence_map.candidates(candidates) if c.id < 0]
            looked = list(u.evidence_map.detections) + unreported
            reported = {d.id for d in u.evidence_map.detections}
            at = np.array([d.center_world for d in looked]).reshape(-1, 3)
            matched = match_detections(at, site_centres, radii, u.config.evidence.match_tolerance)
            for cluster, site in zip(looked, matched, strict=True):
                try:
                    score = u.rescore(cluster.center_world, cluster.component_id, 0.3, model).score
                except ValueError:  # fewer returns around it than the detector needs
                    score = np.nan
                rows.append(
                    (i, scan, cluster.id, cluster.id in reported, cluster.component_id, score, site)
                )
                centres.append(cluster.center_world)
        print(f"episode {i}: {len(radii)} sites, {scan} scans")
    env.close()
    FOLDER.mkdir(parents=True, exist_ok=True)
    out = FOLDER / f"{name}.npz"
    table = np.array(rows, dtype=float).reshape(-1, len(FIELDS))
    np.savez(out, rows=table, centres=np.array(centres).reshape(-1, 3), sites=np.array(sites))
    return out


def replay(
    path: Path, hold: float, promote: float | None, link: float = 0.12
) -> tuple[float, float]:
    """(recall, false alarms an episode) under the rule (see the module docstring)."""
    data = np.load(path)
    rows, centres, sites = data["rows"], data["centres"], data["sites"]
    col = {name: j for j, name in enumerate(FIELDS)}
    found: set[tuple[int, int]] = set()
    false_alarms = 0
    for episode in range(len(sites)):
        judged: set[int] = set()
        false_places: list[tuple[int, np.ndarray]] = []
        for k in np.flatnonzero(rows[:, col["episode"]] == episode):
            row, score = rows[k], rows[k, col["score"]]
            looked = np.isnan(score)  # nothing to look at: as the map says
            if row[col["reported"]]:
                if not (looked or score >= hold):
                    continue
            elif promote is None or looked or score < promote:
                continue
            site, component = int(row[col["site"]]), int(row[col["component"]])
            if site >= 0:
                found.add((episode, site))
                continue
            ident = int(row[col["id"]])
            if ident >= 0 and ident in judged:
                continue
            near = any(
                c == component and np.linalg.norm(p - centres[k]) < link for c, p in false_places
            )
            if ident < 0 and near:
                continue
            judged.add(ident)
            false_places.append((component, centres[k]))
            false_alarms += 1
    return len(found) / int(sites.sum()), false_alarms / len(sites)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record")
    rec.add_argument("--model", default="assets/detector/fused.pt")
    rec.add_argument("--policy", default="infogain")
    rec.add_argument("--episodes", type=int, default=24)
    rec.add_argument("--candidates", type=int, default=8)
    rec.add_argument("--name", default="fused")
    rep = sub.add_parser("replay")
    rep.add_argument("--name", default="fused")
    rep.add_argument("--hold", default="0,0.3,0.4,0.5,0.6", help="comma-separated thresholds")
    rep.add_argument("--promote", default="off", help="comma-separated thresholds, or off")
    args = parser.parse_args()
    if args.command == "record":
        print(record(args.model, args.policy, args.episodes, args.name, args.candidates))
        return
    promotes = [None if p == "off" else float(p) for p in args.promote.split(",")]
    print("hold promote | recall  false_alarms/ep")
    for promote in promotes:
        for hold in (float(h) for h in args.hold.split(",")):
            recall, false_alarms = replay(FOLDER / f"{args.name}.npz", hold, promote)
            shown = "off" if promote is None else f"{promote:.2f}"
            print(f"{hold:4.2f} {shown:>7} | {recall:.3f}  {false_alarms:.2f}")


if __name__ == "__main__":
    main()
