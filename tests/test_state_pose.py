"""StatePose inverts Physics.deepmimic_state on real clip poses, and integrates heading and xy over a clip."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mjhumanoid.motion import Clip
from mjhumanoid.physics import Physics
from mjhumanoid.state_pose import StatePose

CLIPS = ["walk", "spinkick", "backflip", "roll", "cartwheel"]


@pytest.fixture(scope="module")
def own_physics() -> Physics:
    return Physics.from_scene()


@pytest.fixture(scope="module")
def state_pose(own_physics) -> StatePose:
    return StatePose(own_physics.model.ptr)


def _states(physics: Physics, clip: Clip, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States, qpos and root headings of the clip at the given times."""
    states, qpos, headings = [], [], []
    for t in times:
        q, v = clip.reference(float(t))
        physics.set_clip_state(q, v)
        states.append(physics.deepmimic_state(clip.phase(float(t))))
        qpos.append(q)
        m = physics.data.xmat[physics.layout.body_id[0]]
        headings.append(np.arctan2(m[3], m[0]))
    return np.array(states), np.array(qpos), np.unwrap(headings)


def _assert_same_qpos(layout, got: np.ndarray, want: np.ndarray, atol: float) -> None:
    """Equal positions and hinge angles; quaternions equal up to sign."""
    np.testing.assert_allclose(got[..., 0:3], want[..., 0:3], atol=atol)
    for adr in [3] + [int(layout.qpos_adr[i]) for i in layout.of_kind("ball")]:
        dot = np.abs(np.sum(got[..., adr : adr + 4] * want[..., adr : adr + 4], axis=-1))
        np.testing.assert_allclose(dot, 1.0, atol=atol)
    hinges = [int(layout.qpos_adr[i]) for i in layout.of_kind("hinge")]
    np.testing.assert_allclose(got[..., hinges], want[..., hinges], atol=atol)


@pytest.mark.parametrize("name", CLIPS)
def test_round_trip_recovers_the_clip_pose(own_physics, state_pose, name):
    layout = own_physics.layout
    clip = Clip.load(name, layout)
    times = np.random.default_rng(0).uniform(0, 2 * clip.cycle_time, 12)
    states, qpos, headings = _states(own_physics, clip, times)
    back = state_pose.qpos(states, heading=headings, xy=qpos[:, 0:2])
    _assert_same_qpos(layout, back, qpos, atol=1e-9)
    # Without heading and xy: the root faces +x at the origin, and the pose part of the state is unchanged.
    for state, q, v in zip(states, state_pose.qpos(states), clip.qvel(times)):
        own_physics.set_clip_state(q, v)
        np.testing.assert_allclose(own_physics.deepmimic_state(state[0])[1:107], state[1:107], atol=1e-9)
        assert np.allclose(q[0:2], 0.0)
        m = own_physics.data.xmat[own_physics.layout.body_id[0]]
        assert abs(np.arctan2(m[3], m[0])) < 1e-9


def test_generated_quaternions_are_normalised(own_physics, state_pose):
    clip = Clip.load("spinkick", own_physics.layout)
    states, qpos, headings = _states(own_physics, clip, np.array([0.1, 0.4, 0.7]))
    scaled = states.copy()
    pose = scaled[:, 2:107].reshape(3, 15, 7)
    pose[:, :, 3:7] *= np.random.default_rng(1).uniform(0.5, 2.0, (3, 15, 1))
    back = state_pose.qpos(scaled, heading=headings, xy=qpos[:, 0:2])
    _assert_same_qpos(own_physics.layout, back, qpos, atol=1e-9)


@pytest.mark.parametrize("name", ["walk", "spinkick", "backflip", "cartwheel"])
def test_trajectory_integrates_heading_and_position(own_physics, state_pose, name):
    """Sampled mid-frame, the clip's finite-difference velocities integrate back to its root path over a cycle."""
    layout = own_physics.layout
    clip = Clip.load(name, layout)
    dt = float(clip.durations[0])
    times = 0.5 * dt + np.arange(0.0, clip.cycle_time - dt, dt)
    states, qpos, headings = _states(own_physics, clip, times)
    assert np.ptp(headings) > 0.05 or name == "walk"  # the clip turns, so a constant heading would fail
    traj = state_pose.trajectory(states, dt, heading=headings[0], xy=qpos[0, 0:2])
    _assert_same_qpos(layout, traj, qpos, atol=5e-3)
    got_headings = []
    for q in traj:
        own_physics.data.qpos[:] = q
        mujoco.mj_kinematics(own_physics.model.ptr, own_physics.data.ptr)
        m = own_physics.data.xmat[own_physics.layout.body_id[0]]
        got_headings.append(np.arctan2(m[3], m[0]))
    np.testing.assert_allclose(np.unwrap(got_headings), headings, atol=1e-3)


def test_bad_input_is_refused(own_physics, state_pose):
    clip = Clip.load("walk", own_physics.layout)
    states, _, _ = _states(own_physics, clip, np.array([0.0, 0.1]))
    with pytest.raises(ValueError, match="shape"):
        state_pose.qpos(states[:, :196])
    with pytest.raises(ValueError, match="non-finite"):
        state_pose.qpos(np.where(np.arange(197) == 5, np.nan, states[0]))
    zero = states[0].copy()
    zero[2 + 7 * 3 + 3 : 2 + 7 * 3 + 7] = 0.0
    with pytest.raises(ValueError, match="zero quaternion"):
        state_pose.qpos(zero)
    with pytest.raises(ValueError, match="dt"):
        state_pose.trajectory(states, 0.0)
    with pytest.raises(ValueError, match="sequence"):
        state_pose.trajectory(states[0], 1 / 30)
