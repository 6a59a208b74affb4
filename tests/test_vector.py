"""The vector env steps each of its humanoids exactly as the dm_control env steps one: same seeds and actions give
the same states, rewards, discounts and ends, bit for bit, across falls, time limits and resets."""

from __future__ import annotations

import numpy as np
import pytest

import mjhumanoid
from mjhumanoid.vector import VectorImitation


def _twins(clip: str, seeds: list[int], time_limit: float, **task_kwargs):
    kwargs = {**task_kwargs, "extra_observations": True}
    return [mjhumanoid.load(clip, task_kwargs={**kwargs, "random": s}, environment_kwargs={"time_limit": time_limit})
            for s in seeds]


def _near_clip(envs, rng: np.random.Generator, noise: float) -> np.ndarray:
    actions = [e.task.clip_pose_action(e.physics) for e in envs]
    return np.stack(actions) + rng.normal(0.0, noise, (len(envs), 36))


@pytest.mark.parametrize(("clip", "task_kwargs", "steps"), [("walk", {}, 120), ("jump", {"root_assist": True}, 25)])
def test_each_env_follows_the_dm_control_env_bit_for_bit_across_resets(clip, task_kwargs, steps):
    seeds, rng = [3, 4, 5], np.random.default_rng(1)
    vec = VectorImitation(clip, 3, seeds=seeds, time_limit=1.0, task_kwargs=task_kwargs)
    twins = _twins(clip, seeds, 1.0, **task_kwargs)
    for i, ts in enumerate(t.reset() for t in twins):
        np.testing.assert_array_equal(vec.state[i], ts.observation["state"])
    ends = {"fall": 0, "time limit": 0}
    for step in range(steps):
        actions = _near_clip(twins, rng, noise=0.4 if step % 40 > 20 else 0.0)  # noisy spells make falls
        next_seeds = rng.integers(0, 2**31, size=3)
        vec.step(actions, auto_reset=True, seeds=next_seeds)
        for i, twin in enumerate(twins):
            ts = twin.step(actions[i])
            assert (vec.reward[i], vec.discount[i], vec.done[i]) == (ts.reward, ts.discount, ts.last())
            assert vec.terminated[i] == (ts.last() and ts.discount == 0.0)
            assert vec.truncated[i] == (ts.last() and ts.discount == 1.0)
            kept = vec.final_state[i] if ts.last() else vec.state[i]
            assert np.array_equal(kept, ts.observation["state"]), (step, i)
            assert vec.clip_time[i] == ts.observation["clip_time"][0] or ts.last()
            if task_kwargs.get("root_assist") and not ts.last():
                np.testing.assert_array_equal(vec.root_assist[i], ts.observation["root_assist"])
            if ts.last():
                ends["fall" if ts.discount == 0.0 else "time limit"] += 1
                twin.task._random = np.random.RandomState(next_seeds[i])
                np.testing.assert_array_equal(vec.state[i], twin.reset().observation["state"])
                assert vec.step_count[i] == 0
    if not task_kwargs:
        assert ends["fall"] >= 1 and ends["time limit"] >= 1, ends


def test_reset_restarts_only_the_selected_envs_from_their_seeds():
    vec = VectorImitation("walk", 3, seeds=[0, 1, 2])
    before = vec.state.copy()
    vec.reset(np.array([False, True, False]), seeds=[9, 9, 9])
    np.testing.assert_array_equal(vec.state[[0, 2]], before[[0, 2]])
    assert not np.array_equal(vec.state[1], before[1])
    np.testing.assert_array_equal(vec.state[1], VectorImitation("walk", 1, seeds=[9]).state[0])


def test_bad_arguments_fail_clearly():
    with pytest.raises(ValueError, match="one seed per env"):
        VectorImitation("walk", 2, seeds=[0])
    vec = VectorImitation("walk", 2, seeds=[0, 1])
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.zeros((3, 36)))
    actions = np.zeros((2, 36))
    actions[1, 4] = np.nan
    state = vec.state.copy()
    with pytest.raises(ValueError, match="env 1"):
        vec.step(actions)
    np.testing.assert_array_equal(vec.state, state)  # nothing stepped


def test_reset_at_start_times_is_the_fixed_start_env_and_then_rsi_again():
    vec = VectorImitation("walk", 2, seeds=[0, 1])
    vec.reset(seeds=[5, 6], start_times=[0.25, 0.5])
    for i, start in enumerate((0.25, 0.5)):
        twin = mjhumanoid.load("walk", task_kwargs={"start_time": start, "extra_observations": True})
        np.testing.assert_array_equal(vec.state[i], twin.reset().observation["state"])
        assert vec.start_time[i] == start
    vec.reset(seeds=[5, 6])  # the fixed start held for that episode only: RSI from the seeds again
    np.testing.assert_array_equal(vec.state, VectorImitation("walk", 2, seeds=[5, 6]).state)
    with pytest.raises(ValueError, match="start times"):
        vec.reset(start_times=[0.0, -1.0])


def test_min_reward_ends_an_episode_at_its_first_step_rewarded_less_and_changes_nothing_before():
    """Roll has no fall contacts, so its tracker is never terminated however badly it tracks; with min_reward
    each row ends, as a fall (discount 0), at the first step whose reward is below it, on the same trajectory."""
    from mjhumanoid.experts.tracking import TrackingExpert

    tracker, seeds = TrackingExpert("roll"), [0, 1, 2]
    plain, early = VectorImitation("roll", 3, seeds=seeds), VectorImitation("roll", 3, seeds=seeds, min_reward=0.1)
    rewards, ended_at = [], np.full(3, -1)
    for k in range(90):
        actions = np.stack([tracker.action(t) for t in plain.clip_time])
        plain.step(actions)
        early.step(actions)
        assert not plain.terminated.any()
        rewards.append(plain.reward.copy())
        np.testing.assert_array_equal(early.reward, plain.reward)  # the same trajectory, no reset without auto_reset
        newly = early.terminated & (ended_at < 0)
        ended_at[newly] = k
        assert (early.discount[early.terminated] == 0.0).all()
    rewards = np.array(rewards)
    expected = [int(np.argmax(rewards[:, i] < 0.1)) for i in range(3)]
    assert (rewards < 0.1).any(axis=0).all(), "the open-loop tracker should lose the roll within 3 s"
    assert ended_at.tolist() == expected
    with pytest.raises(ValueError, match="min_reward"):
        VectorImitation("roll", 1, seeds=[0], min_reward=1.0)
