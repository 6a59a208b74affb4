"""DeepMimic's pre-trained policies keep the MuJoCo character up, as they do in pybullet.

Deterministic (mean action), from phase 0, 10 s: the setting of DESIGN.md, where pybullet's env gives mean
per-step rewards of walk 0.62, jump 0.55, spinkick 0.21, backflip 0.44. ``scripts/transfer_policies.py`` prints
the full table against a live pybullet run; here the bar is no fall and at least 80% of those rewards.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import mjhumanoid
from mjhumanoid.experts import DeepMimicPolicy

PYBULLET_REWARD = {"walk": 0.62, "jump": 0.55, "spinkick": 0.21, "backflip": 0.44}


@pytest.mark.parametrize("skill", sorted(PYBULLET_REWARD))
def test_policy_stays_up_for_10_s(skill):
    env = mjhumanoid.load(skill, task_kwargs={"rsi": False}, environment_kwargs={"time_limit": 10.0})
    policy = DeepMimicPolicy.from_skill(skill)
    ts, rewards = env.reset(), []
    with torch.no_grad():
        while not ts.last():
            ts = env.step(policy(torch.as_tensor(ts.observation["state"], dtype=torch.float32)).double().numpy())
            rewards.append(ts.reward)
    assert not env.task.fallen and not env.task.diverged
    assert env.physics.data.time == pytest.approx(10.0, abs=1e-6)
    assert np.mean(rewards) >= 0.8 * PYBULLET_REWARD[skill]
