"""Stable PD: one physics update from the same state and action equals pybullet's STABLE_PD_CONTROL update.

Away from the floor (character lifted 1 m) nothing but the PD controller and the rigid-body dynamics acts, so
the two simulators must agree to float precision, with the policy's action and with random actions that drive
many joints into their torque limits.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pybullet_bridge import mujoco_state

import mjhumanoid
from mjhumanoid.experts import DeepMimicPolicy
from mjhumanoid.motion import clip_path
from mjhumanoid.stable_pd import deepmimic_capsule_inertia
from mjhumanoid.tasks import ACTION_MAX, ACTION_MIN
from pybullet_reference import PybulletDeepMimic

LIFT = 1.0  # m, clear of the floor


@pytest.mark.parametrize("skill", ["walk", "backflip", "spinkick"])
def test_one_update_in_the_air_equals_pybullet(skill):
    env = mjhumanoid.load(skill, task_kwargs={"rsi": False})
    env.reset()
    phys, layout = env.physics, env.physics.layout
    policy = DeepMimicPolicy.from_skill(skill)
    rng = np.random.default_rng(0)
    clipped = []
    with PybulletDeepMimic(str(clip_path(skill))) as pb:
        for t in np.linspace(0.05, 0.9 * pb.cycle_time, 3):
            for kind in ("policy", "random"):
                pb.set_time(float(t))
                ps = pb.physical_state()
                ps["base_pos"][1] += LIFT
                pb.set_physical_state(ps)
                if kind == "policy":
                    with torch.no_grad():
                        action = policy(torch.as_tensor(pb.state(), dtype=torch.float32)).double().numpy()
                else:
                    action = rng.uniform(ACTION_MIN, ACTION_MAX)
                phys.set_clip_state(*mujoco_state(ps, layout))
                pb.step(action, n_updates=1)
                want_qpos, want_qvel = mujoco_state(pb.physical_state(), layout)
                phys.set_pd_targets(action)
                phys.step(1)
                assert phys.data.ncon == 0
                scale = np.maximum(1.0, np.abs(want_qvel))
                np.testing.assert_array_less(np.abs(phys.data.qvel - want_qvel) / scale, 2e-4)
                np.testing.assert_allclose(phys.data.qpos, want_qpos, atol=1e-5)
                limits = phys.model.actuator_ctrlrange[:, 1]
                clipped.append(np.mean(np.isclose(np.abs(phys.data.actuator_force), limits)))
    assert max(clipped) > 0.3  # the random actions did exercise the torque limits


def test_torques_stay_within_deepmimic_limits():
    env = mjhumanoid.load("backflip", task_kwargs={"random": 3})
    env.reset()
    rng = np.random.default_rng(1)
    for _ in range(5):
        env.step(rng.uniform(ACTION_MIN, ACTION_MAX))
        force, limits = env.physics.data.actuator_force, env.physics.model.actuator_ctrlrange
        assert np.all(force >= limits[:, 0] - 1e-9) and np.all(force <= limits[:, 1] + 1e-9)


def test_capsule_inertia_tends_to_the_solid_limits():
    # A capsule with no cylinder is a solid sphere; a long thin one a rod of the same mass.
    across, along = deepmimic_capsule_inertia(2.0, 0.1, 0.0)
    assert across == pytest.approx(0.4 * 2.0 * 0.01) and along == pytest.approx(0.4 * 2.0 * 0.01)
    across, _ = deepmimic_capsule_inertia(2.0, 1e-4, 1.0)
    assert across == pytest.approx(2.0 / 12.0, rel=1e-3)


def test_substeps_one_at_a_time_equal_one_compiled_call():
    # Physics.step runs all substeps in one compiled call, or one call per substep when a root wrench hook is
    # set (the root assist); with a zero wrench the two must give the same trajectory, bit for bit.
    def rollout(hook):
        env = mjhumanoid.load("walk", task_kwargs={"random": 2})
        env.reset()
        env.physics.root_wrench = hook
        rng = np.random.default_rng(0)
        for _ in range(10):
            env.step(rng.uniform(ACTION_MIN, ACTION_MAX))
        return env.physics.data.qpos.copy(), env.physics.data.qvel.copy()

    plain, hooked = rollout(None), rollout(lambda physics: np.zeros(6))
    np.testing.assert_array_equal(plain[0], hooked[0])
    np.testing.assert_array_equal(plain[1], hooked[1])


def test_root_wrench_hook_acts_before_every_physics_step():
    def rise(hook):
        env = mjhumanoid.load("walk", task_kwargs={"random": 2}, environment_kwargs={"time_limit": 1.0})
        env.reset()
        env.physics.root_wrench = hook
        action = env.physics.pd_targets_as_action(env.physics.data.qpos)
        for _ in range(3):
            env.step(action)
        return env.physics.data.qvel[2]

    times = []

    def lift(physics):
        times.append(float(physics.data.time))
        return np.array([0.0, 0.0, 2000.0, 0.0, 0.0, 0.0])  # N, upward, on the root: 4.5x the weight

    lifted, plain = rise(lift), rise(None)
    np.testing.assert_allclose(np.diff(times), 1 / 240, rtol=1e-6)  # called once per physics step, 24 in all
    assert len(times) == 24
    assert lifted - plain > 2.0  # (2000 - 441) N for 0.1 s on the 45 kg character: about 3.5 m/s
