"""Off-screen rendering: a process forked after its parent made a GL context gets an error."""

import os
import subprocess
import sys

import numpy as np
import pytest

FORK_AFTER_RENDER = """
import os
import inspect_env
from inspect_env import build_station, load_layout
from inspect_env.render import StationRenderer

station = build_station(load_layout("gateway-mock", check_visibility=False))
StationRenderer(32, 24).render(station)
pid = os.fork()
if pid == 0:
    try:
        StationRenderer(32, 24).render(station)
    except RuntimeError as error:
        print(error, flush=True)
        os._exit(0)
    os._exit(1)
_, status = os.waitpid(pid, 0)
raise SystemExit(os.waitstatus_to_exitcode(status))
"""


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_render_in_a_child_forked_after_the_parent_rendered_raises_instead_of_hanging():
    try:
        done = subprocess.run(
            [sys.executable, "-c", FORK_AFTER_RENDER],
            capture_output=True,
            text=True,
            timeout=90,
            env={**os.environ, "MUJOCO_GL": "egl"},
        )
    except subprocess.TimeoutExpired:
        pytest.fail("the forked child's first render hung")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "'forkserver' or 'spawn'" in done.stdout and "forked from process" in done.stdout


def test_captions_write_on_large_frames_only():
    from inspect_env.env.frames import caption
    from inspect_env.render import add_caption

    text = caption(3, 20, 1, 2, 4, 0.5)
    assert text.startswith("scan 3 of 20") and "sites found 1/2" in text
    assert "open detections 4" in text and "coverage 50 %" in text
    frame = np.full((480, 640, 3), 255, np.uint8)
    out = add_caption(frame, text)
    assert out.shape == frame.shape and (out[:20] != 255).any() and (out[40:] == 255).all()
    small = np.zeros((48, 64, 3), np.uint8)
    assert add_caption(small, text) is small
