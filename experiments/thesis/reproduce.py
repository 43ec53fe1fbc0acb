"""The thesis's experiments on Simple Objects (``python -m experiments.thesis reproduce``).

* Ch. 4: a PointNet classifier trained on full, targeted, random and mixed (full + random)
  scans, each tested on random partial scans (classification accuracy);
* Ch. 5.1: the random-scan classifier as a damage detector through the Z-score of its
  confidence (flagged when the confidence lies more than one std below its class's mean on
  the training clouds);
* Ch. 5.2: the original multi-output model (base width 64, T-nets, classifier + decoder trained
  with Chamfer distance), threshold mean + 0.5 std of the training Chamfer scores;
* Ch. 6: the tuned model (base width 32), threshold = 75th percentile of the training scores.

Every detection row also gets the threshold-free AUROC and AUPR and the recall at 5 % false
positives. Sizes are scaled for a 2-core CPU (see :class:`ThesisConfig`); datasets are cached
under ``out/data`` and reused (or resumed) by a rerun.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from detector.dataset import Dataset
from detector.evaluate import zscore_confidence
from detector.metrics import binary_report, threshold_mean_std, threshold_percentile
from detector.model import PointNetConfig
from experiments.thesis.simple_objects import SimpleObjectsConfig, generate_simple_objects
from experiments.thesis.training import (
    confidence_stats,
    fit_pointnet,
    original_config,
    predict_pointnet,
    tuned_config,
)

THESIS = {
    "ch4": {"full": 0.293, "targeted": 0.374, "random": 0.987, "mixed": 0.978},
    "ch5.1": {"recall": 0.0615},
    "ch5.2": {"accuracy": 0.957, "recall": 0.599, "fpr": 0.2307},
    "ch6": {"accuracy": 0.9793, "recall": 0.9042, "specificity": 0.7931},
}
"""The thesis's figures (thesis-notes.md, "Results to beat")."""


@dataclass(frozen=True)
class ThesisConfig:
    """Sizes of the reproduction (the thesis's are in brackets)."""

    train_per_object: int = 250  # (2,000 random; 1,000 x 2 zooms x views targeted)
    test_per_object: int = 250  # (1,000)
    damaged_per_object: int = 100  # (250, hand-checked down to 616 of 1,000)
    classifier_points: int = 2048  # (2,048)
    autoencoder_points: int = 1024  # (4,096)
    classifier_epochs: int = 12
    autoencoder_epochs: int = 12
    seed: int = 0
    normalize: bool = False
    """Scale every cloud to unit size before the models (the thesis did not: its clouds stay in
    the objects' coordinates; per-cloud scaling inverts the Ch. 5-6 direction, see README)."""


def _clouds(dataset: Dataset) -> list[np.ndarray]:
    return [np.asarray(dataset[i].points) for i in range(len(dataset))]


def _data(out: Path, style: str, per_object: int, seed: int, n_points: int) -> Dataset:
    config = SimpleObjectsConfig(style=style, per_object=per_object, n_points=n_points, seed=seed)
    name = f"{style}-{per_object}-{seed}"
    if style == "damaged":
        name += f"-depth{config.damage_depth_fraction}-raised"
    return generate_simple_objects(out / "data" / name, config)


def reproduce(
    out: str | Path,
    config: ThesisConfig | None = None,
    threads: int = 2,
    chapter4: bool = True,
) -> dict:
    """Run the experiments; write ``results.json`` and ``README.md`` under ``out``.

    ``chapter4=False`` reruns only Ch. 5-6 (training just the random-scan classifier that
    Ch. 5.1 needs) and keeps the Ch. 4 table of an earlier ``results.json`` in ``out``.
    """
    config = config or ThesisConfig()
    out = Path(out)
    torch.set_num_threads(threads)
    earlier = out / "results.json"
    if not chapter4 and not earlier.exists():
        raise ValueError(f"chapter4=False needs an earlier {earlier} to take Ch. 4 from")
    n = config.classifier_points
    train = {
        s: _data(out, s, config.train_per_object, config.seed, n)
        for s in ("full", "targeted", "random")
    }
    test = _data(out, "random", config.test_per_object, config.seed + 1, n)
    damaged = _data(out, "damaged", config.damaged_per_object, config.seed + 2, n)
    test_clouds, test_labels = _clouds(test), np.asarray(test.labels)
    results: dict = {"config": asdict(config), "ch4": {}}
    if not chapter4:
        kept = json.loads(earlier.read_text())
        results["ch4"] = kept["ch4"]
        results["ch4_config"] = kept.get("ch4_config", kept["config"])

    classifiers = {}
    for style in ("full", "targeted", "random", "mixed") if chapter4 else ("random",):
        parts = ("full", "random") if style == "mixed" else (style,)
        clouds = [c for p in parts for c in _clouds(train[p])]
        labels = np.concatenate([train[p].labels for p in parts])
        model = fit_pointnet(
            clouds,
            labels,
            np.ones(len(clouds), bool),
            PointNetConfig(n_points=n, decoder=False),
            config.classifier_epochs,
            seed=config.seed,
            normalize=config.normalize,
        )
        probs, _ = predict_pointnet(model, test_clouds, normalize=config.normalize)
        accuracy = float((probs.argmax(1) == test_labels).mean())
        if chapter4:
            results["ch4"][style] = accuracy
        classifiers[style] = (model, clouds, labels)

    eval_clouds = test_clouds + _clouds(damaged)
    eval_labels = np.concatenate([test_labels, damaged.labels])
    is_damaged = np.concatenate([np.zeros(len(test_clouds), bool), np.ones(len(damaged), bool)])

    model, clouds, labels = classifiers["random"]
    stats = confidence_stats(model, clouds, labels, normalize=config.normalize)
    probs, _ = predict_pointnet(model, eval_clouds, normalize=config.normalize)
    z = zscore_confidence(probs.max(1), probs.argmax(1), stats)
    results["ch5.1"] = binary_report(z, is_damaged, 1.0).to_dict()
    results["ch5.1"].update(_accuracies(probs, eval_labels, is_damaged))

    ae_points = config.autoencoder_points
    random_train = classifiers["random"]
    for chapter, model_config, rule in (
        ("ch5.2", original_config(n_points=ae_points), "mean_0.5std"),
        ("ch6", tuned_config(n_points=ae_points), "p75"),
    ):
        model = fit_pointnet(
            random_train[1],
            random_train[2],
            np.ones(len(random_train[1]), bool),
            model_config,
            config.autoencoder_epochs,
            seed=config.seed,
            normalize=config.normalize,
        )
        _, train_cd = predict_pointnet(model, random_train[1], normalize=config.normalize)
        threshold = (
            threshold_mean_std(train_cd, 0.5)
            if rule == "mean_0.5std"
            else threshold_percentile(train_cd, 75.0)
        )
        probs, cd = predict_pointnet(model, eval_clouds, normalize=config.normalize)
        report = binary_report(cd, is_damaged, threshold).to_dict()
        report.update(_accuracies(probs, eval_labels, is_damaged))
        report["threshold_rule"] = rule
        report["parameters"] = model.count_parameters()
        results[chapter] = report
    _write(out, results)
    return results


def _accuracies(probs: np.ndarray, labels: np.ndarray, is_damaged: np.ndarray) -> dict:
    """Classification accuracy on all the test clouds, on the normal and on the damaged ones
    (the thesis's damage inflates the objects, which the classifiers take for other shapes)."""
    right = probs.argmax(1) == labels
    return {
        "classification_accuracy": float(right.mean()),
        "classification_accuracy_normal": float(right[~is_damaged].mean()),
        "classification_accuracy_damaged": float(right[is_damaged].mean()),
    }


def _classification(report: dict) -> str:
    """The table's classification cell: all (normal / damaged)."""
    return (
        f"{report['classification_accuracy']:.1%} ({report['classification_accuracy_normal']:.1%}"
        f" / {report['classification_accuracy_damaged']:.1%})"
    )


def _command(config: dict) -> str:
    """The command line that reruns ``config`` (its non-default options)."""
    default = asdict(ThesisConfig())
    flags = {
        "train_per_object": "--per-object",
        "classifier_epochs": "--epochs",
        "autoencoder_points": "--ae-points",
        "seed": "--seed",
    }
    line = "python -m experiments.thesis reproduce --out docs/thesis-reproduction"
    for key, flag in flags.items():
        if config.get(key, default[key]) != default[key]:
            line += f" {flag} {config[key]}"
    return line + (" --normalize" if config.get("normalize", True) else "")  # old runs scaled


NOTES_HEADING = "## Why the direction was wrong"
"""A rerun keeps the README from this heading on (hand-written notes with their own commands)."""


def _write(out: Path, results: dict) -> None:
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    readme = out / "README.md"
    earlier = readme.read_text() if readme.exists() else ""
    notes = earlier[earlier.index(NOTES_HEADING) :] if NOTES_HEADING in earlier else ""
    c = results["config"]
    ch4 = results["ch4"]
    lines = [
        "# Thesis reproduction: Simple Objects",
        "",
        f"Written by `{_command(c)}`. Sizes (thesis in brackets): "
        f"{c['train_per_object']} training clouds per object and style (2,000 random), "
        f"{c['test_per_object']} random test clouds per object (1,000), "
        f"{c['damaged_per_object']} damaged random clouds per object (616 kept of 1,000), "
        f"{c['classifier_points']} points for classifiers (2,048), "
        f"{c['autoencoder_points']} for the multi-output models (4,096), "
        f"{c['classifier_epochs']} / {c['autoencoder_epochs']} epochs.",
        "",
        "## Ch. 4: training style vs classification accuracy on random partial scans",
        "",
    ]
    kept = results.get("ch4_config", c)
    if kept != c:
        lines += [
            f"Kept from an earlier run (`{_command(kept)}`; "
            f"{kept['train_per_object']} clouds per object and style, "
            f"{kept['classifier_epochs']} epochs, "
            + ("unit-size clouds" if kept.get("normalize", True) else "the objects' coordinates")
            + "); this run trained only Ch. 5-6 (`--skip-ch4`).",
            "",
        ]
    lines += [
        "| trained on | ours | thesis |",
        "| --- | --- | --- |",
    ]
    for style in ("full", "targeted", "random", "mixed"):
        lines.append(f"| {style} | {ch4[style]:.1%} | {THESIS['ch4'][style]:.1%} |")
    lines += [
        "",
        "## Ch. 5-6: damage detection on random partial scans (normal + damaged)",
        "",
        "| model and rule | classification (normal / damaged) | recall | specificity | AUROC | "
        "AUPR | recall at 5% FPR | thesis |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    z = results["ch5.1"]
    lines.append(
        f"| Ch. 5.1 classifier Z-score > 1 | {_classification(z)} | {z['recall']:.1%} | "
        f"{z['specificity']:.1%} | {z['auroc']:.3f} | {z['aupr']:.3f} | "
        f"{z['tpr_at_5_fpr']:.1%} | recall 6.15% |"
    )
    for chapter, label, thesis in (
        (
            "ch5.2",
            "Ch. 5.2 original multi-output, mean + 0.5 std",
            "95.7%, recall 59.9%, FPR 23.07%",
        ),
        (
            "ch6",
            "Ch. 6 tuned multi-output, 75th percentile",
            "97.93%, recall 90.42%, specificity 79.31%",
        ),
    ):
        r = results[chapter]
        lines.append(
            f"| {label} | {_classification(r)} | {r['recall']:.1%} | "
            f"{r['specificity']:.1%} | {r['auroc']:.3f} | {r['aupr']:.3f} | "
            f"{r['tpr_at_5_fpr']:.1%} | {thesis} |"
        )
    lines += [
        "",
        "A 75th-percentile threshold on training scores flags about a quarter of "
        "normal clouds by construction; AUROC, AUPR and recall at 5 % false positives "
        "are the threshold-free comparison.",
        "",
    ]
    lines += ["![ours beside the thesis](results.png)", ""]
    readme.write_text("\n".join(lines) + ("\n" + notes if notes else ""))
    _plot(out, results)


def _plot(out: Path, results: dict) -> None:
    """``results.png``: Ch. 4 accuracy, Ch. 5-6 recall and specificity, ours beside the thesis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = ("full", "targeted", "random", "mixed")
    x = np.arange(len(styles))
    left.bar(x - 0.2, [results["ch4"][k] for k in styles], 0.4, label="ours")
    left.bar(x + 0.2, [THESIS["ch4"][k] for k in styles], 0.4, label="thesis")
    left.set(xticks=x, xticklabels=styles, ylim=(0, 1), ylabel="accuracy on random scans")
    left.set_title("Ch. 4: training style")
    left.legend()
    thesis_rows = {
        "ch5.1": (THESIS["ch5.1"]["recall"], np.nan),
        "ch5.2": (THESIS["ch5.2"]["recall"], 1 - THESIS["ch5.2"]["fpr"]),
        "ch6": (THESIS["ch6"]["recall"], THESIS["ch6"]["specificity"]),
    }
    chapters = list(thesis_rows)
    x = np.arange(len(chapters))
    for offset, key, index, label in (
        (-0.3, "recall", 0, "recall"),
        (0.1, "specificity", 1, "specificity"),
    ):
        right.bar(x + offset, [results[c][key] for c in chapters], 0.2, label=f"{label}, ours")
        right.bar(
            x + offset + 0.2,
            [thesis_rows[c][index] for c in chapters],
            0.2,
            label=f"{label}, thesis",
            alpha=0.5,
        )
    for i, c in enumerate(chapters):
        right.text(i, 1.02, f"AUROC {results[c]['auroc']:.2f}", ha="center", fontsize=8)
    right.set(xticks=x, xticklabels=["5.1 Z-score", "5.2 original", "6 tuned"], ylim=(0, 1.1))
    right.set_title("Ch. 5-6: damage detection at the thesis's thresholds")
    right.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.1))
    fig.tight_layout()
    fig.savefig(out / "results.png", dpi=110)
    plt.close(fig)
