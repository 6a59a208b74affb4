"""The compiled root assist: its wrench against the formula in NumPy, its scale, and its use in the vector env."""

from __future__ import annotations

import numpy as np
import pytest

import mjhumanoid
from mjhumanoid import quaternion as quat
from mjhumanoid.root_assist import RootAssist
from mjhumanoid.vector import VectorImitation


def _numpy_wrench(gains: RootAssist, q: np.ndarray, v: np.ndarray, q_ref: np.ndarray, v_ref: np.ndarray
                  ) -> np.ndarray:
    """The assist's PD wrench written with mjhumanoid.quaternion, as the task computed it before it was compiled."""
    force = gains.kp_pos * (q_ref[:3] - q[:3]) + gains.kd_pos * (v_ref[:3] - v[:3])
    error = quat.to_rotvec(quat.mul(q_ref[3:7], quat.conj(q[3:7])))
    omega, omega_ref = quat.rotate(q[3:7], v[3:6]), quat.rotate(q_ref[3:7], v_ref[3:6])
    return np.concatenate([force, gains.kp_rot * error + gains.kd_rot * (omega_ref - omega)])


def test_the_compiled_wrench_is_the_pd_formula_toward_the_clip_one_physics_step_ahead():
    gains = RootAssist(kp_pos=2500.0, kd_pos=250.0, kp_rot=500.0, kd_rot=3.0)
    env = mjhumanoid.load("spin", task_kwargs={"random": 1, "root_assist": gains})
    env.reset()
    rng = np.random.default_rng(0)
    physics, task = env.physics, env.task
    root = physics.layout.body_id[0]
    for _ in range(20):
        env.step(task.clip_pose_action(physics) + rng.normal(0, 0.2, 36))
        q, v = physics.data.qpos.copy(), physics.data.qvel.copy()
        q_ref, v_ref = task.clip.reference(task.clip_time(physics) + physics.model.opt.timestep)
        wrench = task._assist_wrench(physics)
        want = _numpy_wrench(gains, q, v, q_ref, v_ref)
        np.testing.assert_allclose(wrench, want, rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(physics.data.xfrc_applied[root], wrench)
        assert np.linalg.norm(want[:3]) > 1.0  # the noise keeps the root off the clip: a real error to pull on


def _assisted_run(scale: float, steps: int = 30) -> tuple[np.ndarray, tuple[float, float]]:
    env = mjhumanoid.load("spin", task_kwargs={"random": 2, "root_assist": True})
    env.reset()
    env.task.root_assist_scale = scale
    for _ in range(steps):
        env.step(env.task.clip_pose_action(env.physics))
    return env.physics.data.qpos.copy(), env.task.mean_assist()


def test_scale_zero_is_no_assist_and_half_scale_halves_the_wrench():
    plain = mjhumanoid.load("spin", task_kwargs={"random": 2})
    plain.reset()
    for _ in range(30):
        plain.step(plain.task.clip_pose_action(plain.physics))
    unscaled, (force, _) = _assisted_run(1.0)
    off, (force_off, torque_off) = _assisted_run(0.0)
    np.testing.assert_array_equal(off, plain.physics.data.qpos)
    assert force_off == torque_off == 0.0 and force > 10.0
    assert not np.allclose(unscaled, off)  # the assist moves the character
    envs = [mjhumanoid.load("spin", task_kwargs={"random": 2, "root_assist": True}) for _ in range(2)]
    wrenches = []
    for env, scale in zip(envs, (1.0, 0.5), strict=True):
        env.reset()
        env.task.root_assist_scale = scale
        wrenches.append(env.task._assist_wrench(env.physics))
    np.testing.assert_array_equal(wrenches[1], 0.5 * wrenches[0])


def test_scale_is_checked():
    env = mjhumanoid.load("spin", task_kwargs={"random": 2, "root_assist": True})
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="finite and non-negative"):
            env.task.root_assist_scale = bad
    with pytest.raises(ValueError, match="no root assist"):
        mjhumanoid.load("spin").task.root_assist_scale = 0.5


def test_vector_env_scales_every_rows_assist_as_the_dm_control_env_does():
    seeds = [3, 4]
    vec = VectorImitation("spin", 2, seeds=seeds, task_kwargs={"root_assist": True})
    vec.set_root_assist_scale(0.25)
    singles = [mjhumanoid.load("spin", task_kwargs={"random": s, "root_assist": True, "extra_observations": True})
               for s in seeds]
    for env in singles:
        env.reset()
        env.task.root_assist_scale = 0.25
    for _ in range(15):
        actions = np.stack([env.task.clip_pose_action(env.physics) for env in singles])
        vec.step(actions)
        for i, env in enumerate(singles):
            ts = env.step(actions[i])
            np.testing.assert_array_equal(vec.state[i], ts.observation["state"])
            np.testing.assert_array_equal(vec.root_assist[i], ts.observation["root_assist"])
    assert np.linalg.norm(vec.root_assist[:, :3], axis=1).min() > 1.0
    with pytest.raises(ValueError, match="no root assist"):
        VectorImitation("spin", 1, seeds=[0]).set_root_assist_scale(0.5)


def test_dm_control_steps_a_scaled_assist_as_the_compiled_step_does_and_a_cleared_hook_turns_it_off():
    from dm_control.rl import control

    def pair(scale):
        envs = [mjhumanoid.load("spin", task_kwargs={"random": 6, "root_assist": True}) for _ in range(2)]
        plain = control.Environment(envs[1].physics, envs[1].task, time_limit=2.0, control_timestep=1 / 30)
        for env in (envs[0], plain):
            env.reset()
            env.task.root_assist_scale = scale
        return envs[0], plain

    fused, plain = pair(0.25)
    for _ in range(20):
        action = fused.task.clip_pose_action(fused.physics)
        a, b = fused.step(action), plain.step(action)
        assert a.reward == b.reward
        np.testing.assert_array_equal(fused.physics.data.qpos, plain.physics.data.qpos)
    assert fused.task.mean_assist() == plain.task.mean_assist() and fused.task.mean_assist()[0] > 1.0
    # A caller who clears the hook gets no assist from either path.
    cleared = mjhumanoid.load("spin", task_kwargs={"random": 6, "root_assist": True})
    unassisted = mjhumanoid.load("spin", task_kwargs={"random": 6})
    cleared.reset()
    unassisted.reset()
    cleared.physics.root_wrench = None
    for _ in range(10):
        action = unassisted.task.clip_pose_action(unassisted.physics)
        cleared.step(action)
        unassisted.step(action)
    np.testing.assert_array_equal(cleared.physics.data.qpos, unassisted.physics.data.qpos)
