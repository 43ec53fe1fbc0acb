"""Stacked MLPs: one batched product a layer gives every member's own output and gradient."""

import pytest
import torch
from torch import nn

from detector.patch_model import mlp
from detector.stacked_mlp import StackedMLP

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _member(seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(mlp([6, 8, 8], norm=False), nn.Linear(8, 3))  # the shape head's form


def test_stacked_members_give_each_members_output_and_gradient():
    members = [_member(s) for s in range(3)]
    stacked = StackedMLP(members)
    assert len(stacked) == 3
    x = torch.randn(3, 5, 6)
    out = stacked(x)
    assert out.shape == (3, 5, 3)
    for e, member in enumerate(members):
        torch.testing.assert_close(out[e], member(x[e]))
    # a loss summed over members gives member e the gradient of its own loss alone
    target = torch.randint(0, 3, (3, 5))
    torch.nn.functional.cross_entropy(
        out.flatten(0, 1), target.flatten(), reduction="sum"
    ).backward()
    torch.nn.functional.cross_entropy(members[1](x[1]), target[1], reduction="sum").backward()
    first = [m for m in members[1].modules() if isinstance(m, nn.Linear)][0]
    torch.testing.assert_close(stacked.weights[0].grad[1], first.weight.grad.t())


def test_copy_to_writes_the_stacked_weights_back():
    stacked = StackedMLP([_member(0), _member(1)])
    with torch.no_grad():
        for p in stacked.parameters():
            p.add_(1.0)
    targets = [_member(5), _member(6)]
    stacked.copy_to(targets)
    x = torch.randn(2, 4, 6)
    out = stacked(x)
    for e, target in enumerate(targets):
        torch.testing.assert_close(out[e], target(x[e]))
    with pytest.raises(ValueError, match="needs 2 MLPs, got 1"):
        stacked.copy_to(targets[:1])


def test_members_of_other_shapes_or_layers_are_refused():
    with pytest.raises(ValueError, match="at least one MLP"):
        StackedMLP([])
    wider = nn.Sequential(mlp([6, 9, 8], norm=False), nn.Linear(8, 3))
    with pytest.raises(ValueError, match="same layer shapes"):
        StackedMLP([_member(0), wider])
    normed = nn.Sequential(mlp([6, 8], norm=True), nn.Linear(8, 3))
    with pytest.raises(ValueError, match="a ReLU between consecutive ones"):
        StackedMLP([normed])
    relu_last = mlp([6, 8, 3], norm=False)  # a ReLU after the output layer
    with pytest.raises(ValueError, match="a ReLU between consecutive ones"):
        StackedMLP([relu_last])
