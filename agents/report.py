"""The survey report: ``report.json``, ``report.md`` and its plots."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.episode import EpisodeRecord
from agents.metrics import episode_metrics
from inspect_env.env.task import match_detections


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
    cells_world: np.ndarray
    """(C, 3) the evidence map's cells at the end of the survey ..."""
    cells_log_odds: np.ndarray
    """(C,) ... and their fused damage evidence (log-odds)."""
    evidence_clamp: float
    """The map's log-odds bound (the colour scale's ends)."""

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
        evidence_map = base.evidence_map
        return cls(
            sites=sites,
            surface_world=np.asarray(station.surface.points_world, dtype=float),
            sample_component=np.asarray(base.sample_component),
            seen=np.asarray(base.seen, dtype=bool).copy(),
            cells_world=evidence_map.positions.copy(),
            cells_log_odds=evidence_map.log_odds.astype(float).copy(),
            evidence_clamp=float(evidence_map.config.clamp),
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
        _false_alarm(step.scan, alarm) for step in episode.steps for alarm in step.new_false_alarms
    ]
    detections = judge_detections(episode)
    return {
        "meta": meta,
        "summary": {
            "scans_used": episode.scans,
            "scan_budget": episode.budget,
            "coverage": episode.steps[-1].coverage if episode.steps else 0.0,
            "found_sites": episode.found_sites,
            "total_sites": episode.total_sites,
            "findable_sites": None if findable is None else len(findable),
            "finding": episode.finding,
            "false_alarms": episode.false_alarms,
            "detections": len(detections),
            "precision": metrics.precision,
            "average_precision": metrics.average_precision,
            "localisation_error_m": metrics.localisation_error,
            "arm_travel_rad": episode.arm_travel,
            "motion_time_s": episode.motion_time,
            "status": episode.steps[-1].status if episode.steps else "running",
            "return": float(sum(s.reward for s in episode.steps)),
        },
        "metrics": metrics.to_dict(),
        "detections": detections,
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


def judge_detections(episode: EpisodeRecord) -> list[dict]:
    """The episode's final detections, each with the site it matches (ground truth: ``site``,
    None for a false alarm) and its localisation ``error_m``."""
    detections = episode.detections
    centers = np.array([d["center_world"] for d in detections], dtype=float).reshape(-1, 3)
    sites = np.array(episode.site_centers, dtype=float).reshape(-1, 3)
    match = match_detections(centers, sites, episode.site_radii, episode.match_tolerance)
    out = []
    for d, center, m in zip(detections, centers, match, strict=True):
        error = float(np.linalg.norm(center - sites[m])) if m >= 0 else None
        out.append({**d, "site": int(m) if m >= 0 else None, "error_m": error})
    return out


def _false_alarm(scan: int, alarm) -> dict:
    """A false alarm: a detection (map rule) or a flagged component (segment rule)."""
    if isinstance(alarm, dict):
        return {"scan": scan, "component": alarm["component"], "detection": alarm["id"],
                "center_world": alarm["center_world"]}  # fmt: skip
    return {"scan": scan, "component": str(alarm)}


def _figure(value: float | None, digits: int = 2, unit: str = "") -> str:
    if value is None or not np.isfinite(value):
        return "-"
    return f"{value:.{digits}f}{unit}"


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
        f"| detections | {s['detections']} (precision {_figure(s['precision'])}, "
        f"average precision {_figure(s['average_precision'])}) |",
        f"| false alarms | {s['false_alarms']} ({s['finding']} rule) |",
        f"| localisation error | {_figure(s['localisation_error_m'], 3, ' m')} (median) |",
        f"| scans used | {s['scans_used']} of {s['scan_budget']} ({s['status']}) |",
        f"| surface coverage | {100 * s['coverage']:.1f} % |",
        f"| arm travel | {s['arm_travel_rad']:.2f} rad, {s['motion_time_s']:.1f} s of motion |",
        f"| seed, detector, damage | {m['seed']}, {m['detector']}, {m['damage_tier']} |",
        "",
        "## Detections",
        "",
        "What the evidence map reports at the end, strongest first; matched against the ground"
        " truth (a site is found when a detection's centre lies within its radius plus"
        f" {100 * m['env_config']['evidence']['match_tolerance']:.0f} cm).",
        "",
    ]
    if report["detections"]:
        lines += [
            "| id | component | location (m) | size (m) | confidence | evidence | scans |"
            " first scan | matches | error (m) |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for d in report["detections"]:
            xyz = ", ".join(f"{v:.2f}" for v in d["center_world"])
            hit = f"site {d['site']}" if d["site"] is not None else "**false alarm**"
            lines.append(
                f"| {d['id']} | {d['component']} | ({xyz}) | {d['extent']:.2f} | "
                f"{d['confidence']:.2f} | {d['evidence']:.1f} | {d['scans']} | "
                f"{d['first_scan']} | {hit} | {_figure(d['error_m'], 3)} |"
            )
    else:
        lines.append("None.")
    lines += ["", "## Damage found", ""]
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
        lines += ["| scan | component | detection |", "| --- | --- | --- |"]
        lines += [
            f"| {a['scan']} | {a['component']} | {a.get('detection', '-')} |"
            for a in report["false_alarms"]
        ]
    else:
        lines.append("None.")
    lines += [
        "",
        "## Plots",
        "",
        "![coverage and damage found against scans](curves.png)",
        "",
        "![evidence map](damage_map.png)",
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
    """Top and side views of the evidence map: the surface seen, coloured by fused evidence
    (blue: clean, red: damage), unseen surface grey, the final detections ringed (green: on a
    site, orange: false alarm), found sites as green stars, missed ones as black crosses, the
    sensor's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts, cells = truth.surface_world, truth.cells_world
    clamp = truth.evidence_clamp
    order = np.argsort(truth.cells_log_odds)  # strongest evidence drawn last, on top
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.4))
    path_xyz = np.array([s["sensor_pose"]["position"] for s in report["scans"]]).reshape(-1, 3)
    image = None
    for ax, (i, j, name) in zip(axes, [(0, 1, "top (x-y)"), (0, 2, "side (x-z)")], strict=True):
        ax.scatter(pts[~truth.seen, i], pts[~truth.seen, j], s=1, c="0.85")
        image = ax.scatter(
            cells[order, i], cells[order, j], s=0.6, c=truth.cells_log_odds[order],
            cmap="coolwarm", vmin=-clamp, vmax=clamp, rasterized=True,
        )  # fmt: skip
        if len(path_xyz):
            ax.plot(path_xyz[:, i], path_xyz[:, j], "-o", c="tab:blue", ms=3, lw=0.8, alpha=0.6)
        for d in report["detections"]:
            colour = "tab:green" if d["site"] is not None else "tab:orange"
            ax.scatter(d["center_world"][i], d["center_world"][j], s=260, facecolors="none",
                       edgecolors=colour, linewidths=2.2, zorder=6)  # fmt: skip
        for f in report["found_sites"]:
            ax.scatter(f["center_world"][i], f["center_world"][j], marker="*", s=120,
                       c="tab:green", edgecolors="k", linewidths=0.5, zorder=7)  # fmt: skip
        for f in report["missed_sites"]:
            ax.scatter(
                f["center_world"][i], f["center_world"][j], marker="X", s=90, c="k", zorder=7
            )
        ax.set(title=name, xlabel="xyz"[i] + " (m)", ylabel="xyz"[j] + " (m)")
        ax.set_aspect("equal", adjustable="datalim")
    if image is not None:
        fig.colorbar(image, ax=axes, shrink=0.8, label="fused damage evidence (log-odds)")
    handles = [
        plt.Line2D([], [], marker="o", ls="", mfc="none", mec="tab:green", ms=12, mew=2,
                   label="detection on a site"),
        plt.Line2D([], [], marker="o", ls="", mfc="none", mec="tab:orange", ms=12, mew=2,
                   label="false alarm"),
        plt.Line2D([], [], marker="*", ls="", c="tab:green", mec="k", ms=11, label="damage found"),
        plt.Line2D([], [], marker="X", ls="", c="k", ms=9, label="damage missed"),
        plt.Line2D([], [], marker="o", ls="", c="0.85", ms=4, label="surface not seen"),
        plt.Line2D([], [], marker="o", c="tab:blue", ms=3, label="sensor path"),
    ]  # fmt: skip
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.45, 0.02), ncol=6,
               frameon=False)  # fmt: skip
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
