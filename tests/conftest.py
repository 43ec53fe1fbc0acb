"""Shared fixtures: the shipped layout and a damaged default station, built once per session."""

import numpy as np
import pytest

from inspect_env import DamageConfig, build_station, load_layout
from inspect_env.viewpoints import find_view


@pytest.fixture(scope="session")
def gateway():
    return load_layout("gateway-mock")


@pytest.fixture(scope="session")
def station(gateway):
    """gateway-mock with three medium damage sites (seed 0); tests must leave the arm at home."""
    world = build_station(gateway, DamageConfig(n_sites=3, tier="medium"), seed=0)
    yield world
    world.set_arm(world.kinematics.home)


@pytest.fixture(scope="session")
def site_views(station):
    """Joint vectors viewing each damage site of ``station`` (None where unreachable)."""
    return [find_view(station, s.center_world, s.normal_world) for s in station.sites]


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="module")
def torch_one_thread():
    """Run torch on one thread: two threads on two cores shared with other jobs can be 100x
    slower (every parallel region waits for a descheduled thread)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
