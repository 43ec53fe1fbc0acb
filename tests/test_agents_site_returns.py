"""python -m agents site-returns: the most returns one library scan puts on each site."""

import numpy as np

from agents.__main__ import main
from agents.site_returns import COUNTS, report, site_returns


def test_site_returns_counts_every_site_of_every_episode():
    best = site_returns("gateway-mock", episodes=2, n_viewpoints=8, raster=16)
    assert best.dtype.kind == "i" and len(best) >= 2 and (best >= 0).all()
    again = site_returns("gateway-mock", episodes=1, n_viewpoints=8, raster=16)
    np.testing.assert_array_equal(again, best[: len(again)])  # episode 0 is the same draw


def test_report_gives_the_share_reaching_each_count():
    lines = report(np.array([0, 4, 12, 30]))
    assert lines[0] == "4 sites; most returns per site: [0, 4, 12, 30]"
    assert lines[1:] == [
        f"sites with >= {c} returns in some scan: {s}"
        for c, s in zip(COUNTS, ("75.0%", "50.0%", "50.0%", "25.0%"), strict=True)
    ]


def test_command_prints_the_table(capsys):
    args = ["site-returns", "--episodes", "1", "--viewpoints", "8", "--raster", "16"]
    assert main(args) == 0
    assert "sites with >= 10 returns in some scan" in capsys.readouterr().out
