"""The reference-tracking expert and the optional root-assist wrench, in real MuJoCo simulation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import mjhumanoid
from mjhumanoid.experts import TrackingExpert
from mjhumanoid.root_assist import RootAssist
from mjhumanoid.tasks import CONTROL_TIMESTEP


def _run(clip: str, seconds: float, root_assist) -> tuple:
    env = mjhumanoid.load(clip, task_kwargs={"rsi": False, "root_assist": root_assist, "extra_observations": True},
                          environment_kwargs={"time_limit": seconds})
    expert = TrackingExpert(clip)
    ts = env.reset()
    root_error = []
    while not ts.last():
        ts = env.step(expert.action(float(ts.observation["clip_time"][0])))
        reference = env.task.clip.qpos(env.task.clip_time(env.physics))
        root_error.append(np.linalg.norm(env.physics.data.qpos[:3] - reference[:3]))
    return env, float(env.physics.data.time), float(np.mean(root_error))


def test_action_is_the_clip_pose_one_control_step_ahead(physics):
    expert = TrackingExpert("backflip")
    t = torch.tensor([[0.1], [0.7]], dtype=torch.float32)
    out = expert(t)
    assert out.shape == (2, 36) and out.dtype == torch.float32
    for row, time in zip(out, t[:, 0].double().tolist(), strict=True):
        want = physics.pd_targets_as_action(expert.clip.qpos(time + CONTROL_TIMESTEP))
        np.testing.assert_allclose(row.numpy(), want, atol=1e-6)
    with pytest.raises(ValueError, match=r"\[\.\.\., 1\]"):
        expert(torch.zeros(3))


def test_unassisted_tracking_falls_and_assisted_tracking_stays_up():
    env, fell_at, _ = _run("walk", 3.0, root_assist=False)
    assert env.task.fallen and fell_at < 2.0 and env.task.mean_assist() == (0.0, 0.0)
    env, up_for, root_error = _run("walk", 3.0, root_assist=True)
    assert not env.task.fallen and up_for == pytest.approx(3.0, abs=1e-6)
    assert root_error < 0.2  # m
    force, torque = env.task.mean_assist()
    assert 10 < force < 2000 and 1 < torque < 1000  # N, N m: measured, not zero, not absurd


def test_root_assist_options_are_checked():
    assert RootAssist.coerce(False) is None and RootAssist.coerce(True) == RootAssist()
    assert RootAssist.coerce({"kp_pos": 10.0}).kp_pos == 10.0
    with pytest.raises(ValueError, match="non-negative"):
        RootAssist(kp_pos=-1.0)
    with pytest.raises(TypeError, match="root_assist"):
        RootAssist.coerce("yes")
