"""Classification head at metric scale: the component class from a segment's metric
descriptors (:mod:`detector.descriptors`), optionally with the thesis PointNet's global feature.

The PointNet sees clouds normalised to unit size and so cannot tell a large cylinder seen
close up from a flat panel; the descriptors keep the extents and curvatures in metres. The
head is a small MLP; its input standardisation (mean and scale of every input on the training
data) is part of its state dict, so a checkpoint carries all of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
from torch import nn

from detector.descriptors import N_DESCRIPTORS, DescriptorConfig
from detector.patch_model import TupleFields, mlp
from detector.validation import check_bool, check_int

DESCRIPTORS_BEFORE_FOV_CUTS = 46
"""The descriptors a head read when its config did not say (the set before ``fov_cut_*``)."""


@dataclass(frozen=True)
class ShapeHeadConfig(TupleFields):
    """Shape of the classification head (validated)."""

    widths: tuple[int, ...] = (64, 64)
    """Hidden layer widths."""
    use_global_feature: bool = False
    """Also feed the PointNet's max-pooled global feature (width ``global_dim``)."""
    global_dim: int = 512
    """Width of that feature (the classifier's ``feature_dim``); ignored when not used."""
    n_classes: int = 4
    descriptors: DescriptorConfig = field(default_factory=DescriptorConfig)
    n_descriptors: int = N_DESCRIPTORS
    """How many descriptors the head reads: the first of :data:`detector.descriptors.NAMES`
    (new descriptors are appended, so a head trained on fewer keeps its inputs)."""
    members: int = 5
    """MLPs whose class probabilities are averaged, each trained from its own seed (1: a
    single MLP, whose logits are the head's)."""

    def __post_init__(self) -> None:
        if not self.widths or min(self.widths) < 1:
            raise ValueError(f"ShapeHeadConfig.widths must be positive ints, got {self.widths}")
        check_bool("ShapeHeadConfig", "use_global_feature", self.use_global_feature)
        check_int("ShapeHeadConfig", "global_dim", self.global_dim, 1)
        check_int("ShapeHeadConfig", "n_classes", self.n_classes, 2)
        check_int("ShapeHeadConfig", "n_descriptors", self.n_descriptors, 1)
        check_int("ShapeHeadConfig", "members", self.members, 1)
        if self.n_descriptors > N_DESCRIPTORS:
            raise ValueError(
                f"ShapeHeadConfig.n_descriptors must be at most {N_DESCRIPTORS} (the "
                f"descriptors there are), got {self.n_descriptors}"
            )
        if not isinstance(self.descriptors, DescriptorConfig):
            raise ValueError(
                "ShapeHeadConfig.descriptors must be a DescriptorConfig, "
                f"got {type(self.descriptors).__name__}"
            )

    @property
    def n_inputs(self) -> int:
        return self.n_descriptors + (self.global_dim if self.use_global_feature else 0)

    def to_dict(self) -> dict:
        return {**super().to_dict(), "descriptors": asdict(self.descriptors)}

    @classmethod
    def from_dict(cls, data: dict) -> ShapeHeadConfig:
        data = dict(data)
        data["descriptors"] = DescriptorConfig(**data.get("descriptors", {}))
        data["widths"] = tuple(data["widths"])
        data.setdefault("n_descriptors", DESCRIPTORS_BEFORE_FOV_CUTS)  # a config without it
        data.setdefault("members", 1)  # a config written before ensembles
        return cls(**data)


class ShapeHead(nn.Module):
    """Class logits (B, n_classes) from descriptors (B, D) [and global features (B, F)]."""

    input_mean: torch.Tensor
    input_scale: torch.Tensor

    def __init__(self, config: ShapeHeadConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or ShapeHeadConfig()
        self.register_buffer("input_mean", torch.zeros(config.n_inputs))
        self.register_buffer("input_scale", torch.ones(config.n_inputs))
        self.members = nn.ModuleList(
            nn.Sequential(
                mlp([config.n_inputs, *config.widths], norm=False),
                nn.Linear(config.widths[-1], config.n_classes),
            )
            for _ in range(config.members)
        )
        self.register_load_state_dict_pre_hook(_single_mlp_keys)

    @classmethod
    def ensemble(cls, heads: Sequence[ShapeHead]) -> ShapeHead:
        """One head averaging the class probabilities of single-MLP ``heads`` that share a
        config and an input standardisation (trained on the same rows)."""
        if not heads:
            raise ValueError("ensemble: needs at least one head")
        first = heads[0].config
        if any(h.config != first or h.config.members != 1 for h in heads):
            raise ValueError("ensemble: heads must be single MLPs with one config")
        for h in heads[1:]:
            same = torch.equal(h.input_mean, heads[0].input_mean) and torch.equal(
                h.input_scale, heads[0].input_scale
            )
            if not same:
                raise ValueError("ensemble: heads must share their input standardisation")
        out = cls(replace(first, members=len(heads)))
        out.input_mean.copy_(heads[0].input_mean)
        out.input_scale.copy_(heads[0].input_scale)
        for member, head in zip(out.members, heads, strict=True):
            member.load_state_dict(head.members[0].state_dict())
        return out

    def set_standardisation(self, inputs: np.ndarray) -> None:
        """Centre and scale every input by its mean and standard deviation over ``inputs``."""
        x = torch.as_tensor(np.asarray(inputs, dtype=np.float32))
        if x.ndim != 2 or x.shape[1] != self.config.n_inputs:
            raise ValueError(
                f"inputs must have shape (n, {self.config.n_inputs}), got {tuple(x.shape)}"
            )
        self.input_mean.copy_(x.mean(dim=0))
        self.input_scale.copy_(x.std(dim=0).clamp_min(1e-6))

    def inputs(
        self, descriptors: torch.Tensor, global_feature: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The head's input rows (B, n_inputs), before standardisation, from every descriptor
        (B, N_DESCRIPTORS) of :func:`~detector.descriptors.descriptors_batch`."""
        if descriptors.ndim != 2 or descriptors.shape[1] != N_DESCRIPTORS:
            raise ValueError(
                f"descriptors must have shape (B, {N_DESCRIPTORS}), got {tuple(descriptors.shape)}"
            )
        descriptors = descriptors[:, : self.config.n_descriptors]
        if not self.config.use_global_feature:
            return descriptors
        if global_feature is None or global_feature.shape != (
            len(descriptors),
            self.config.global_dim,
        ):
            shape = None if global_feature is None else tuple(global_feature.shape)
            raise ValueError(
                f"global_feature must have shape ({len(descriptors)}, {self.config.global_dim}) "
                f"for this head, got {shape}"
            )
        return torch.cat([descriptors, global_feature], dim=1)

    def standardised(self, inputs: torch.Tensor) -> torch.Tensor:
        """Input rows (B, n_inputs) centred and scaled as the members see them."""
        return (inputs - self.input_mean) / self.input_scale

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """Logits of input rows (B, n_inputs) from :meth:`inputs`: a single MLP's, or the log
        of the members' mean class probabilities."""
        x = self.standardised(inputs)
        if len(self.members) == 1:
            return self.members[0](x)
        probs = torch.stack([torch.softmax(m(x), dim=-1) for m in self.members]).mean(dim=0)
        return probs.log()


def _single_mlp_keys(_: nn.Module, state_dict: dict, prefix: str, *__: object) -> None:
    """Rename a single-MLP head's ``net.*`` entries (written before ensembles) to
    ``members.0.*`` in place."""
    for key in [k for k in state_dict if k.startswith(f"{prefix}net.")]:
        state_dict[f"{prefix}members.0.{key[len(prefix) + 4 :]}"] = state_dict.pop(key)
