"""Probes of the Ch. 5-6 direction (``python -m experiments.thesis.probes``).

One multi-output model (the thesis's tuned configuration) is trained on random slices of normal
Simple Objects, as the reproduction trains it. After chosen epochs its Chamfer score is compared
on test sets that differ in one respect at a time; each line gives the AUROC of damaged against
normal (above 0.5: damaged clouds reconstruct worse, the thesis's direction):

* ``reproduction``: the reproduction's test sets (random slices vs damaged random slices);
* ``paired``: the same slice of the same sampled points, nominal vs displaced by the damage, so
  only the damage differs (no slice size, point count or sampling difference is left);
* ``paired-raised``: as ``paired`` with the thesis's node group read literally (offset
  outward, see :func:`paired_slices`);
* ``bn-train``: the reproduction's sets scored with batch norm in training mode.

It also prints the two directions of the Chamfer score on the normal test set
(input to reconstruction, reconstruction to input).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch
import trimesh

from detector.dataset import LABELS
from detector.metrics import auroc
from detector.model import PointNet, normalize_clouds
from detector.scoring import canonical_resample
from experiments.thesis.simple_objects import (
    DAMAGE_POINT_FRACTION,
    DENSE_POINTS,
    SIMPLE_SIZES,
    THESIS_DAMAGE_DEPTH_FRACTION,
    random_slice,
    simple_object_cloud,
    thesis_raised_vertices,
)
from experiments.thesis.training import fit_pointnet, predict_pointnet, tuned_config
from inspect_env.damage import DamageConfig, damage_whole_object
from inspect_env.shapes import primitive_mesh, sample_surface


def make_clouds(style: str, per_object: int, seed: int, n_points: int) -> list[np.ndarray]:
    """``4 * per_object`` clouds of ``style``, as the reproduction draws them."""
    return [
        simple_object_cloud(LABELS[i % 4], style, np.random.default_rng([seed, i]), n_points).points
        for i in range(4 * per_object)
    ]


PAIRED_DAMAGE: tuple[str, ...] = ("inward", "raised", "inflated")
"""How :func:`paired_slices` displaces the nominal surface."""


def paired_slices(
    shape: str,
    rng: np.random.Generator,
    n_points: int,
    depth: float = THESIS_DAMAGE_DEPTH_FRACTION,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """One random slice showing damage: its nominal cloud and, by :data:`PAIRED_DAMAGE`
    name, the same samples on each displaced surface.

    The surface samples are drawn once (face and barycentric coordinates on the subdivided
    mesh) and placed on the nominal and on the displaced vertices:

    * ``"inward"``: :mod:`inspect_env.damage`'s pits, dug inward from the nominal surface;
    * ``"raised"``: the thesis's node group read literally: the offset ``ramp x normal`` is
      outward, zero at the Voronoi feature points and the full depth between them (the
      surface raised, with pits back to nominal; :func:`thesis_raised_vertices`);
    * ``"inflated"``: the raised surface without its pits (every vertex moved out by the
      crater's depth scale), which isolates the size change.
    """
    mesh = primitive_mesh(shape, SIMPLE_SIZES[shape], edge=0.5)
    damaged, crater = damage_whole_object(mesh, rng, DamageConfig(), max_depth_fraction=depth)
    assert damaged.nominal_vertices is not None  # damage_mesh always records them
    assert damaged.vertex_normals is not None
    faces = damaged.mesh.faces
    displaced = {
        "inward": damaged.mesh.vertices,
        "raised": thesis_raised_vertices(damaged, crater),
        "inflated": damaged.nominal_vertices + crater.depth_scale * damaged.vertex_normals,
    }
    nominal_mesh = trimesh.Trimesh(damaged.nominal_vertices, faces, process=False)
    nominal, face, bary = sample_surface(nominal_mesh, DENSE_POINTS, rng)
    displacement = np.einsum("nk,nk->n", bary, damaged.vertex_displacement[faces[face]])
    on_damage = displacement > DAMAGE_POINT_FRACTION * displacement.max()
    keep = random_slice(nominal, rng, n_points, on_damage)
    chosen = keep[rng.choice(len(keep), n_points, replace=len(keep) < n_points)]
    corners = faces[face[chosen]]
    moved = {
        name: np.einsum("nk,nkd->nd", bary[chosen], vertices[corners]).astype(np.float32)
        for name, vertices in displaced.items()
    }
    return nominal[chosen].astype(np.float32), moved


def direction(
    model: PointNet, normal: list[np.ndarray], damaged: list[np.ndarray], normalize: bool
) -> float:
    """AUROC of the Chamfer score, damaged (positive) against normal."""
    _, cd_normal = predict_pointnet(model, normal, normalize=normalize)
    _, cd_damaged = predict_pointnet(model, damaged, normalize=normalize)
    scores = np.concatenate([cd_normal, cd_damaged])
    return auroc(scores, np.r_[np.zeros(len(normal), bool), np.ones(len(damaged), bool)])


@torch.inference_mode()
def chamfer_terms(
    model: PointNet, clouds: list[np.ndarray], normalize: bool
) -> tuple[float, float]:
    """Mean input-to-reconstruction and reconstruction-to-input nearest-neighbour distances."""
    x = torch.from_numpy(np.stack([canonical_resample(c, model.config.n_points) for c in clouds]))
    x = normalize_clouds(x)[0] if normalize else x
    reconstruction = model(x).reconstruction
    assert reconstruction is not None  # probes use multi-output models
    d = torch.cdist(x, reconstruction)
    return float(d.min(2).values.mean()), float(d.min(1).values.mean())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.thesis.probes", description=__doc__
    )
    parser.add_argument("--per-object", type=int, default=60, help="training clouds per object")
    parser.add_argument("--test-per-object", type=int, default=25)
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--report", type=int, nargs="+", default=[5, 10, 20, 30])
    parser.add_argument("--points", type=int, default=512, help="reconstructed points")
    parser.add_argument("--depth", type=float, default=THESIS_DAMAGE_DEPTH_FRACTION)
    parser.add_argument("--normalize", action="store_true", help="unit-size clouds (old runs)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    k, norm = args.test_per_object, args.normalize
    normal, damaged = make_clouds("random", k, 1, 2048), make_clouds("damaged", k, 2, 2048)
    pairs = [
        paired_slices(LABELS[i % 4], np.random.default_rng([7, i]), 2048, args.depth)
        for i in range(4 * k)
    ]
    nominal = [p[0] for p in pairs]
    displaced, raised = [p[1]["inward"] for p in pairs], [p[1]["raised"] for p in pairs]

    def report(epoch: int, model: PointNet) -> None:
        if epoch not in args.report:
            return
        line = {
            "reproduction": direction(model, normal, damaged, norm),
            "paired": direction(model, nominal, displaced, norm),
            "paired-raised": direction(model, nominal, raised, norm),
        }
        model.train()
        line["bn-train"] = direction(model, normal, damaged, norm)
        model.eval()
        to_rec, to_in = chamfer_terms(model, normal, norm)
        figures = ", ".join(f"{name} {value:.3f}" for name, value in line.items())
        print(f"epoch {epoch}: AUROC {figures}; normal CD terms {to_rec:.3f} + {to_in:.3f}")
        sys.stdout.flush()

    clouds = make_clouds("random", args.per_object, 0, 2048)
    fit_pointnet(
        clouds,
        np.arange(len(clouds)) % 4,
        np.ones(len(clouds), bool),
        tuned_config(n_points=args.points),
        args.epochs,
        show_progress=False,
        normalize=norm,
        after_epoch=report,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
