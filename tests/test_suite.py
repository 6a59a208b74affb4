"""mjhumanoid.suite: dm_control.suite's load signature, task tags as (domain, task) pairs, visualize_reward."""

from __future__ import annotations

import numpy as np
import pytest

import mjhumanoid
from mjhumanoid import suite
from mjhumanoid.experts import SKILLS, finetuned_skills
from mjhumanoid.experts.acting import dm_control_policy, expert_actor


def test_all_tasks_are_domain_task_pairs_of_every_clip_task():
    assert [task for _, task in suite.ALL_TASKS] == list(mjhumanoid.ALL_TASKS)
    assert {domain for domain, _ in suite.ALL_TASKS} == {suite.DOMAIN}
    assert set(suite.BENCHMARKING) | set(suite.EXTRA) == set(suite.ALL_TASKS)
    assert not set(suite.BENCHMARKING) & set(suite.EXTRA)
    assert suite.TASKS_BY_DOMAIN == {suite.DOMAIN: mjhumanoid.ALL_TASKS}


def test_benchmarking_tasks_are_those_with_a_shipped_expert():
    names = {task for _, task in suite.BENCHMARKING}
    assert names == {t for t in mjhumanoid.ALL_TASKS if t in SKILLS or t in finetuned_skills()}
    assert {"walk", "jump", "spinkick", "backflip", "kick"} <= names and "spin" not in names
    for name in names:
        expert = "deepmimic_finetuned" if name in finetuned_skills() else "deepmimic"
        assert expert_actor(expert, name).state_size == 197


def test_load_gives_the_same_episode_as_the_short_form():
    long_form = suite.load("humanoid3d", "jump", task_kwargs={"random": 3}, environment_kwargs={"time_limit": 1})
    short_form = mjhumanoid.load("jump", task_kwargs={"random": 3}, environment_kwargs={"time_limit": 1})
    a, b = long_form.reset(), short_form.reset()
    policy = dm_control_policy("deepmimic", long_form)
    while not a.last():
        action = policy(a)
        a, b = long_form.step(action), short_form.step(action)
        np.testing.assert_array_equal(a.observation["state"], b.observation["state"])
        assert a.reward == b.reward
    assert b.last()


@pytest.mark.parametrize(("domain", "task"), [("cheetah", "run"), ("humanoid3d", "moonwalk")])
def test_unknown_names_raise_value_error_listing_the_choices(domain, task):
    with pytest.raises(ValueError, match="humanoid3d" if domain != "humanoid3d" else "backflip"):
        suite.load(domain, task)


def test_visualize_reward_tints_the_character_by_its_reward_and_not_the_floor():
    env = suite.load("humanoid3d", "walk", task_kwargs={"random": 0}, visualize_reward=True)
    plain = suite.load("humanoid3d", "walk", task_kwargs={"random": 0})
    floor = env.physics.model.geom("floor").id
    original = np.array(plain.physics.model.geom_rgba)
    time_step = env.reset()
    np.testing.assert_array_equal(env.physics.model.geom_rgba, original)
    policy = dm_control_policy("deepmimic", env)
    rewards, tints = [], []
    for _ in range(20):
        time_step = env.step(policy(time_step))
        rewards.append(time_step.reward)
        tints.append(np.abs(env.physics.model.geom_rgba - original).sum())
    np.testing.assert_array_equal(env.physics.model.geom_rgba[floor], original[floor])
    assert min(tints) > 0
    assert np.corrcoef(rewards, tints)[0, 1] > 0.99  # the tint grows with the reward
    plain.reset()
    np.testing.assert_array_equal(plain.physics.model.geom_rgba, original)  # off by default


def test_visualize_reward_must_be_a_boolean():
    with pytest.raises(ValueError, match="boolean"):
        suite.load("humanoid3d", "walk", visualize_reward="yes")
