"""Tests of the headless driver for pybullet's DeepMimic humanoid3d env (the reference implementation)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pybullet_data
import pytest

from pybullet_reference import FALL_CONTACT_BODIES, PybulletDeepMimic, load_reference_modules

WALK = Path(pybullet_data.getDataPath()) / "data" / "motions" / "humanoid3d_walk.txt"
#: DeepMimic's 12 non-fixed joints in clip order: 4 = quaternion (w, x, y, z in the clip), 1 = angle.
JOINT_SIZES = (4, 4, 4, 1, 4, 4, 1, 4, 1, 4, 4, 1)


@pytest.fixture
def ref() -> Iterator[PybulletDeepMimic]:
    with PybulletDeepMimic(WALK) as r:
        yield r


def clip_action(frame: np.ndarray) -> np.ndarray:
    """A clip frame's joint rotations as the 36-D action: angle-axis (angle, axis) per ball joint, angle per hinge."""
    action: list[float] = []
    values = iter(frame[8:])
    for size in JOINT_SIZES:
        if size == 1:
            action.append(float(next(values)))
            continue
        w, *xyz = (float(next(values)) for _ in range(4))
        v = np.array(xyz)
        s = float(np.linalg.norm(v))
        axis = v / s if s > 1e-12 else np.array([1.0, 0.0, 0.0])
        action += [2.0 * math.atan2(s, w), *axis]
    return np.array(action)


def walk_frames() -> np.ndarray:
    return np.array(json.loads(WALK.read_text())["Frames"])


def test_gym_free_import() -> None:
    mods = load_reference_modules()
    assert hasattr(mods.env, "PyBulletDeepMimicEnv")
    assert hasattr(mods.humanoid_stable_pd, "HumanoidStablePD")


def test_state_layout(ref: PybulletDeepMimic) -> None:
    assert ref.humanoid._fall_contact_body_parts == list(FALL_CONTACT_BODIES)
    for t in (0.0, 0.37, 1.9):
        ref.set_time(t)
        s = ref.state()
        assert s.shape == (197,) and s.dtype == np.float64 and np.isfinite(s).all()
        assert s[0] == pytest.approx(math.fmod(t / ref.cycle_time, 1.0), abs=1e-12)
        # getState goes through pybullet's float32 transform helpers: root height agrees to ~1e-7.
        assert s[1] == pytest.approx(ref.physical_state()["base_pos"][1], abs=1e-6)
        assert 0.7 < s[1] < 1.0


def test_reward_after_set_time_is_one(ref: PybulletDeepMimic) -> None:
    # Sim and kin models sit on the same pose and velocity; only the float32 rounding of
    # getDifferenceQuaternion (w = 0.99999994 -> ~7e-4 rad per joint) keeps it a hair below 1.
    for t in (0.0, 0.1, 0.37, 0.9, 2.5):
        ref.set_time(t)
        assert 1.0 - 1e-6 < ref.reward() <= 1.0
        ref.step(clip_action(walk_frames()[0]))  # set_time must not depend on what ran before


def test_physical_state_round_trip(ref: PybulletDeepMimic) -> None:
    ref.set_time(0.2)
    for _ in range(3):
        ref.step(clip_action(walk_frames()[10]))
    ps = ref.physical_state()
    assert {k: v.shape for k, v in ps.items()} == {
        "base_pos": (3,),
        "base_orn": (4,),
        "base_lin_vel": (3,),
        "base_ang_vel": (3,),
        "joint_pos": (36,),
        "joint_vel": (28,),
    }
    links = ref.link_states()
    with PybulletDeepMimic(WALK) as other:
        other.set_time(0.9)
        other.set_physical_state(ps)
        back = other.physical_state()
        for key, value in ps.items():
            np.testing.assert_allclose(back[key], value, rtol=0, atol=1e-12, err_msg=key)
        np.testing.assert_allclose(other.link_states(), links, rtol=0, atol=1e-12)


def test_link_states_and_inertias(ref: PybulletDeepMimic) -> None:
    links = ref.link_states()
    assert links.shape == (15, 13)
    np.testing.assert_allclose(np.linalg.norm(links[:, 3:7], axis=1), 1.0, atol=1e-9)
    inertia, mass = ref.inertias()
    assert inertia.shape == (15, 3) and mass.shape == (15,)
    assert mass.sum() == pytest.approx(45.0)
    # pybullet derives inertia from the collision shape (root: sphere r = 0.36 x 0.25), not the URDF's 0.1.
    np.testing.assert_allclose(inertia[0], 0.4 * 6.0 * 0.09**2, rtol=1e-9)


def test_control_cadence(ref: PybulletDeepMimic) -> None:
    counts = []
    for _ in range(16):
        t0 = ref.time
        ref.step(clip_action(walk_frames()[0]))
        counts.append(ref.last_num_updates)
        assert ref.time == pytest.approx(t0 + ref.last_num_updates / 240.0, abs=1e-12)
    # need_new_action fires when t >= decision + 1/30; the summed 1/240 steps mostly fall just short.
    assert set(counts) == {8, 9}
    t0 = ref.time
    ref.step(clip_action(walk_frames()[0]), n_updates=8)
    assert ref.last_num_updates == 8 and ref.time == pytest.approx(t0 + 8 / 240.0, abs=1e-12)


def test_clip_pose_tracking_stays_upright(ref: PybulletDeepMimic) -> None:
    # Open-loop tracking of the clip is not balanced: from t = 0 the walk falls and a wrist hits the
    # ground at t = 0.883 s. The first half second is tracked well.
    frames = walk_frames()
    dt = frames[0][0]
    ref.set_time(0.0)
    while ref.time < 0.5:
        target = frames[round((ref.time + 1.0 / 30.0) / dt) % (len(frames) - 1)]
        state, reward, done = ref.step(clip_action(target))
        assert not done
        assert state[1] > 0.8
        assert reward > 0.6


def test_deterministic() -> None:
    rng = np.random.default_rng(0)
    actions = clip_action(walk_frames()[5]) + 0.2 * rng.standard_normal((20, 36))
    with PybulletDeepMimic(WALK) as a, PybulletDeepMimic(WALK) as b:
        a.set_time(0.3)
        b.set_time(0.3)
        first = []
        for action in actions:
            sa, ra, da = a.step(action)
            sb, rb, db = b.step(action)
            assert np.array_equal(sa, sb) and ra == rb and da == db
            first.append(sa)
        assert np.array_equal(a.link_states(), b.link_states())
        a.set_time(0.3)  # a replay on a used instance is bit-identical too: set_time leaves no history
        assert all(np.array_equal(a.step(action)[0], s) for action, s in zip(actions, first, strict=True))


def test_close() -> None:
    r = PybulletDeepMimic(WALK)
    with r:
        pass
    assert not r.client.isConnected()
    r.close()
