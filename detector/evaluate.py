"""Evaluating a detector on a dataset: metrics JSON, a markdown table and plots.

Figures: classification accuracy and confusion matrix; damaged-vs-normal detection (recall,
specificity, precision at the calibrated threshold and at the thesis's rules; AUROC, AUPR and
recall at 5 % false positives, threshold-free) overall, per damage tier (that tier's damaged
clouds against every normal cloud) and per class; per-point AUROC of the point scores against
the per-point damage masks (localisation) and their reliability (calibration) table: bins of
predicted point probability against the observed share of points on damage, with the
expected calibration error; the thesis's Ch. 5.1 baseline, the Z-score of the
classifier's confidence, as a second scorer; and segment size as a third: the AUROC of the
point count alone, and every scorer's AUROC over only the (damaged, normal) pairs alike in
size (a capture aimed at damage makes its damaged segments larger, which a score that grows
with size would be credited for).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from detector.dataset import LABELS, TIERS
from detector.metrics import (
    auroc,
    binary_report,
    classification_report,
    matched_auroc,
    reliability,
    roc_curve,
    threshold_at_fpr,
)
from detector.raster import RasterDetector
from detector.scan_scoring import score_in_chunks
from detector.scoring import Detector


def score_dataset(
    detector: Detector | RasterDetector,
    dataset,
    batch: int = 64,
    chunks: tuple[int, float] | None = None,
    context_scores: bool = True,
) -> dict[str, np.ndarray]:
    """Scores, predictions and ground truth of every record of ``dataset``.

    ``chunks`` (most returns, largest span in metres): damage scores come from scoring each
    cloud in spatial chunks (:func:`detector.scan_scoring.score_in_chunks`, as the environment
    does; ``context_scores`` as there), classes from the whole cloud; None: everything from
    the whole cloud. A :class:`~detector.raster.RasterDetector` gives no classes (-1) and
    scores whole segments (``chunks`` does not apply).
    """
    scores, preds, pointnet_preds, confidence, point_scores, masks = [], [], [], [], [], []
    sizes = []
    for start in range(0, len(dataset), batch):
        records = [dataset[i] for i in range(start, min(start + batch, len(dataset)))]
        clouds = [r.points for r in records]
        if isinstance(detector, Detector):
            outs = detector.score_batch(clouds, damage=chunks is None)
            damage: list = outs
            if chunks is not None:
                damage = score_in_chunks(detector, clouds, *chunks, context_scores=context_scores)
            for out in outs:
                preds.append(out.label)
                pointnet_preds.append(int(out.pointnet_probs.argmax()))
                confidence.append(float(out.pointnet_probs.max()))
        else:  # a damage-only scorer (the raster scorer) scores whole segments, no classes
            damage = detector.score_batch(clouds)
            preds += [-1] * len(clouds)
            pointnet_preds += [-1] * len(clouds)
            confidence += [np.nan] * len(clouds)
        for record, scored in zip(records, damage, strict=True):
            scores.append(scored.score)
            point_scores.append(scored.point_scores)
            masks.append(np.asarray(record.damage_mask))
            sizes.append(len(record.points))
    return {
        "score": np.array(scores),
        "pred": np.array(preds),
        "pointnet_pred": np.array(pointnet_preds),
        "confidence": np.array(confidence),
        "label": np.asarray(dataset.labels, int),
        "damaged": np.asarray(dataset.damaged, bool),
        "tier": np.asarray(dataset.tiers, int),
        "point_scores": np.concatenate(point_scores),
        "point_mask": np.concatenate(masks),
        "damage_points": np.array([int(m.sum()) for m in masks]),
        "n_points": np.array(sizes, dtype=np.int64),
    }


DAMAGE_POINT_BINS = (10, 30, 100, 300)
"""Lower edges of the bins of :func:`recall_by_damage_points` (returns on damage per cloud)."""


def recall_by_damage_points(s: dict, fpr: float = 0.05) -> dict:
    """Per tier and bin of damage returns per cloud: damaged clouds and recall at ``fpr``.

    The threshold flags ``fpr`` of all normal clouds, as for ``tpr_at_5_fpr``; the bins show how
    recall grows with the evidence a segment holds (a segment grazing a site has few returns).
    """
    threshold = threshold_at_fpr(s["score"][~s["damaged"]], fpr)
    out: dict = {}
    for code, tier in enumerate(TIERS):
        rows = {}
        for name, lo, hi in _damage_bins():
            keep = s["damaged"] & (s["tier"] == code) & (s["damage_points"] >= lo)
            keep &= s["damage_points"] < hi
            if keep.any():
                rows[name] = {
                    "n": int(keep.sum()),
                    "recall": float((s["score"][keep] > threshold).mean()),
                }
        if rows:
            out[tier] = rows
    return out


def _damage_bins() -> list[tuple[str, float, float]]:
    """(name, lower, upper) of each bin of :data:`DAMAGE_POINT_BINS`."""
    edges = (*DAMAGE_POINT_BINS, np.inf)
    return [
        (f"{lo}+" if hi == np.inf else f"{lo}-{int(hi) - 1}", lo, hi)
        for lo, hi in zip(edges[:-1], edges[1:], strict=True)
    ]


def zscore_confidence(confidence: np.ndarray, pred: np.ndarray, stats: dict) -> np.ndarray:
    """Thesis Ch. 5.1: how many standard deviations the confidence lies below its class's mean.

    ``stats`` maps a class name to the mean and std of the max class probability on normal
    training clouds (stored by training in the checkpoint metadata).
    """
    mean = np.array([stats[name]["mean"] for name in LABELS])[pred]
    std = np.array([max(stats[name]["std"], 1e-6) for name in LABELS])[pred]
    return (mean - confidence) / std


SIZE_TOLERANCE = 0.05
"""Pairs of segments count as alike in size within this difference of log point count (5 %)."""


def segment_size_report(
    n_points: np.ndarray, damaged: np.ndarray, score: np.ndarray, zscore: np.ndarray | None
) -> dict:
    """Median point counts of normal and damaged clouds, the AUROC of the point count alone,
    and the AUROCs of ``score`` (and of the thesis's ``zscore``) over the pairs alike in size
    (:data:`SIZE_TOLERANCE`, :func:`detector.metrics.matched_auroc`)."""
    log_points = np.log(np.asarray(n_points, dtype=np.float64))
    report = {
        "median_points_normal": float(np.median(n_points[~damaged])),
        "median_points_damaged": float(np.median(n_points[damaged])),
        "points_auroc": auroc(log_points, damaged),
        "tolerance_log_points": SIZE_TOLERANCE,
        "size_matched_auroc": matched_auroc(score, damaged, log_points, SIZE_TOLERANCE),
    }
    if zscore is not None:
        report["zscore_size_matched_auroc"] = matched_auroc(
            zscore, damaged, log_points, SIZE_TOLERANCE
        )
    return report


def evaluate(
    detector: Detector | RasterDetector, dataset, chunks: tuple[int, float] | None = None
) -> dict:
    """All metrics of ``detector`` on ``dataset`` (see the module docstring) as plain data;
    ``chunks`` as in :func:`score_dataset`. A raster scorer gets no classification."""
    s = score_dataset(detector, dataset, chunks=chunks)
    damaged = s["damaged"]
    classification = None
    if isinstance(detector, Detector):
        thresholds = dict(detector.thresholds)
        resamples = detector.config.resamples
        scoring = (
            "whole clouds"
            if chunks is None
            else f"chunks of at most {chunks[0]} returns and {chunks[1]:g} m, as the env scores"
        ) + (f", {resamples} resamples" if resamples > 1 else "")
        classification = {
            **classification_report(s["label"], s["pred"], len(LABELS)),
            "labels": list(LABELS),
            "by": "shape head" if detector.net.shape_head is not None else "PointNet",
            "pointnet_accuracy": float((s["pointnet_pred"] == s["label"]).mean()),
        }
    else:
        thresholds = {"default": detector.threshold}
        scoring = "whole segments in the scan's raster (the raster scorer)"
    result: dict = {
        "scoring": scoring,
        "n_clouds": int(len(damaged)),
        "n_damaged": int(damaged.sum()),
        "thresholds": thresholds,
    }
    if classification is not None:
        result["classification"] = classification
    if damaged.any() and not damaged.all():
        result["detection"] = {
            name: binary_report(s["score"], damaged, value).to_dict()
            for name, value in thresholds.items()
        }
        result["per_tier"] = {}
        for code, tier in enumerate(TIERS):
            positives = damaged & (s["tier"] == code)
            if positives.any():
                keep = ~damaged | positives
                result["per_tier"][tier] = binary_report(
                    s["score"][keep], damaged[keep], detector.threshold
                ).to_dict()
        result["per_class_auroc"] = {}
        for code, name in enumerate(LABELS):
            keep = s["label"] == code
            if damaged[keep].any() and not damaged[keep].all():
                result["per_class_auroc"][name] = auroc(s["score"][keep], damaged[keep])
        result["recall_by_damage_points"] = recall_by_damage_points(s)
        stats = detector.metadata.get("confidence_stats")
        z = None
        if stats:
            z = zscore_confidence(s["confidence"], s["pointnet_pred"], stats)
            result["zscore_baseline"] = binary_report(z, damaged, 1.0).to_dict()
        result["segment_size"] = segment_size_report(s["n_points"], damaged, s["score"], z)
    if s["point_mask"].any() and not s["point_mask"].all():
        result["per_point_auroc"] = auroc(s["point_scores"], s["point_mask"])
    if len(s["point_mask"]):
        bins, ece = reliability(s["point_scores"], s["point_mask"])
        result["point_reliability"] = {"ece": ece, "bins": [asdict(b) for b in bins]}
    result["_scores"] = s
    return result


def write_report(result: dict, out: str | Path, title: str = "Detector evaluation") -> Path:
    """Write ``metrics.json``, ``report.md`` and the plots of an :func:`evaluate` result."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scores = result["_scores"]
    plain = {k: v for k, v in result.items() if k != "_scores"}
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps(plain, indent=2) + "\n")
    tmp.replace(out / "metrics.json")
    _plots(scores, plain, out)
    (out / "report.md").write_text(_markdown(plain, title))
    return out / "report.md"


def _markdown(result: dict, title: str) -> str:
    lines = [
        f"# {title}",
        "",
        f"{result['n_clouds']} clouds, {result['n_damaged']} damaged. Damage scored on "
        f"{result.get('scoring', 'whole clouds')}.",
        "",
    ]
    if "classification" in result:
        lines += _classification_markdown(result["classification"])
    if "detection" in result:
        lines += [
            "| threshold | value | recall | specificity | precision | AUROC | AUPR | "
            "recall at 5% FPR |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for name, r in result["detection"].items():
            lines.append(
                f"| {name} | {r['threshold']:.5f} | {r['recall']:.2%} | "
                f"{r['specificity']:.2%} | {r['precision']:.2%} | {r['auroc']:.4f} | "
                f"{r['aupr']:.4f} | {r['tpr_at_5_fpr']:.2%} |"
            )
        if "zscore_baseline" in result:
            r = result["zscore_baseline"]
            lines.append(
                f"| thesis Ch. 5.1 Z-score (z > 1) | 1 | {r['recall']:.2%} | "
                f"{r['specificity']:.2%} | {r['precision']:.2%} | {r['auroc']:.4f} | "
                f"{r['aupr']:.4f} | {r['tpr_at_5_fpr']:.2%} |"
            )
        lines += _size_markdown(result["detection"]["default"], result)
        lines += [
            "",
            "| tier | damaged | AUROC | recall at 5% FPR | recall at threshold |",
            "| --- | --- | --- | --- | --- |",
        ]
        for tier, r in result["per_tier"].items():
            lines.append(
                f"| {tier} | {r['n_damaged']} | {r['auroc']:.4f} | "
                f"{r['tpr_at_5_fpr']:.2%} | {r['recall']:.2%} |"
            )
    if result.get("recall_by_damage_points"):
        lines += [
            "",
            "Recall at 5% FPR by returns on damage per segment (damaged segments in brackets):",
            "",
            "| tier | " + " | ".join(name for name, _, _ in _damage_bins()) + " |",
            "| --- |" + " --- |" * len(DAMAGE_POINT_BINS),
        ]
        bins = [name for name, _, _ in _damage_bins()]
        for tier, rows in result["recall_by_damage_points"].items():
            cells = [
                f"{rows[b]['recall']:.0%} ({rows[b]['n']})" if b in rows else "-" for b in bins
            ]
            lines.append(f"| {tier} | " + " | ".join(cells) + " |")
    if "per_point_auroc" in result:
        lines += ["", f"Per-point AUROC (localisation): **{result['per_point_auroc']:.4f}**"]
    if "point_reliability" in result:
        rel = result["point_reliability"]
        lines += [
            "",
            "Reliability of the per-point damage probabilities (expected calibration error "
            f"over these bins: **{rel['ece']:.4f}**):",
            "",
            "| predicted probability | points | mean predicted | observed on damage |",
            "| --- | --- | --- | --- |",
        ]
        lines += [
            f"| {b['low']:.2f}-{b['high']:.2f} | {b['n']} | {b['mean_probability']:.4f} | "
            f"{b['observed_frequency']:.4f} |"
            for b in rel["bins"]
        ]
    confusion = "![confusion](confusion.png) " if "classification" in result else ""
    lines += ["", f"{confusion}![roc](roc.png)", "", "![scores](scores.png)"]
    if "point_reliability" in result:
        lines += ["", "![reliability](reliability.png)"]
    lines.append("")
    return "\n".join(lines)


def _size_markdown(default: dict, result: dict) -> list[str]:
    """The segment-size paragraph."""
    size = result["segment_size"]
    line = (
        f"Segment size: damaged clouds have a median of {size['median_points_damaged']:,.0f} "
        f"points, normal ones {size['median_points_normal']:,.0f}; the point count alone ranks "
        f"them with AUROC {size['points_auroc']:.4f}. Over only the (damaged, normal) pairs "
        f"within {size['tolerance_log_points']:g} in log point count: this detector "
        f"{size['size_matched_auroc']:.4f} (all pairs {default['auroc']:.4f})"
    )
    if "zscore_size_matched_auroc" in size:
        line += (
            f", the Z-score {size['zscore_size_matched_auroc']:.4f} "
            f"(all pairs {result['zscore_baseline']['auroc']:.4f})"
        )
    return ["", line + "."]


def _classification_markdown(c: dict) -> list[str]:
    """Accuracy, per-class recall and the confusion matrix as markdown lines."""
    lines = [
        f"Classification accuracy ({c['by']}): **{c['accuracy']:.2%}** "
        f"(the PointNet alone: {c['pointnet_accuracy']:.2%})",
        "",
        "| true \\ predicted | " + " | ".join(c["labels"]) + " | segments | recall |",
        "| --- |" + " --- |" * (len(c["labels"]) + 2),
    ]
    for name, row, recall in zip(
        c["labels"], c["confusion_matrix"], c["per_class_recall"], strict=True
    ):
        shown = "-" if recall is None else f"{recall:.2%}"
        lines.append(f"| {name} | " + " | ".join(map(str, row)) + f" | {sum(row)} | {shown} |")
    return [*lines, ""]


def _plots(s: dict, result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if "classification" in result:
        _confusion_plot(np.array(result["classification"]["confusion_matrix"]), out)
    fig, ax = plt.subplots(figsize=(4.5, 4))
    damaged = s["damaged"]
    for code, tier in enumerate(TIERS):
        positives = damaged & (s["tier"] == code)
        if positives.any() and (~damaged).any():
            keep = ~damaged | positives
            fpr, tpr = roc_curve(s["score"][keep], damaged[keep])
            ax.plot(fpr, tpr, label=f"{tier} (AUROC {np.trapezoid(tpr, fpr):.3f})")
    ax.plot([0, 1], [0, 1], "k:", lw=0.8)
    ax.axvline(0.05, color="grey", lw=0.8, ls="--")
    ax.set(xlabel="false-positive rate", ylabel="recall", title="ROC by damage tier")
    if ax.get_legend_handles_labels()[0]:  # no curve without both classes
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "roc.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, len(LABELS), figsize=(12, 3), sharey=False)
    bins = np.linspace(s["score"].min(), s["score"].max() + 1e-9, 40)
    for code, (ax, name) in enumerate(zip(axes, LABELS, strict=True)):
        keep = s["label"] == code
        ax.hist(s["score"][keep & ~damaged], bins, alpha=0.6, label="normal")
        ax.hist(s["score"][keep & damaged], bins, alpha=0.6, label="damaged")
        ax.axvline(result["thresholds"]["default"], color="k", lw=0.8)
        ax.set(title=name, xlabel="anomaly score", yscale="log")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out / "scores.png", dpi=120)
    plt.close(fig)

    if "point_reliability" in result:
        bins = result["point_reliability"]["bins"]
        fig, ax = plt.subplots(figsize=(4.5, 4))
        ax.plot([0, 1], [0, 1], "k:", lw=0.8, label="calibrated")
        ax.plot(
            [b["mean_probability"] for b in bins],
            [b["observed_frequency"] for b in bins],
            "o-",
            label=f"per point (ECE {result['point_reliability']['ece']:.3f})",
        )
        ax.set(
            xlabel="mean predicted probability",
            ylabel="observed share on damage",
            title="Reliability of point probabilities",
            xlim=(0, 1),
            ylim=(0, 1),
        )
        ax.legend(loc="upper left", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "reliability.png", dpi=120)
        plt.close(fig)


def _confusion_plot(matrix: np.ndarray, out: Path) -> None:
    import matplotlib.pyplot as plt

    share = matrix / np.maximum(matrix.sum(axis=1, keepdims=True), 1)  # of each true class
    fig, ax = plt.subplots(figsize=(4.5, 4))
    ax.imshow(share, cmap="Blues", vmin=0, vmax=1)
    for (i, j), value in np.ndenumerate(matrix):
        colour = "white" if share[i, j] > 0.5 else "black"
        ax.text(j, i, str(value), ha="center", va="center", color=colour)
    ax.set(
        xticks=range(len(LABELS)),
        yticks=range(len(LABELS)),
        xticklabels=LABELS,
        yticklabels=LABELS,
        xlabel="predicted",
        ylabel="true",
        title="Confusion matrix (shade: share of the row)",
    )
    fig.tight_layout()
    fig.savefig(out / "confusion.png", dpi=120)
    plt.close(fig)
