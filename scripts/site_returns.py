"""How many returns the best library viewpoint puts on each damage site (the finding rule's cap).

Scans each episode's station from every viewpoint of its library and prints, per site, the
most returns any one noise-free scan put on it (``env.site_best_returns()``), and the fraction
of sites that reach 3, 5, 10 and 20 returns: a site can only be found (``min_site_returns``,
10 by default) if some viewpoint reaches it. The README quotes::

    python scripts/site_returns.py --stations held-out --episodes 30   # the comparison's episodes
    python scripts/site_returns.py                                     # gateway-mock, seeds 0-5
    python scripts/site_returns.py --viewpoints 192 --raster 64
"""

from __future__ import annotations

import argparse

import numpy as np

from agents.evaluate import episode_plan, make_eval_env


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stations", default="gateway-mock", help="held-out or an env station")
    parser.add_argument("--episodes", type=int, default=6, help="damage draws")
    parser.add_argument("--viewpoints", type=int, default=96)
    parser.add_argument("--standoffs", default="2.0,3.5,5.0", help="library stand-offs, m")
    parser.add_argument("--raster", type=int, default=128, help="LiDAR rows = cols")
    args = parser.parse_args()
    env_kwargs = {
        "detector": "oracle",
        "n_viewpoints": args.viewpoints,
        "viewpoint_standoffs": tuple(float(x) for x in args.standoffs.split(",")),
        "lidar": {"rows": args.raster, "cols": args.raster},
    }
    env = make_eval_env(args.stations, env_kwargs)
    best = []
    for seed, layout in episode_plan(args.stations, args.episodes):
        env.reset(seed=seed, options=None if layout is None else {"layout_index": layout})
        best.extend(env.unwrapped.site_best_returns().tolist())
    most_returns = np.array(best)
    print(f"{len(most_returns)} sites; most returns per site: {sorted(most_returns.tolist())}")
    for count in (3, 5, 10, 20):
        print(f"sites with >= {count} returns in some scan: {(most_returns >= count).mean():.1%}")


if __name__ == "__main__":
    main()
