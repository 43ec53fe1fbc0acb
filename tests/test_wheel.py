"""The wheel works on its own, without the source checkout.

The wheel is built from a copy of the checkout's files (``pip wheel --no-build-isolation``,
offline) and installed with ``--no-deps`` into a fresh virtual environment whose only other
packages are this environment's site-packages, added by a ``.pth`` line: the heavy
dependencies are reused, while this environment's editable-install finder (another ``.pth``
there, which a ``.pth`` line does not run) stays out. A subprocess in an empty folder then
makes the env, steps it with the shipped policy and loads the shipped detector, all from the
installed package data. See docs/dev/packaging.md.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import venv
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]

SMOKE = textwrap.dedent(
    """
    import contextlib, io, json, math, sys

    import gymnasium as gym
    import numpy as np

    import agents, assets, detector, inspect_env
    from agents.policies import make_policy
    from agents.rl_policy import SHIPPED
    from inspect_env.__main__ import main

    env = gym.make("InspectStation-v1")
    obs, info = env.reset(seed=0)
    policy = make_policy("ppo")
    policy.reset(env, seed=0)
    action = policy.act(obs)
    obs, reward, terminated, truncated, info = env.step(action)
    cloud = np.random.default_rng(0).normal(size=(256, 3)).astype(np.float32)
    score = detector.load().score(cloud).score
    card_error = io.StringIO()
    with contextlib.redirect_stderr(card_error), contextlib.redirect_stdout(io.StringIO()):
        card_rc = main(["env-card", "--check"])
    print(json.dumps({
        "modules": {m.__name__: m.__file__ for m in (agents, assets, detector, inspect_env)},
        "assets": [str(detector.SHIPPED_MODEL), str(SHIPPED), str(assets.path())],
        "editable": sorted(name for name in sys.modules if "__editable__" in name),
        "obs_valid": bool(env.observation_space.contains(obs)),
        "action": action,
        "n_actions": int(env.action_space.n),
        "reward": float(reward),
        "score": float(score),
        "card_rc": card_rc,
        "card_error": card_error.getvalue(),
    }))
    """
)
"""What a user of the wheel does first; prints what the test checks as one JSON line."""


def _run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kwargs)
    if done.returncode != 0:
        shown = " ".join(arg if "\n" not in arg else "<script>" for arg in cmd)
        pytest.fail(f"{shown} failed:\n{done.stdout}\n{done.stderr}", pytrace=False)
    return done


def checkout_files() -> list[str]:
    """The checkout's files as a clean clone has them, plus new ones not yet committed."""
    if not (ROOT / ".git").exists() or shutil.which("git") is None:
        pytest.skip("not a git checkout: the wheel test builds from the repository's files")
    listed = _run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT)
    return [name for name in listed.stdout.split("\0") if name and (ROOT / name).is_file()]


@pytest.fixture(scope="module")
def build(tmp_path_factory) -> tuple[Path, str]:
    """The wheel built from a copy of the checkout (the tree itself is left as it is) and
    pip's verbose log of the build."""
    work = tmp_path_factory.mktemp("wheel")
    source = work / "source"
    for name in checkout_files():
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, source / name)
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
           "--no-index", "-v", "-w", str(work / "dist"), str(source)]
    log = _run(cmd)
    (wheel,) = (work / "dist").glob("*.whl")
    return wheel, log.stdout + log.stderr


@pytest.fixture(scope="module")
def venv_python(build, tmp_path_factory) -> Path:
    """A fresh venv's interpreter, with the wheel installed and this venv's packages seen."""
    wheel, _ = build
    env_dir = tmp_path_factory.mktemp("venv")
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    purelib = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])
    ours = dict.fromkeys(sysconfig.get_paths()[key] for key in ("purelib", "platlib"))
    (Path(purelib.stdout.strip()) / "dev-venv-packages.pth").write_text("\n".join(ours) + "\n")
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps",
          "--no-index", "--quiet", str(wheel)])
    return python


def test_wheel_builds_without_warnings(build):
    _, log = build
    warnings = sorted(set(re.findall(r"(?:\b\w*Warning\b|DEPRECATION).*", log)))
    assert not warnings, "building the wheel warns:\n" + "\n".join(warnings)


def test_wheel_ships_every_asset(build):
    wheel, _ = build
    shipped = {name for name in zipfile.ZipFile(wheel).namelist() if name.startswith("assets/")}
    assert shipped == {name for name in checkout_files() if name.startswith("assets/")}


def test_installed_wheel_runs_without_the_checkout(venv_python, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env |= {"PYTHONNOUSERSITE": "1", "OMP_NUM_THREADS": "1"}
    done = _run([str(venv_python), "-c", SMOKE], cwd=tmp_path, env=env)
    out = json.loads(done.stdout.strip().splitlines()[-1])

    site = venv_python.parents[1].resolve()
    for name, file in [*out["modules"].items(), *((p, p) for p in out["assets"])]:
        path = Path(file).resolve()
        assert site in path.parents and ROOT not in path.parents, f"{name} comes from {path}"
    assert all(Path(p).is_file() for p in out["assets"][:2])
    assert out["editable"] == []
    assert out["obs_valid"] and 0 <= out["action"] < out["n_actions"]
    assert math.isfinite(out["reward"]) and 0.0 < out["score"] < 1.0
    assert out["card_rc"] == 2 and "source checkout" in out["card_error"]
