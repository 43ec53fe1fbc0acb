"""Does a second look at the fused cloud separate true candidates from false ones better than
the map's own evidence? ``--rescorer`` adds checkpoints that rescore the same clouds (the map
stays the shipped detector's). Measured on the validation stations (never the held-out ones)::

    python experiments/rescoring.py --episodes 12 [--rescorer CKPT ...]

Runs ``greedy`` for 20 scans per episode on the validation stations with the shipped detector,
then takes the evidence map's strongest clusters (reported or not) and scores each one's fused
cloud (:meth:`InspectStationEnv.rescore`, 0.3 m around its centre). A cluster is true when its
centre lies on a site (the env's matching rule). Prints the AUROC of the map evidence and of
the rescored cloud score over all clusters, and the number of true and false clusters.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from agents.policies import GreedyPolicy
from agents.pool import start_tuning_episode, tuning_pool
from detector.metrics import auroc
from inspect_env.env.task import match_detections


def run(
    episodes: int, radius: float, candidates: int, rescorers: tuple[str, ...] = ()
) -> dict[str, np.ndarray]:
    import detector

    models = {"shipped": None} | {path: detector.load(path, "cpu") for path in rescorers}
    env = tuning_pool(detector="pointnet", scan_budget=20)
    policy = GreedyPolicy()
    evidence, truth = [], []
    rescored: dict[str, list[float]] = {name: [] for name in models}
    for i in range(episodes):
        obs = start_tuning_episode(env, policy, i)
        u: Any = env.unwrapped
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            policy.observe(obs, info)
            done = terminated or truncated
        clusters = u.evidence_map.candidates(candidates)
        sites = u.station.sites
        centers = np.array([c.center_world for c in clusters]).reshape(-1, 3)
        site_centers = np.array([s.center_world for s in sites]).reshape(-1, 3)
        radii = [s.radius for s in sites]
        matched = match_detections(centers, site_centers, radii, u.config.evidence.match_tolerance)
        for cluster, site in zip(clusters, matched, strict=True):
            try:
                scores = {
                    name: u.rescore(cluster.center_world, cluster.component_id, radius, model)
                    for name, model in models.items()
                }
            except ValueError:  # too few returns around it
                continue
            evidence.append(cluster.evidence)
            for name, score in scores.items():
                rescored[name].append(score.score)
            truth.append(site >= 0)
        print(f"episode {i}: {len(clusters)} clusters, {int((matched >= 0).sum())} true")
    env.close()
    return {
        "evidence": np.array(evidence),
        "true": np.array(truth),
        **{f"rescored {name}": np.array(v) for name, v in rescored.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--radius", type=float, default=0.3)
    parser.add_argument("--candidates", type=int, default=16)
    parser.add_argument("--rescorer", action="append", default=[], help="checkpoint (repeat)")
    args = parser.parse_args()
    r = run(args.episodes, args.radius, args.candidates, tuple(args.rescorer))
    true = r["true"]
    print(f"{int(true.sum())} true and {int((~true).sum())} false clusters")
    if true.any() and not true.all():
        print(f"AUROC map evidence {auroc(r['evidence'], true):.3f}")
        for key in (k for k in r if k.startswith("rescored")):
            print(f"AUROC {key} fused cloud {auroc(r[key], true):.3f}")


if __name__ == "__main__":
    main()
