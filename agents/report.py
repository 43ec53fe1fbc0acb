"""The survey report: ``report.json``, ``report.md`` and its plots."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.episode import EpisodeRecord
from agents.metrics import episode_metrics, reported_components


@dataclass(frozen=True)
class StationTruth:
    """Ground truth the evaluator knows about a simulated station (never given to a policy)."""

    sites: list[dict]
    """Every damage site: ``site_id``, ``component``, ``center_world`` [x, y, z], ``radius``."""
    surface_world: np.ndarray
    """(S, 3) station surface samples."""
    sample_component: np.ndarray
    seen: np.ndarray
    """(S,) samples seen by the survey's scans."""

    @classmethod
    def from_env(cls, env) -> StationTruth:
        base: Any = env.unwrapped
        station = base.station
        sites = [
            {
                "site_id": int(s.site_id),
                "component": s.component,
                "center_world": [float(v) for v in s.center_world],
                "radius": float(s.radius),
            }
            for s in station.sites
        ]
        return cls(
            sites=sites,
            surface_world=np.asarray(station.surface.points_world, dtype=float),
            sample_component=np.asarray(base.sample_component),
            seen=np.asarray(base.seen, dtype=bool).copy(),
        )


def build_report(episode: EpisodeRecord, truth: StationTruth, meta: dict) -> dict:
    """The JSON-ready report of one survey.

    Every number comes from the episode's ``info`` records; ``meta`` adds what the run was
    (policy, station, seed, detector, budget).
    """
    damaged = {s["component"] for s in truth.sites}
    metrics = episode_metrics(episode, damaged)
    found: list[dict] = []
    for step in episode.steps:
        for site in step.new_found:
            found.append({**site, "scan": step.scan})
    found_ids = {f["site_id"] for f in found}
    findable = None if episode.findable_sites is None else set(episode.findable_sites)
    false_alarms = [
        {"scan": step.scan, "component": c} for step in episode.steps for c in step.new_false_alarms
    ]
    return {
        "meta": meta,
        "summary": {
            "scans_used": episode.scans,
            "scan_budget": episode.budget,
            "coverage": episode.steps[-1].coverage if episode.steps else 0.0,
            "found_sites": episode.found_sites,
            "total_sites": episode.total_sites,
            "findable_sites": None if findable is None else len(findable),
            "false_alarms": episode.false_alarms,
            "reported_damaged_components": reported_components(episode),
            "arm_travel_rad": episode.arm_travel,
            "motion_time_s": episode.motion_time,
            "status": episode.steps[-1].status if episode.steps else "running",
            "return": float(sum(s.reward for s in episode.steps)),
        },
        "metrics": metrics.to_dict(),
        "found_sites": found,
        "missed_sites": [
            {**s, "findable": None if findable is None else s["site_id"] in findable}
            for s in truth.sites
            if s["site_id"] not in found_ids
        ],
        "false_alarms": false_alarms,
        "scans": [asdict(step) for step in episode.steps],
        "curves": {
            "found": episode.found_curve().tolist(),
            "coverage": episode.coverage_curve().tolist(),
        },
    }


def _findable(summary: dict) -> str:
    n = summary.get("findable_sites")
    return "" if n is None else f" ({n} findable from the viewpoint library)"


def write_report(report: dict, truth: StationTruth, out: Path) -> list[Path]:
    """Write ``report.json``, ``curves.png``, ``damage_map.png`` and ``report.md`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    plot_curves(report, out / "curves.png")
    plot_damage_map(report, truth, out / "damage_map.png")
    (out / "report.md").write_text(markdown(report))
    return [out / n for n in ("report.json", "report.md", "curves.png", "damage_map.png")]


def markdown(report: dict) -> str:
    """The report a person reads first: a summary table, findings, the plots, every scan."""
    m, s = report["meta"], report["summary"]
    lines = [
        f"# Survey of `{m['station']}` with `{m['policy']}`",
        "",
        "| | |",
        "| --- | --- |",
        f"| damage found | **{s['found_sites']} of {s['total_sites']}** sites{_findable(s)} |",
        f"| false alarms (detector) | {s['false_alarms']} |",
        f"| reported damaged components | {', '.join(s['reported_damaged_components']) or '-'} |",
        f"| scans used | {s['scans_used']} of {s['scan_budget']} ({s['status']}) |",
        f"| surface coverage | {100 * s['coverage']:.1f} % |",
        f"| arm travel | {s['arm_travel_rad']:.2f} rad, {s['motion_time_s']:.1f} s of motion |",
        f"| seed, detector, damage | {m['seed']}, {m['detector']}, {m['damage_tier']} |",
        "",
        "## Damage found",
        "",
    ]
    if report["found_sites"]:
        lines += [
            "| site | component | location (m) | score | scan |",
            "| --- | --- | --- | --- | --- |",
        ]
        for f in report["found_sites"]:
            xyz = ", ".join(f"{v:.2f}" for v in f["center_world"])
            lines.append(
                f"| {f['site_id']} | {f['component']} | ({xyz}) | {f['score']:.4g} | {f['scan']} |"
            )
    else:
        lines.append("None.")
    lines += ["", "## Missed damage (ground truth)", ""]
    if report["missed_sites"]:
        lines += [
            "| site | component | location (m) | findable from the library |",
            "| --- | --- | --- | --- |",
        ]
        for f in report["missed_sites"]:
            xyz = ", ".join(f"{v:.2f}" for v in f["center_world"])
            can = {True: "yes", False: "no", None: "-"}[f.get("findable")]
            lines.append(f"| {f['site_id']} | {f['component']} | ({xyz}) | {can} |")
    else:
        lines.append("None: every site was found.")
    lines += ["", "## False alarms", ""]
    if report["false_alarms"]:
        lines += ["| scan | component |", "| --- | --- |"]
        lines += [f"| {a['scan']} | {a['component']} |" for a in report["false_alarms"]]
    else:
        lines.append("None.")
    lines += [
        "",
        "## Plots",
        "",
        "![coverage and damage found against scans](curves.png)",
        "",
        "![damage map](damage_map.png)",
        "",
    ]
    if m.get("video"):
        lines += [f"Replay: [{m['video']}]({m['video']})", ""]
    lines += [
        "## Every scan",
        "",
        "| scan | viewpoint | segments | highest score (component) | new finds | coverage |"
        " travel (rad) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for step in report["scans"]:
        segs = step["segments"]
        top = max(segs, key=lambda g: g["score"]) if segs else None
        top_s = f"{top['score']:.4g} ({top['component']})" if top else "-"
        lines.append(
            f"| {step['scan']} | {step['viewpoint']} | {len(segs)} | {top_s} | "
            f"{len(step['new_found'])} | {100 * step['coverage']:.1f} % | "
            f"{step['joint_travel']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def plot_curves(report: dict, path: Path) -> None:
    """Coverage and damage sites found against scans."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    found = np.asarray(report["curves"]["found"])
    cover = np.asarray(report["curves"]["coverage"])
    scans = np.arange(len(found))
    total = report["summary"]["total_sites"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    a.step(scans, found, where="post", color="tab:red")
    a.axhline(total, ls="--", color="grey", lw=1, label=f"{total} sites")
    a.set(xlabel="scans", ylabel="damage sites found", ylim=(0, max(total, 1) + 0.3))
    a.legend(loc="lower right")
    b.plot(scans, 100 * cover, color="tab:blue", marker=".")
    b.set(xlabel="scans", ylabel="surface coverage (%)", ylim=(0, 100))
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.set_xlim(0, len(found) - 1)
    fig.suptitle(f"{report['meta']['policy']} on {report['meta']['station']}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_damage_map(report: dict, truth: StationTruth, path: Path) -> None:
    """Top and side views: surface seen / unseen, found and missed sites, the sensor's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = truth.surface_world
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    path_xyz = np.array([s["sensor_pose"]["position"] for s in report["scans"]]).reshape(-1, 3)
    for ax, (i, j, name) in zip(axes, [(0, 1, "top (x-y)"), (0, 2, "side (x-z)")], strict=True):
        ax.scatter(pts[~truth.seen, i], pts[~truth.seen, j], s=1, c="0.8", label="not seen")
        ax.scatter(pts[truth.seen, i], pts[truth.seen, j], s=1, c="tab:cyan", label="seen")
        if len(path_xyz):
            ax.plot(
                path_xyz[:, i],
                path_xyz[:, j],
                "-o",
                c="tab:blue",
                ms=3,
                lw=0.8,
                label="sensor path",
            )
        for f in report["found_sites"]:
            ax.scatter(
                f["center_world"][i],
                f["center_world"][j],
                marker="*",
                s=180,
                c="tab:red",
                edgecolors="k",
                zorder=5,
            )
        for f in report["missed_sites"]:
            ax.scatter(
                f["center_world"][i], f["center_world"][j], marker="X", s=90, c="k", zorder=5
            )
        ax.set(title=name, xlabel="xyz"[i] + " (m)", ylabel="xyz"[j] + " (m)")
        ax.set_aspect("equal", adjustable="datalim")
    handles = [
        plt.Line2D([], [], marker="*", ls="", c="tab:red", ms=12, label="damage found"),
        plt.Line2D([], [], marker="X", ls="", c="k", ms=9, label="damage missed"),
        plt.Line2D([], [], marker="o", ls="", c="tab:cyan", ms=4, label="surface seen"),
        plt.Line2D([], [], marker="o", ls="", c="0.8", ms=4, label="surface not seen"),
        plt.Line2D([], [], marker="o", c="tab:blue", ms=3, label="sensor path"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=5, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
