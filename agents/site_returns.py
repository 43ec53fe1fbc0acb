"""How many returns the best library viewpoint puts on each damage site (the finding rule's cap).

``python -m agents site-returns`` scans each episode's station from every viewpoint of its
library and reports, per site, the most returns any one noise-free scan put on it
(``env.site_best_returns()``), and the fraction of sites that reach 3, 5, 10 and 20 returns: a
site can only be found (``min_site_returns``, 10 by default) if some viewpoint reaches it.
"""

from __future__ import annotations

import numpy as np

from agents.evaluate import episode_plan, make_eval_env

COUNTS: tuple[int, ...] = (3, 5, 10, 20)
"""Return counts whose share of sites the report gives."""


def site_returns(
    stations: str = "gateway-mock",
    episodes: int = 6,
    n_viewpoints: int = 96,
    standoffs: tuple[float, ...] = (2.0, 3.5, 5.0),
    raster: int = 128,
) -> np.ndarray:
    """The most returns one library scan puts on each site, over the episodes of ``stations``.

    Parameters
    ----------
    stations : str
        ``held-out``, ``validation`` or an env ``station`` (as ``python -m agents evaluate``).
    episodes : int
        Damage draws (episodes of :func:`agents.evaluate.episode_plan`, seed 0).
    n_viewpoints, standoffs : int, tuple of float
        The viewpoint library (count; stand-off distances, metres).
    raster : int
        LiDAR rows = cols.

    Returns
    -------
    numpy.ndarray
        ``(sites,)`` int, episode by episode, sites in station order.
    """
    env_kwargs = {
        "detector": "oracle",
        "n_viewpoints": n_viewpoints,
        "viewpoint_standoffs": tuple(standoffs),
        "lidar": {"rows": raster, "cols": raster},
    }
    env = make_eval_env(stations, env_kwargs)
    best: list[int] = []
    try:
        for seed, layout in episode_plan(stations, episodes):
            env.reset(seed=seed, options=None if layout is None else {"layout_index": layout})
            best.extend(env.unwrapped.site_best_returns().tolist())
    finally:
        env.close()
    return np.asarray(best, dtype=int)


def report(most_returns: np.ndarray) -> list[str]:
    """Printable lines: every site's count (sorted), then the share reaching each of COUNTS."""
    lines = [f"{len(most_returns)} sites; most returns per site: {sorted(most_returns.tolist())}"]
    for count in COUNTS:
        share = (most_returns >= count).mean() if len(most_returns) else float("nan")
        lines.append(f"sites with >= {count} returns in some scan: {share:.1%}")
    return lines
