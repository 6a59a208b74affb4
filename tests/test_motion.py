"""The DeepMimic motion reader: interpolation, velocities, wrap cycles, and clear errors on malformed files."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shared_data import DEEPMIMIC, requires_deepmimic

from mjhumanoid.motion import Clip, MotionFormatError, available_clips, clip_path


def _check_clips_load(paths, layout) -> None:
    for path in paths:
        clip = Clip.load(path, layout)
        assert clip.cycle_time == pytest.approx(clip.durations[:-1].sum())
        q = clip.qpos(np.linspace(0, 2 * clip.cycle_time, 17))
        assert np.all(np.isfinite(q))
        for adr in [3] + [layout.qpos_adr[i] for i in layout.of_kind("ball")]:
            np.testing.assert_allclose(np.linalg.norm(q[:, adr : adr + 4], axis=1), 1.0, atol=1e-12)


def test_every_shipped_clip_loads(layout):
    names = available_clips()
    assert {"walk", "jump", "spinkick", "backflip", "kick", "spin"} <= set(names)
    assert len(names) >= 13
    _check_clips_load([clip_path(n) for n in names], layout)


@requires_deepmimic
def test_every_shared_clip_loads(layout):
    paths = sorted((DEEPMIMIC / "motions").glob("humanoid3d_*.txt"))
    assert len(paths) >= 15
    _check_clips_load(paths, layout)


def test_frames_are_reproduced_at_their_times(layout):
    clip = Clip.load("walk", layout)
    starts = np.concatenate([[0.0], np.cumsum(clip.durations[:-1])])
    for k in (0, 5, 17):
        np.testing.assert_allclose(clip.pose(starts[k]), clip.frames[k, 1:], atol=1e-12)


@pytest.mark.parametrize("name", ["walk", "backflip", "spinkick", "roll"])
def test_velocity_is_the_derivative_of_position(physics, layout, name):
    """qvel(t) equals MuJoCo's finite difference of qpos inside a frame interval (slerp has constant rate)."""
    clip = Clip.load(name, layout)
    rng = np.random.default_rng(0)
    h = 1e-6
    for t in rng.uniform(0, 3 * clip.cycle_time, 20):
        _, seg, frac = clip._locate(t)
        if not 1e-3 < frac < 1 - 1e-3:
            continue
        v = np.zeros(physics.model.nv)
        mujoco.mj_differentiatePos(physics.model.ptr, v, 2 * h, clip.qpos(t - h), clip.qpos(t + h))
        np.testing.assert_allclose(clip.qvel(t), v, atol=1e-5)
        qpos, qvel = clip.reference(t)
        np.testing.assert_allclose(qpos, clip.qpos(t), atol=1e-12)
        np.testing.assert_allclose(qvel, clip.qvel(t), atol=1e-9)


def test_wrap_cycles_displace_the_root_horizontally(layout):
    clip = Clip.load("walk", layout)
    assert clip.loop == "wrap"
    t = 0.37
    a, b = clip.qpos(t), clip.qpos(t + 2 * clip.cycle_time)
    np.testing.assert_allclose(b[7:], a[7:], atol=1e-12)
    offset = clip.frames[-1, 1:4] - clip.frames[0, 1:4]
    np.testing.assert_allclose(b[0:2] - a[0:2], 2 * np.array([offset[0], -offset[2]]), atol=1e-12)
    assert b[2] == pytest.approx(a[2])  # no vertical drift, as DeepMimic
    assert clip.phase(t + 2 * clip.cycle_time) == pytest.approx(clip.phase(t))


def test_unknown_name_lists_the_clips(layout):
    with pytest.raises(KeyError, match="walk"):
        Clip.load("moonwalk", layout)


def _write(tmp_path: Path, data) -> Path:
    path = tmp_path / "clip.txt"
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def _walk_json() -> dict:
    return json.loads(clip_path("walk").read_text())


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: "{ not json", "not valid JSON"),
        (lambda d: {**d, "Loop": "bounce"}, "'Loop' must be one of"),
        (lambda d: {**d, "Frames": d["Frames"][:1]}, "at least 2 frames"),
        (lambda d: {**d, "Frames": d["Frames"][:3] + [d["Frames"][3][:-1]]}, "frame 3 has 43 entries"),
        (lambda d: {**d, "Frames": d["Frames"][:2] + [[math.nan] + d["Frames"][2][1:]]},
         "frame 2 holds a non-finite"),
        (lambda d: {**d, "Frames": [[-0.1] + d["Frames"][0][1:]] + d["Frames"][1:]}, "frame 0 has duration -0.1"),
        (lambda d: {**d, "Frames": d["Frames"][:4] + [d["Frames"][4][:8] + [0, 0, 0, 0] + d["Frames"][4][12:]]},
         "frame 4 has a zero quaternion"),
        (lambda d: {**d, "Frames": d["Frames"][:1] + [[0.03] + ["x"] * 43]},
         "frame 1 holds a non-finite or non-numeric"),
    ],
)
def test_malformed_files_fail_naming_file_and_frame(tmp_path, layout, mutate, message):
    path = _write(tmp_path, mutate(_walk_json()))
    with pytest.raises(MotionFormatError, match=message) as err:
        Clip.load(path, layout)
    assert str(path) in str(err.value)


_json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=5),
    lambda children: st.lists(children, max_size=50) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=200,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=_json_values)
def test_garbage_json_fails_with_a_format_error(tmp_path, layout, data):
    path = _write(tmp_path, json.dumps(data))
    with pytest.raises(MotionFormatError):
        Clip.load(path, layout)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    frames=st.lists(
        st.lists(st.floats(min_value=-10, max_value=10, allow_nan=False), min_size=44, max_size=44),
        min_size=2,
        max_size=6,
    ),
    durations=st.lists(st.floats(min_value=1e-3, max_value=1.0), min_size=6, max_size=6),
)
def test_random_frames_load_or_fail_clearly(tmp_path, layout, frames, durations):
    for frame, d in zip(frames, durations):
        frame[0] = d
    path = _write(tmp_path, {"Loop": "wrap", "Frames": frames})
    try:
        clip = Clip.load(path, layout)
    except MotionFormatError as err:
        assert "zero quaternion" in str(err) and str(path) in str(err)
        return
    t = np.linspace(-1, 3 * clip.cycle_time, 11)
    assert np.all(np.isfinite(clip.qpos(t))) and np.all(np.isfinite(clip.qvel(t)))


def test_a_motion_value_written_as_a_400_digit_integer_is_a_format_error_naming_the_frame(tmp_path, layout):
    data = _walk_json()
    data["Frames"][0] = data["Frames"][0][1:]  # its duration goes back in as the integer 99...9
    text = json.dumps(data).replace('"Frames": [[', '"Frames": [[' + "9" * 400 + ", ", 1)
    path = _write(tmp_path, text)
    with pytest.raises(MotionFormatError, match=r"frame 0 holds a non-finite or non-numeric value inf"):
        Clip.load(path, layout)


def test_a_deeply_nested_motion_file_is_a_format_error_not_a_recursion_error(tmp_path, layout):
    path = _write(tmp_path, '{"Loop": "wrap", "Frames": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(MotionFormatError, match=r"clip\.txt: JSON nested 100001 deep, beyond the 64"):
        Clip.load(path, layout)


def test_a_motion_path_that_is_a_directory_or_a_fifo_says_what_it_is(tmp_path, layout):
    folder = tmp_path / "clip.txt"
    folder.mkdir()
    with pytest.raises(MotionFormatError, match=r"clip\.txt is a directory, not a regular file"):
        Clip.load(folder, layout)
    fifo = tmp_path / "pipe.txt"
    os.mkfifo(fifo)
    with pytest.raises(MotionFormatError, match=r"pipe\.txt is a FIFO \(named pipe\), not a regular file"):
        Clip.load(fifo, layout)
    with pytest.raises(FileNotFoundError, match=r"missing\.txt does not exist"):
        Clip.load(tmp_path / "missing.txt", layout)


def test_a_catalogue_that_nests_too_deep_or_is_a_fifo_fails_clearly(tmp_path):
    from mjhumanoid.catalogue import load_catalogue

    deep = tmp_path / "c.json"
    deep.write_text('{"skills": ' + "[" * 5000 + "]" * 5000 + "}")
    with pytest.raises(ValueError, match=r"c\.json: JSON nested 5001 deep"):
        load_catalogue(deep)
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match=r"pipe\.json is a FIFO"):  # refused without waiting for a writer
        load_catalogue(fifo)
