"""Compare policies on the same held-out stations and seeds: a table and the curves."""

from __future__ import annotations

import json
from contextlib import closing
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from agents.episode import EpisodeRecord, run_episode
from agents.metrics import METRIC_NAMES, EpisodeMetrics, detection_curves, episode_metrics
from agents.pool import HELD_OUT_SEED, VALIDATION_SEED, StationPool, pool_layouts
from agents.stats import Summary, finite_mean, summarize
from detector.parallel import RayConfig, ordered_map, preflight, ray_session

TABLE_METRICS: tuple[tuple[str, str], ...] = (
    ("recall", "recall @ budget"),
    ("recall_at_10", "recall @ 10 scans"),
    ("findable_recall", "recall of findable"),
    ("scans_to_all", "scans to find all"),
    ("auc_found", "AUC found"),
    ("auc_coverage", "AUC coverage"),
    ("false_alarms", "false alarms"),
    ("precision", "precision"),
    ("average_precision", "AP"),
    ("localisation_error", "localisation error (m)"),
    ("reported_false_alarms", "reported false alarms"),
    ("arm_travel", "arm travel (rad)"),
)
"""Columns of the comparison table: metric field and heading."""

_DIGITS = {"precision": 2, "average_precision": 2, "localisation_error": 3}

HELD_OUT_STATIONS = 10
"""Procedural layouts (seeds ``HELD_OUT_SEED ..``) the held-out comparison cycles through."""

VALIDATION_STATIONS = 4
"""Procedural layouts (seeds ``VALIDATION_SEED ..``) for tuning: planners and thresholds are
chosen on these, never on the held-out ones."""

WIDE_VALIDATION_STATIONS = 20
"""Layouts of ``validation-wide`` (seeds ``VALIDATION_SEED ..``, the four of ``validation``
first): a planner setting chosen on four layouts can fit them (with the oracle, ``infogain``
found 0.97 of the findable sites there against 0.92 on these twenty)."""

STATION_POOLS: dict[str, tuple[int, int]] = {
    "held-out": (HELD_OUT_SEED, HELD_OUT_STATIONS),
    "validation": (VALIDATION_SEED, VALIDATION_STATIONS),
    "validation-wide": (VALIDATION_SEED, WIDE_VALIDATION_STATIONS),
}
"""Named station pools of ``--stations``: (first layout seed, layouts)."""


@dataclass(frozen=True)
class PolicyResult:
    """Every episode of one policy, its per-episode metrics and their summaries."""

    policy: str
    seeds: list[int]
    metrics: list[EpisodeMetrics]
    found_curves: np.ndarray  # (episodes, budget + 1) fraction of sites found
    coverage_curves: np.ndarray  # (episodes, budget + 1)
    ap_curves: np.ndarray  # (episodes, budget + 1) average precision of the detections
    false_alarm_curves: np.ndarray  # (episodes, budget + 1) false alarms so far
    summaries: dict[str, Summary]
    solved_fraction: float
    """Fraction of episodes (with damage) in which every site was found."""


def episode_plan(stations: str, episodes: int, seed: int = 0) -> list[tuple[int, int | None]]:
    """(reset seed, layout index or None) of every episode for a ``--stations`` choice.

    A named pool (``held-out``, ``validation``, see :data:`STATION_POOLS`): episode ``i``
    runs on the pool's layout ``i % layouts`` with reset seed ``first + seed * episodes + i``
    (a new damage draw each time; ``first`` is the pool's first layout seed); any other value
    is one env ``station`` with reset seeds ``seed * episodes + i``.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if stations in STATION_POOLS:
        first, layouts = STATION_POOLS[stations]
        start = first + seed * episodes
        return [(start + i, i % layouts) for i in range(episodes)]
    start = seed * episodes
    return [(start + i, None) for i in range(episodes)]


def make_eval_env(stations: str, env_kwargs: dict, layouts_dir: str = "runs/layouts"):
    """The env of a comparison: a named station pool, or one env ``station``."""
    import gymnasium as gym

    import inspect_env  # noqa: F401  (registers the env)

    if stations in STATION_POOLS:
        first, layouts = STATION_POOLS[stations]
        paths = pool_layouts(layouts, Path(layouts_dir), first_seed=first)
        return StationPool(paths, **env_kwargs)
    return gym.make("InspectStation-v1", station=stations, **env_kwargs)


def evaluate(
    policies: list[str],
    episodes: int = 20,
    stations: str = "held-out",
    seed: int = 0,
    env_kwargs: dict | None = None,
    show_progress: bool = True,
    parallel: RayConfig | None = None,
) -> list[PolicyResult]:
    """Run every policy on the same stations and seeds; summarise each metric.

    Parameters
    ----------
    policies
        Names for :func:`agents.policies.make_policy` (scripted, ``ppo``, or a model path).
    episodes
        Episodes per policy.
    stations
        ``"held-out"`` (procedural stations from seeds the training never uses, see
        :func:`episode_plan`) or an env ``station`` value.
    seed
        Picks the block of episode seeds; also seeds the bootstrap.
    env_kwargs
        Further ``InspectStation-v1`` options (detector, damage, budget, ...).
    parallel
        Run the episodes as Ray tasks (one env per worker, reused; a held-out layout's
        episodes together, so each worker builds only its layouts); the results are the same
        as a serial run's (every episode starts from its own seed).
    """
    from agents.policies import make_policy

    if not policies:
        from agents.policies import KNOWN

        raise ValueError(
            f"policies is empty; give at least one of {', '.join(KNOWN)} or a policy file"
        )
    parallel = parallel or RayConfig()
    preflight(parallel)  # a bad --address fails before anything loads
    plan = episode_plan(stations, episodes, seed)
    for name in policies:
        make_policy(name)  # bad names fail before any episode
    jobs = [(k, s, layout) for k in range(len(policies)) for s, layout in plan]
    outcomes: dict[int, tuple[EpisodeRecord, EpisodeMetrics]] = {}  # by job index
    batches = _by_layout(jobs)
    state = partial(EpisodeRunner, policies, stations, dict(env_kwargs or {}))
    tasks = ordered_map(_run_batch, [[jobs[i] for i in b] for b in batches], parallel, state)
    with (
        closing(tasks),
        tqdm(total=len(jobs), desc="evaluate", unit="ep", disable=not show_progress) as bar,
    ):
        for batch, done in zip(batches, tasks, strict=True):
            for i, outcome in zip(batch, done, strict=True):
                outcomes[i] = outcome
            bar.update(len(batch))
    results = []
    for k, name in enumerate(policies):
        mine = [outcomes[i] for i in range(k * len(plan), (k + 1) * len(plan))]
        records = [record for record, _ in mine]
        metrics = [metric for _, metric in mine]
        results.append(_result(name, [s for s, _ in plan], records, metrics, seed))
    return results


def evaluate_rules(
    findings: list[str],
    policies: list[str],
    episodes: int = 20,
    stations: str = "held-out",
    seed: int = 0,
    env_kwargs: dict | None = None,
    show_progress: bool = True,
    parallel: RayConfig | None = None,
) -> list[PolicyResult]:
    """:func:`evaluate` once per finding rule (``InspectStationConfig.finding``) on the same
    episodes; with more than one rule each row is named ``policy (rule)``."""
    from inspect_env.env.task import FINDING_RULES

    if not findings or any(rule not in FINDING_RULES for rule in findings):
        raise ValueError(f"finding is {findings!r}; allowed: {', '.join(FINDING_RULES)}")
    results = []
    with ray_session(parallel or RayConfig()):  # one Ray instance for every rule
        for rule in findings:
            kwargs = {**(env_kwargs or {}), "finding": rule}
            rows = evaluate(policies, episodes, stations, seed, kwargs, show_progress, parallel)
            if len(findings) > 1:
                rows = [replace(r, policy=f"{r.policy} ({rule})") for r in rows]
            results += rows
    return results


def _by_layout(jobs: list[tuple[int, int, int | None]]) -> list[list[int]]:
    """Job indices in batches: every episode on one held-out layout (any policy) in one batch,
    so that a worker builds only the layouts it runs; an episode on one env station alone."""
    batches: dict[tuple[str, int], list[int]] = {}
    for i, (_, _, layout) in enumerate(jobs):
        batches.setdefault(("job", i) if layout is None else ("layout", layout), []).append(i)
    return list(batches.values())


class EpisodeRunner:
    """One env and the loaded policies of a comparison: what each worker holds and reuses."""

    def __init__(self, policies: list[str], stations: str, env_kwargs: dict) -> None:
        from agents.policies import make_policy

        self.policies = [make_policy(name) for name in policies]
        self.env = make_eval_env(stations, env_kwargs)

    def run(
        self, policy: int, seed: int, layout: int | None
    ) -> tuple[EpisodeRecord, EpisodeMetrics]:
        """One episode of policy number ``policy`` and its metrics."""
        return run_scored_episode(self.env, self.policies[policy], seed, layout)

    def close(self) -> None:
        self.env.close()


def run_scored_episode(
    env, policy, seed: int, layout: int | None = None
) -> tuple[EpisodeRecord, EpisodeMetrics]:
    """One episode of ``policy`` on ``env`` (a pool's layout ``layout``, or the env's own
    station when None) from reset seed ``seed``, and its metrics."""
    options = None if layout is None else {"layout_index": layout}
    record = run_episode(env, policy, seed, options=options)
    damaged = {site.component for site in env.unwrapped.station.sites}
    return record, episode_metrics(record, damaged)


def _run_batch(
    runner: EpisodeRunner, jobs: list[tuple[int, int, int | None]]
) -> list[tuple[EpisodeRecord, EpisodeMetrics]]:
    return [runner.run(*job) for job in jobs]


def _result(name, seeds, records, metrics, seed) -> PolicyResult:
    found = np.array([r.found_curve() / max(r.total_sites, 1) for r in records])
    has_damage = np.array([r.total_sites > 0 for r in records])
    cover = np.array([r.coverage_curve() for r in records])
    detection = [detection_curves(r) for r in records]
    ap = np.array([c["average_precision"] for c in detection])
    summaries = {
        field: summarize(np.array([getattr(m, field) for m in metrics], float), seed=seed)
        for field in METRIC_NAMES
    }
    solved = [np.isfinite(m.scans_to_all) for m, d in zip(metrics, has_damage, strict=True) if d]
    return PolicyResult(
        policy=name,
        seeds=list(seeds),
        metrics=metrics,
        found_curves=found[has_damage] if has_damage.any() else found,
        coverage_curves=cover,
        ap_curves=ap[has_damage] if has_damage.any() else ap,
        false_alarm_curves=np.array([c["false_alarms"] for c in detection]),
        summaries=summaries,
        solved_fraction=float(np.mean(solved)) if solved else float("nan"),
    )


def table(results: list[PolicyResult]) -> str:
    """Markdown tables: IQM [95 % CI] of each metric, then medians [95 % CI], then means."""
    head = "| policy | " + " | ".join(h for _, h in TABLE_METRICS) + " | all found |"
    sep = "| --- " * (len(TABLE_METRICS) + 2) + "|"
    rows = [head, sep]
    for r in results:
        cells = [
            r.summaries[f].format(_DIGITS.get(f, 2 if "recall" in f or "auc" in f else 1))
            for f, _ in TABLE_METRICS
        ]
        rows.append(
            f"| {r.policy} | " + " | ".join(cells) + f" | {100 * r.solved_fraction:.0f} % |"
        )
    med = [
        "",
        "Medians [95 % CI]:",
        "",
        head.replace(" | all found |", " |"),
        "| --- " * (len(TABLE_METRICS) + 1) + "|",
    ]
    for r in results:
        cells = []
        for f, _ in TABLE_METRICS:
            s = r.summaries[f]
            cells.append(f"{s.median:.2f} [{s.median_ci[0]:.2f}, {s.median_ci[1]:.2f}]")
        med.append(f"| {r.policy} | " + " | ".join(cells) + " |")
    means = ["", "Means over episodes (what docs/results.md quotes):", "", med[3], med[4]]
    for r in results:
        cells = [
            f"{finite_mean([getattr(m, f) for m in r.metrics]):.{_DIGITS.get(f, 2)}f}"
            for f, _ in TABLE_METRICS
        ]
        means.append(f"| {r.policy} | " + " | ".join(cells) + " |")
    return "\n".join(rows + med + means) + "\n"


def write_results(results: list[PolicyResult], out: Path, meta: dict[str, Any]) -> list[Path]:
    """Write ``comparison.md``, ``comparison.json`` and ``curves.png`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md = (
        f"# Policy comparison\n\n{meta.get('description', '')}\n\n"
        "IQM [95 % bootstrap CI] over episodes (recall and AUC as fractions).\n\n"
        + table(results)
        + "\n![curves](curves.png)\n"
    )
    (out / "comparison.md").write_text(md)
    data = {
        "meta": meta,
        "policies": {
            r.policy: {
                "seeds": r.seeds,
                "summaries": {k: v.to_dict() for k, v in r.summaries.items()},
                "solved_fraction": r.solved_fraction,
                "episodes": [m.to_dict() for m in r.metrics],
                "mean_found_curve": r.found_curves.mean(axis=0).tolist(),
                "mean_coverage_curve": r.coverage_curves.mean(axis=0).tolist(),
                "mean_ap_curve": r.ap_curves.mean(axis=0).tolist(),
                "mean_false_alarm_curve": r.false_alarm_curves.mean(axis=0).tolist(),
            }
            for r in results
        },
    }
    (out / "comparison.json").write_text(json.dumps(data, indent=2))
    plot_curves(results, out / "curves.png")
    return [out / "comparison.md", out / "comparison.json", out / "curves.png"]


def plot_curves(results: list[PolicyResult], path: Path) -> None:
    """By scan: fraction of damage found, coverage, average precision of the detections and
    false alarms so far: the mean over episodes and its 95 % bootstrap interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7.2))
    (a, b), (c, d) = axes
    for r in results:
        panels = (
            (a, r.found_curves),
            (b, r.coverage_curves),
            (c, r.ap_curves),
            (d, r.false_alarm_curves),
        )
        for ax, curves in panels:
            x = np.arange(curves.shape[1])
            (line,) = ax.plot(x, curves.mean(axis=0), label=r.policy)
            rng = np.random.default_rng(0)
            idx = rng.integers(0, len(curves), size=(1000, len(curves)))
            lo, hi = np.percentile(curves[idx].mean(axis=1), [2.5, 97.5], axis=0)
            ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.15)
    a.set(xlabel="scans", ylabel="fraction of damage sites found", ylim=(0, 1.02))
    b.set(xlabel="scans", ylabel="surface coverage", ylim=(0, 1.0))
    c.set(xlabel="scans", ylabel="average precision of the detections", ylim=(0, 1.02))
    d.set(xlabel="scans", ylabel="false alarms so far", ylim=(0, None))
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
    a.legend(loc="upper left")
    fig.suptitle("mean over episodes, 95 % bootstrap interval")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
