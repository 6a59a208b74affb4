"""Offscreen rendering of real clips: tracking camera, labelled panels, VP9 mp4 that reads back, clean exit."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mjhumanoid.motion import Clip
from mjhumanoid.render import (
    HumanoidRenderer,
    grid,
    label_frames,
    render_comparison,
    render_interpolation,
    side_by_side,
    video_format,
    write_video,
)

ROOT = Path(__file__).resolve().parents[1]
W, H = 160, 120


@pytest.fixture(scope="module")
def renderer():
    with HumanoidRenderer(W, H) as r:
        yield r


@pytest.fixture(scope="module")
def walk(layout) -> np.ndarray:
    return Clip.load("walk", layout).qpos(np.arange(0, 4.0, 1 / 30))


def _character_centre_x(renderer: HumanoidRenderer, qpos: np.ndarray) -> float:
    """Mean column of the pixels the character changes (against the same view with it lifted out of sight)."""
    away = qpos.copy()
    away[2] += 100.0
    diff = np.abs(renderer.render_frame(qpos).astype(int) - renderer.render_frame(away).astype(int)).sum(-1)
    cols = np.nonzero(diff > 30)[1]
    assert cols.size > 100, "the character is not in view"
    return float(cols.mean())


def test_camera_tracks_the_root(renderer, walk):
    assert abs(walk[-1, 0] - walk[0, 0]) > 3.0  # the walk leaves any fixed view
    for q in (walk[0], walk[-1]):
        assert abs(_character_centre_x(renderer, q) - W / 2) < 0.15 * W


def test_render_sequence_and_compose_panels(renderer, walk):
    frames = renderer.render(walk[:6])
    assert frames.shape == (6, H, W, 3) and frames.dtype == np.uint8
    assert not np.array_equal(frames[0], frames[5])  # the pose changes
    labelled = label_frames(frames, "demonstration")
    assert (labelled[:, :3] == (frames[:, :3] * 0.35).astype(np.uint8)).all()  # a dark banner
    assert labelled[:, :25].max() > 200 and (labelled[:, 40:] == frames[:, 40:]).all()  # white text, body untouched
    row = side_by_side([frames, frames[:2]], ["demonstration", "generated"])
    assert row.shape == (6, H, 2 * W, 3)
    np.testing.assert_array_equal(row[5, 40:, W:], frames[1, 40:])  # the short clip holds its last frame
    tiles = grid([frames] * 3, ["a", "b", "c"], columns=2)
    assert tiles.shape == (6, 2 * H, 2 * W, 3) and not tiles[:, H:, W:].any()  # the unused tile is black
    with pytest.raises(ValueError, match="one label per panel"):
        side_by_side([frames], ["a", "b"])
    with pytest.raises(ValueError, match="frame size"):
        side_by_side([frames, frames[:, :60]], ["a", "b"])
    with pytest.raises(ValueError, match="qpos must have shape"):
        renderer.render(walk[:, :10])


def test_video_is_vp9_mp4_and_reads_back(renderer, walk, tmp_path):
    assert video_format() == ("vp09", ".mp4")  # this OpenCV build's FFmpeg has libvpx; mp4v would not play
    frames = renderer.render(walk[:15])
    path = write_video(tmp_path / "walk.avi", frames)
    assert path.suffix == ".mp4" and path.stat().st_size > 1000
    cap = cv2.VideoCapture(str(path))
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode()
    read = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        read.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    cap.release()
    assert fourcc.lower() in ("vp09", "vp90") and len(read) == 15  # the decoder names VP9 "VP90"
    assert np.abs(np.array(read, dtype=int) - frames).mean() < 6.0  # lossy, but the same pictures
    odd = write_video(tmp_path / "odd.mp4", frames[:3, :119, :159])
    assert cv2.VideoCapture(str(odd)).get(cv2.CAP_PROP_FRAME_WIDTH) == 160


def test_comparison_and_interpolation_videos(layout, tmp_path):
    clips = {n: Clip.load(n, layout).qpos(np.arange(0, 0.3, 1 / 30)) for n in ("walk", "run", "jump")}
    comparison = render_comparison(tmp_path / "cmp.mp4", clips, width=W, height=H, progress=False)
    cap = cv2.VideoCapture(str(comparison))
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (3 * W, H)
    interpolation = render_interpolation(tmp_path / "interp.mp4", list(clips.values()) * 2,
                                         [0.0, 0.2, 0.4, 0.6, 0.8, (0.5, 0.5)], width=W, height=H)
    cap = cv2.VideoCapture(str(interpolation))
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (3 * W, 2 * H)
    with pytest.raises(ValueError, match="one weight per sequence"):
        render_interpolation(tmp_path / "x.mp4", list(clips.values()), [0.0])


def test_interpreter_exit_is_clean():
    """A renderer left open and one closed twice: nothing on stderr when the interpreter exits."""
    script = (
        "import numpy as np\n"
        "from mjhumanoid.render import HumanoidRenderer\n"
        "open_one = HumanoidRenderer(64, 48)\n"
        "frame = open_one.render_frame(open_one.data.qpos.copy())\n"
        "with HumanoidRenderer(64, 48) as closed:\n"
        "    closed.render_frame(closed.data.qpos.copy())\n"
        "closed.close()\n"
        "print(frame.shape)\n"
    )
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": str(ROOT)}
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=60)
    assert result.returncode == 0 and result.stdout.strip() == "(48, 64, 3)"
    assert result.stderr == ""
