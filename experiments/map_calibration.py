"""Choose the evidence map's thresholds on the validation stations (never the held-out ones).

``record``: run ``greedy`` (which ignores detections, so the scans do not depend on the
thresholds) with a detector on the validation stations (procedural seeds 2,000,000-2,000,003,
reset seeds from 2,000,100) and keep every scan's map input: returns in the world (reported
pose), their components and the detector's per-return log-odds, plus the sites
(``--resamples K`` scores every chunk from K canonical resamples, the env's
``detector_resamples``; the file is then ``NAME-resamplesK.npz``)::

    python experiments/map_calibration.py record --detector runs/raw.pt --episodes 24 --resamples 4

``apply``: write a copy of a checkpoint whose metadata carries map settings (``--offset 0``
gives the raw log-odds a ``record`` for ``sweep`` wants; the chosen settings are shipped so)::

    python experiments/map_calibration.py apply --detector CKPT --out runs/raw.pt --offset 0

``sweep``: replay the recorded scans into fresh evidence maps for a grid of settings (point
log-odds ``scale * (lo - offset)``, cell threshold, detection evidence) and print recall and
false alarms per episode after the budget, as the env would count them (``--peaks`` also
reports a blob from one cell's evidence, ``EvidenceConfig.peak_evidence``)::

    python experiments/map_calibration.py sweep --detector pointnet
"""

from __future__ import annotations

import argparse
import itertools
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.policies import GreedyPolicy
from agents.pool import start_tuning_episode, tuning_pool
from inspect_env.env.evidence import EvidenceConfig, EvidenceMap
from inspect_env.env.task import match_detections

OUT = Path("runs/map_calibration")


def record(
    detector: str,
    episodes: int,
    budget: int,
    name: str | None = None,
    resamples: int | None = None,
) -> Path:
    env = tuning_pool(detector=detector, scan_budget=budget, detector_resamples=resamples)
    policy = GreedyPolicy()
    arrays: dict[str, Any] = {}  # Any: np.savez's **kwds would also match allow_pickle
    for i in range(episodes):
        obs = start_tuning_episode(env, policy, i)
        u: Any = env.unwrapped
        sites = u.station.sites
        arrays[f"e{i}_site_center"] = np.array([s.center_world for s in sites]).reshape(-1, 3)
        arrays[f"e{i}_site_radius"] = np.array([s.radius for s in sites])
        done, k = False, 0
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            policy.observe(obs, info)
            done = terminated or truncated
            scan = u.last_scan
            arrays[f"e{i}_s{k}_points"] = scan.points_reported().astype(np.float32)
            arrays[f"e{i}_s{k}_component"] = scan.component_id
            arrays[f"e{i}_s{k}_log_odds"] = u.last_point_log_odds.astype(np.float32)
            arrays[f"e{i}_s{k}_site"] = scan.site_id
            arrays[f"e{i}_s{k}_depth"] = u.last_point_depths.astype(np.float32)
            names = u.component_names
            by_name = {seg["component"]: seg["score"] for seg in info["segments"]}
            segment_score = np.array([by_name.get(names[c], np.nan) for c in range(len(names))])
            arrays[f"e{i}_s{k}_segment_score"] = segment_score[scan.component_id].astype(np.float32)
            k += 1
        arrays[f"e{i}_scans"] = np.array(k)
        print(f"episode {i}: {len(sites)} sites, found {info['by_rule']}")
    env.close()
    OUT.mkdir(parents=True, exist_ok=True)
    suffix = "" if resamples is None else f"-resamples{resamples}"
    path = OUT / f"{name or Path(detector).stem + suffix}.npz"
    np.savez_compressed(path, episodes=np.array(episodes), **arrays)
    return path


def replay(
    data,
    i: int,
    config: EvidenceConfig,
    evidence: float,
    scale: float,
    offset: float,
    independent: bool,
    signal: str = "log_odds",
    weight: float = 1.0,
    threshold: float = 0.5,
) -> tuple[int, set[int], int]:
    """(sites, the sites found, false alarms) of episode ``i`` under one setting (the peak
    rule as ``config.peak_evidence`` sets it)."""
    centers, radii = data[f"e{i}_site_center"], data[f"e{i}_site_radius"]
    evidence_map = EvidenceMap(config, evidence)
    judged: dict[int, int] = {}
    found: set[int] = set()
    for k in range(int(data[f"e{i}_scans"])):
        lo = data[f"e{i}_s{k}_log_odds"].astype(np.float64)
        scored = lo != 0
        if signal == "depth":  # the detector's depth residual, millimetres
            lo = 1000.0 * np.nan_to_num(data[f"e{i}_s{k}_depth"].astype(np.float64), nan=0.0)
        elif signal == "combined":  # plus the segment score's log-odds above the threshold
            seg = data[f"e{i}_s{k}_segment_score"].astype(np.float64)
            seg = np.clip(np.nan_to_num(seg, nan=0.5), 1e-6, 1 - 1e-6)
            lo = lo + weight * (np.log(seg / (1 - seg)) - np.log(threshold / (1 - threshold)))
        elif signal == "relative":  # log-odds above the median of their segment
            comp = data[f"e{i}_s{k}_component"]
            for c in np.unique(comp[scored]):
                mine = scored & (comp == c)
                lo[mine] -= np.median(lo[mine])
        lo = np.where(scored, np.clip(scale * (lo - offset), -10, 10), 0.0)
        evidence_map.add_scan(
            data[f"e{i}_s{k}_points"], data[f"e{i}_s{k}_component"], lo, independent
        )
        dets = evidence_map.detections
        at = np.array([d.center_world for d in dets]).reshape(-1, 3)
        matched = match_detections(at, centers, radii, config.match_tolerance)
        for d, m in zip(dets, matched, strict=True):
            judged.setdefault(d.id, int(m))
            if m >= 0:
                found.add(int(m))
    return len(radii), found, sum(1 for m in judged.values() if m < 0)


def sweep(
    detector: str,
    scales,
    offsets,
    cell_thresholds,
    evidences,
    independent: bool,
    signal: str = "log_odds",
    weights=(1.0,),
    threshold: float = 0.5,
    peaks=(None,),
) -> None:
    data = np.load(OUT / f"{detector}.npz")
    n = int(data["episodes"])
    print("weight scale offset cell_thr det_evidence peak | recall  false_alarms/ep")
    grid = itertools.product(weights, scales, offsets, cell_thresholds, evidences, peaks)
    for weight, scale, offset, cell, ev, peak in grid:
        config = replace(EvidenceConfig(), cell_threshold=cell, peak_evidence=peak)
        outcomes = [
            replay(data, i, config, ev, scale, offset, independent, signal, weight, threshold)
            for i in range(n)
        ]
        rows = np.array([(sites, len(found), alarms) for sites, found, alarms in outcomes])
        recall = rows[:, 1].sum() / max(rows[:, 0].sum(), 1)
        alarms = rows[:, 2].mean()
        print(
            f"{weight:6.2f} {scale:5.2f} {offset:6.2f} {cell:8.2f} {ev:12.1f} "
            f"{'off' if peak is None else f'{peak:4.1f}':>4} | "
            f"{recall:6.3f}  {alarms:6.2f}"
        )


METADATA_KEYS = {
    "offset": "map_log_odds_offset",
    "cell_threshold": "map_cell_threshold",
    "evidence": "detection_evidence",
    "peak": "map_peak_evidence",
    "resamples": "map_resamples",
    "resample_gate": "map_resample_gate",
    "segment_threshold": "map_segment_threshold",
}
"""``apply`` option -> the checkpoint metadata key the env reads (inspect_env.env.detectors)."""


def apply(detector: str, out: str, settings: dict[str, float | None]) -> Path:
    """Copy checkpoint ``detector`` to ``out`` with the given map ``settings`` in its metadata."""
    import detector as detector_package
    from detector.checkpoint import save_detector, save_raster_detector

    chosen = {METADATA_KEYS[k]: v for k, v in settings.items() if v is not None}
    if detector_package.checkpoint_kind(detector) == "raster":
        raster = detector_package.load_raster(detector)
        kept = raster.with_changes().metadata  # without its path, set again on loading
        return save_raster_detector(out, raster.with_changes(metadata={**kept, **chosen}))
    loaded = detector_package.load(detector, "cpu")
    kept = {k: v for k, v in loaded.metadata.items() if k != "path"}  # set again on loading
    return save_detector(out, loaded, {**kept, **chosen})


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",")]


def _peaks(text: str) -> list[float | None]:
    return [None if x == "off" else float(x) for x in text.split(",")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record")
    rec.add_argument("--detector", default="pointnet")
    rec.add_argument("--episodes", type=int, default=24)
    rec.add_argument("--budget", type=int, default=20)
    rec.add_argument("--name", default=None, help="file name (default: the detector's)")
    rec.add_argument(
        "--resamples", type=int, default=None, help="detector_resamples (default: the checkpoint's)"
    )
    ap = sub.add_parser("apply")
    ap.add_argument("--detector", required=True, help="checkpoint")
    ap.add_argument("--out", required=True, help="checkpoint written")
    for option in METADATA_KEYS:
        kind = int if option == "resamples" else float
        ap.add_argument(f"--{option.replace('_', '-')}", type=kind, default=None)
    sw = sub.add_parser("sweep")
    sw.add_argument("--detector", default="pointnet")
    sw.add_argument("--scales", type=_floats, default=[1.0])
    sw.add_argument("--offsets", type=_floats, default=[0.0])
    sw.add_argument("--cell-thresholds", type=_floats, default=[1.0])
    sw.add_argument("--evidences", type=_floats, default=[6.0])
    sw.add_argument("--independent", action="store_true")
    sw.add_argument(
        "--signal", choices=("log_odds", "depth", "relative", "combined"), default="log_odds"
    )
    sw.add_argument("--weights", type=_floats, default=[1.0], help="combined: segment weight")
    sw.add_argument("--threshold", type=float, default=0.5, help="combined: segment threshold")
    sw.add_argument(
        "--peaks", type=_peaks, default=[None], help="peak evidence values, 'off' for none"
    )
    args = parser.parse_args()
    if args.command == "record":
        print(record(args.detector, args.episodes, args.budget, args.name, args.resamples))
    elif args.command == "apply":
        settings = {k: getattr(args, k) for k in METADATA_KEYS}
        print(apply(args.detector, args.out, settings))
    else:
        sweep(
            args.detector,
            args.scales,
            args.offsets,
            args.cell_thresholds,
            args.evidences,
            args.independent,
            args.signal,
            args.weights,
            args.threshold,
            args.peaks,
        )


if __name__ == "__main__":
    main()
