"""Several MLPs of one shape trained as one: their layers stacked, one batched product a layer.

An ensemble's members are small (the shape head's are 50-64-64-4), so training them one after
the other pays each optimiser step's fixed cost once per member. Stacked, member ``e``'s
weights are slice ``e`` of every parameter and its rows slice ``e`` of every activation, so
the members stay independent: the summed loss gives each its own gradient, and AdamW works
element by element, so a stacked step is every member's own step.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


def _linears(mlp: nn.Module) -> list[nn.Linear]:
    """The linear layers of an MLP whose leaves are linear layers with one ReLU between
    consecutive ones (and none after the last)."""
    leaves = [m for m in mlp.modules() if not isinstance(m, nn.Sequential)]
    expected = [nn.Linear if i % 2 == 0 else nn.ReLU for i in range(len(leaves))]
    if len(leaves) % 2 == 0 or [type(m) for m in leaves] != expected:
        raise ValueError(
            "StackedMLP: each MLP must be linear layers with a ReLU between consecutive ones"
        )
    return [m for m in leaves if isinstance(m, nn.Linear)]


class StackedMLP(nn.Module):
    """MLPs (linear layers with a ReLU between consecutive ones) of one shape, stacked.

    ``forward`` maps rows (E, B, C_in), member ``e``'s rows at ``[e]``, to (E, B, C_out).
    """

    def __init__(self, mlps: Sequence[nn.Module]) -> None:
        super().__init__()
        if not mlps:
            raise ValueError("StackedMLP: needs at least one MLP")
        layers = [_linears(m) for m in mlps]
        shapes = [[tuple(layer.weight.shape) for layer in member] for member in layers]
        if any(s != shapes[0] for s in shapes):
            raise ValueError("StackedMLP: the MLPs must have the same layer shapes")
        with torch.no_grad():
            self.weights = nn.ParameterList(
                torch.stack([member[i].weight.t() for member in layers]).contiguous()
                for i in range(len(layers[0]))
            )
            self.biases = nn.ParameterList(
                torch.stack([member[i].bias[None] for member in layers]).contiguous()
                for i in range(len(layers[0]))
            )

    def __len__(self) -> int:
        return len(self.weights[0])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(bias, x, weight)
            if i < last:
                x = torch.relu(x)
        return x

    @torch.no_grad()
    def copy_to(self, mlps: Sequence[nn.Module]) -> None:
        """Write member ``e``'s weights into ``mlps[e]`` (MLPs of the stacked shape)."""
        if len(mlps) != len(self):
            raise ValueError(f"StackedMLP.copy_to: needs {len(self)} MLPs, got {len(mlps)}")
        for e, mlp in enumerate(mlps):
            for layer, weight, bias in zip(_linears(mlp), self.weights, self.biases, strict=True):
                layer.weight.copy_(weight[e].t())
                layer.bias.copy_(bias[e, 0])
