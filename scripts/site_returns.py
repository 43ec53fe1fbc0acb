"""How many returns the best library viewpoint puts on each damage site (the finding rule's cap).

Scans ``gateway-mock`` from every viewpoint of its library for a few damage draws and prints,
per site, the most returns any one noise-free scan put on it (``env.site_best_returns()``),
and the fraction of sites that reach 3, 5, 10 and 20 returns: a site can only be found
(``min_site_returns``, 10 by default) if some viewpoint reaches it. The README's comparison
section quotes it::

    python scripts/site_returns.py
    python scripts/site_returns.py --viewpoints 192
    python scripts/site_returns.py --standoffs 1.5,2.5,3.5 --raster 64
"""

from __future__ import annotations

import argparse

import numpy as np

from inspect_env import InspectStationEnv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6, help="damage draws (reset seeds 0..)")
    parser.add_argument("--viewpoints", type=int, default=96)
    parser.add_argument("--standoffs", default="2.0,3.5,5.0", help="library stand-offs, m")
    parser.add_argument("--raster", type=int, default=128, help="LiDAR rows = cols")
    args = parser.parse_args()
    env = InspectStationEnv(
        detector="oracle",
        n_viewpoints=args.viewpoints,
        viewpoint_standoffs=tuple(float(x) for x in args.standoffs.split(",")),
        lidar={"rows": args.raster, "cols": args.raster},
    )
    best = []
    for seed in range(args.episodes):
        env.reset(seed=seed)
        best.extend(env.site_best_returns().tolist())
    most_returns = np.array(best)
    print(f"{len(most_returns)} sites; most returns per site: {sorted(most_returns.tolist())}")
    for count in (3, 5, 10, 20):
        print(f"sites with >= {count} returns in some scan: {(most_returns >= count).mean():.1%}")


if __name__ == "__main__":
    main()
