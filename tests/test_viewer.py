"""python -m mjhumanoid.viewer: dm_control's viewer opens on a real (virtual) display with an expert acting."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not (shutil.which("Xvfb") and shutil.which("xdotool")),
                                reason="needs Xvfb and xdotool (scripts/setup_env.sh installs them)")
DISPLAY = ":97"


def _screenshot() -> np.ndarray:
    from PIL import ImageGrab

    return np.asarray(ImageGrab.grab(xdisplay=DISPLAY).convert("RGB"), dtype=np.int16)


def _wait_for_window(viewer: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert viewer.poll() is None, f"the viewer exited with {viewer.returncode}: {viewer.stderr.read()}"
        found = subprocess.run(["xdotool", "search", "--onlyvisible", "--name", "."], capture_output=True,
                               text=True, env={**os.environ, "DISPLAY": DISPLAY})
        if found.stdout.strip():
            return
        time.sleep(0.5)
    pytest.fail("no viewer window appeared")


@pytest.mark.slow
def test_viewer_shows_the_humanoid_and_plays_the_expert_when_unpaused(tmp_path):
    xvfb = subprocess.Popen(["Xvfb", DISPLAY, "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    env.update(DISPLAY=DISPLAY, PYTHONPATH=str(ROOT))
    viewer = None
    try:
        time.sleep(1.0)
        viewer = subprocess.Popen([sys.executable, "-m", "mjhumanoid.viewer", "backflip", "--expert", "deepmimic"],
                                  env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _wait_for_window(viewer, timeout=120)
        time.sleep(5.0)  # first frames drawn
        paused = _screenshot()
        assert paused.std() > 10, "the window is blank"
        subprocess.run(["xdotool", "search", "--onlyvisible", "--name", ".", "windowfocus", "--sync", "key",
                        "space"], env={**os.environ, "DISPLAY": DISPLAY}, check=True, timeout=30)
        time.sleep(5.0)  # the viewer starts paused; space runs the policy
        playing = _screenshot()
        assert viewer.poll() is None, viewer.stderr.read()
        changed = np.abs(playing - paused).max(axis=-1) > 30
        assert changed.mean() > 0.005, "nothing moved after unpausing: the expert does not act"
    finally:
        if viewer is not None:
            viewer.kill()
            viewer.wait()
        xvfb.kill()
        xvfb.wait()


def test_viewer_without_a_display_points_to_the_video_command(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = str(ROOT)
    run = subprocess.run([sys.executable, "-m", "mjhumanoid.viewer", "backflip"], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode != 0
    assert "mjhumanoid-render" in run.stderr
