"""dm_control contract over every registered task, plus divergence handling and the env-facing interface."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import mjhumanoid
from mjhumanoid.motion import clip_path
from mjhumanoid.physics import ACTION_SIZE, STATE_SIZE
from mjhumanoid.tasks import CONTROL_TIMESTEP


def _near_clip_actions(env, rng, steps: int, noise: float = 0.05) -> list[np.ndarray]:
    t0, task = env.task.start_time, env.task
    return [task.clip_pose_action(env.physics, t0 + k * CONTROL_TIMESTEP) + noise * rng.standard_normal(ACTION_SIZE)
            for k in range(steps)]


@pytest.mark.parametrize("task", mjhumanoid.ALL_TASKS)
def test_task_contract(task):
    env = mjhumanoid.load(task, task_kwargs={"random": 3}, environment_kwargs={"time_limit": 0.5})
    action_spec = env.action_spec()
    assert action_spec.shape == (ACTION_SIZE,) and action_spec.dtype == np.float64
    obs_spec = env.observation_spec()
    assert list(obs_spec) == ["state"] and obs_spec["state"].shape == (STATE_SIZE,)

    ts = env.reset()
    assert ts.first() and ts.observation["state"].dtype == np.float64
    state = ts.observation["state"]
    assert state[0] == pytest.approx(env.task.clip.phase(env.task.start_time))
    rng = np.random.default_rng(0)
    actions = _near_clip_actions(env, rng, 15)
    rewards, states = [], [state]
    for a in actions:
        ts = env.step(a)
        assert np.all(np.isfinite(ts.observation["state"]))
        assert 0.0 <= ts.reward <= 1.0
        rewards.append(ts.reward)
        states.append(ts.observation["state"])
        if ts.last():
            break
    assert ts.last()  # 0.5 s time limit = 15 control steps, or an earlier fall
    assert not np.any(env.physics.data.warning.number), "MuJoCo warnings during a short rollout"
    assert not env.task.diverged

    # Same seed, same actions: the same episode, bit for bit.
    twin = mjhumanoid.load(task, task_kwargs={"random": 3}, environment_kwargs={"time_limit": 0.5})
    ts2 = twin.reset()
    np.testing.assert_array_equal(ts2.observation["state"], states[0])
    for k, a in enumerate(actions[: len(rewards)]):
        ts2 = twin.step(a)
        np.testing.assert_array_equal(ts2.observation["state"], states[k + 1])
        assert ts2.reward == rewards[k]


def test_rsi_randomises_the_start_and_can_be_turned_off():
    starts = set()
    env = mjhumanoid.load("walk", task_kwargs={"random": 0})
    for _ in range(5):
        env.reset()
        starts.add(round(env.task.start_time, 9))
        assert 0 <= env.task.start_time < env.task.clip.cycle_time
    assert len(starts) == 5
    other = mjhumanoid.load("walk", task_kwargs={"random": 1})
    other.reset()
    assert round(other.task.start_time, 9) not in starts
    fixed = mjhumanoid.load("walk", task_kwargs={"random": 0, "rsi": False})
    ts = fixed.reset()
    assert fixed.task.start_time == 0.0 and ts.observation["state"][0] == 0.0
    np.testing.assert_allclose(fixed.physics.data.qpos, fixed.task.clip.qpos(0.0))


def test_reset_pose_scores_one_and_matches_the_clip():
    env = mjhumanoid.load("backflip", task_kwargs={"random": 5})
    env.reset()
    clip, t = env.task.clip, env.task.start_time
    np.testing.assert_allclose(env.physics.data.qpos, clip.qpos(t))
    assert env.task.get_reward(env.physics) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(env.physics.deepmimic_state(clip.phase(t)),
                               env.task.get_observation(env.physics)["state"])


def test_fall_ends_the_episode_with_zero_discount():
    env = mjhumanoid.load("walk", task_kwargs={"random": 0, "rsi": False}, environment_kwargs={"time_limit": 10})
    ts = env.reset()
    slack = np.zeros(ACTION_SIZE)
    slack[1::4] = 1.0  # unit axes, zero angles: all joints straight, the character collapses
    while not ts.last():
        ts = env.step(slack)
    assert env.task.fallen and ts.discount == 0.0 and env.physics.data.time < 3.0


def test_divergence_is_flagged_and_never_leaks_nan():
    env = mjhumanoid.load("walk", task_kwargs={"random": 0})
    env.reset()
    env.physics.data.qvel[:] = 1e12  # blows up the integrator
    ts = env.step(env.physics.pd_targets_as_action(env.physics.data.qpos.copy()))
    assert env.task.diverged and ts.last() and ts.discount == 0.0
    assert np.all(np.isfinite(ts.observation["state"])) and ts.reward == 0.0
    flagged = [mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQPOS]
    assert any(env.physics.data.warning.number[w] > 0 for w in flagged)
    ts = env.reset()
    assert not env.task.diverged and np.all(np.isfinite(ts.observation["state"]))


@pytest.mark.parametrize("bad", [np.zeros(35), np.full(ACTION_SIZE, np.nan)])
def test_bad_actions_fail_clearly(bad):
    env = mjhumanoid.load("walk")
    env.reset()
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_unknown_task_lists_the_tasks():
    with pytest.raises(ValueError, match="backflip"):
        mjhumanoid.load("moonwalk")
    with pytest.raises(FileNotFoundError, match="moonwalk.txt"):
        mjhumanoid.load("runs/moonwalk.txt")


def test_a_motion_file_s_path_loads_the_task_of_that_clip_bit_for_bit(tmp_path):
    # pybullet_data's walk file under another name: the same episode as the suite's walk (walk's fall contacts are
    # the default, which a file of a stem DeepMimic has no arguments for gets).
    path = tmp_path / "my_walk.txt"
    path.write_text(clip_path("walk").read_text())
    envs = [mjhumanoid.load(name, task_kwargs={"random": 3}) for name in ("walk", str(path))]
    steps = [env.reset() for env in envs]
    for k in range(40):
        action = np.full(ACTION_SIZE, 0.3 * np.sin(k))
        steps = [env.step(action) for env in envs]
        assert steps[0].reward == steps[1].reward
        np.testing.assert_array_equal(steps[0].observation["state"], steps[1].observation["state"])
    assert envs[1].task.clip.name == "my_walk"


def _plain_dm_control_twin(env, **kwargs):
    """The same task in dm_control's own ``control.Environment`` (after_step, get_reward, ... one by one)."""
    from dm_control.rl import control

    from mjhumanoid.environment import ImitationEnvironment

    assert isinstance(env, ImitationEnvironment) and isinstance(env, control.Environment)
    return control.Environment(env.physics, env.task, time_limit=1.0, control_timestep=1 / 30, **kwargs)


def _assert_same_timesteps(a, b):
    assert a.step_type == b.step_type and a.reward == b.reward and a.discount == b.discount
    if isinstance(a.observation, np.ndarray):  # flat observations
        np.testing.assert_array_equal(a.observation, b.observation)
        return
    assert list(a.observation) == list(b.observation)
    for key in a.observation:
        np.testing.assert_array_equal(a.observation[key], b.observation[key])


@pytest.mark.parametrize(("task_kwargs", "flat"), [({"random": 2}, False), ({"random": 2}, True),
                                                   ({"random": 4, "root_assist": True, "extra_observations": True},
                                                    False)])
def test_fused_step_gives_dm_control_timesteps_bit_for_bit(task_kwargs, flat):
    """ImitationEnvironment.step (one compiled call) against control.Environment.step on the same actions, over
    three episodes: clean tracking to the time limit, a fall, and a divergence; the first episode restarts by
    stepping past its end, as dm_control does."""
    envs = [mjhumanoid.load("walk", task_kwargs=task_kwargs,
                            environment_kwargs={"time_limit": 1.0, "flat_observation": flat}) for _ in range(2)]
    fused, plain = envs[0], _plain_dm_control_twin(envs[1], flat_observation=flat)
    _assert_same_timesteps(fused.reset(), plain.reset())
    ends, steps = [], 0
    while len(ends) < 3:
        task = fused.task
        action = task.clip_pose_action(fused.physics)
        steps += 1
        if len(ends) == 1 and steps == 10:  # drop the character into the floor: its torso lands on it
            for physics in (fused.physics, plain.physics):
                physics.data.qpos[2] -= 0.7
                mujoco.mj_forward(physics.model.ptr, physics.data.ptr)
        if len(ends) == 2 and steps == 5:
            fused.physics.data.qvel[:] = plain.physics.data.qvel[:] = 1e12  # blows up the integrator in both
        a, b = fused.step(action), plain.step(action)
        _assert_same_timesteps(a, b)
        np.testing.assert_array_equal(fused.physics.data.qpos, plain.physics.data.qpos)
        if a.last():
            ends.append("diverged" if task.diverged else ("fall" if a.discount == 0.0 else "time limit"))
            restart = (fused.step(action), plain.step(action)) if len(ends) == 1 else (fused.reset(), plain.reset())
            assert restart[0].first()
            _assert_same_timesteps(*restart)
            steps = 0
    assert ends == ["time limit", "fall", "diverged"]


def test_a_task_subclass_overriding_a_hook_is_stepped_as_dm_control_does():
    from mjhumanoid.environment import ImitationEnvironment
    from mjhumanoid.tasks import Imitation

    class HalfReward(Imitation):
        def get_reward(self, physics):
            return 0.5 * super().get_reward(physics)

    assert Imitation.fuses_its_hooks() and not HalfReward.fuses_its_hooks()
    env = mjhumanoid.load("walk", task_kwargs={"rsi": False})
    halved = ImitationEnvironment(env.physics, HalfReward("walk", env.physics, rsi=False), time_limit=1.0,
                                  control_timestep=1 / 30)
    reference = mjhumanoid.load("walk", task_kwargs={"rsi": False})
    halved.reset()
    reference.reset()
    action = _near_clip_actions(reference, np.random.default_rng(0), 1, noise=0.0)[0]
    assert halved.step(action).reward == pytest.approx(0.5 * reference.step(action).reward, rel=1e-12)


def test_reset_context_leaves_the_state_dm_control_leaves():
    """Physics.reset_context skips dm_control's forward pass on entry; after the block the mjData is the same."""
    from dm_control.rl import control

    ours, theirs = (mjhumanoid.load("backflip", task_kwargs={"random": 1}) for _ in range(2))
    for env in (ours, theirs):
        env.reset()
        for _ in range(5):
            env.step(_near_clip_actions(env, np.random.default_rng(0), 1)[0])
    contexts = (ours.physics.reset_context(), control.Physics.reset_context(theirs.physics))
    for env, context in zip((ours, theirs), contexts, strict=True):
        with context:
            env.task.initialize_episode(env.physics)
    a, b = ours.physics.data.ptr, theirs.physics.data.ptr
    for name in ("qpos", "qvel", "qacc", "qacc_warmstart", "ctrl", "xpos", "xquat", "cvel", "qfrc_bias",
                 "qfrc_constraint", "act", "xfrc_applied", "qfrc_applied"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.time == b.time and a.ncon == b.ncon > 0


@pytest.mark.parametrize(("task", "task_kwargs"), [("walk", {}), ("getup_facedown", {}),
                                                   ("spinkick", {"root_assist": True})])
def test_pickled_and_deep_copied_envs_step_like_the_original(task, task_kwargs):
    """The numba records are left out and rebuilt; the fall bodies, PD targets and root-assist hook travel."""
    import copy
    import pickle

    env = mjhumanoid.load(task, task_kwargs={"random": 3, **task_kwargs})
    env.reset()
    for a in _near_clip_actions(env, np.random.default_rng(0), 5, noise=0.0):
        env.step(a)
    twins = (pickle.loads(pickle.dumps(env)), copy.deepcopy(env))
    for twin in twins:
        np.testing.assert_array_equal(twin.physics.stable_pd.target_quat, env.physics.stable_pd.target_quat)
        assert twin.task.fall_contact_bodies == env.task.fall_contact_bodies
    for a in _near_clip_actions(env, np.random.default_rng(1), 20, noise=0.0):
        expected = env.step(a)
        for twin in twins:
            _assert_same_timesteps(twin.step(a), expected)
    assert all(twin.task.mean_assist() == env.task.mean_assist() for twin in twins)
    assert (env.task.mean_assist()[0] > 0) == bool(task_kwargs)


def test_physics_copy_keeps_the_fall_contact_bodies():
    env = mjhumanoid.load("walk")
    env.physics.set_fall_contact_bodies(())
    duplicate = env.physics.copy()
    env.reset()
    duplicate.data.qpos[:] = env.physics.data.qpos
    duplicate.data.qpos[2] -= 0.7  # the torso onto the floor
    duplicate.forward()
    assert duplicate.data.ncon > 0 and not duplicate.fall_contact()
