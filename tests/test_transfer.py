"""DeepMimic's pre-trained policies keep the MuJoCo character up, as they do in pybullet.

Deterministic (mean action), from phase 0, 10 s: the setting in which pybullet's own env gives mean
per-step rewards of walk 0.62, jump 0.55, spinkick 0.21, backflip 0.44. ``tools/transfer_policies.py`` prints
the full table against a live pybullet run; here the bar is no fall and at least 80% of those rewards, and for
the walking policy fine-tuned in mjhumanoid, issue 3's own bar of 90%.
"""

from __future__ import annotations

import pytest

from mjhumanoid.experts import DeepMimicPolicy, finetuned_skills
from mjhumanoid.experts.zoo import load_finetuned
from mjhumanoid.rollout import RolloutRecord, RowByRow, rollout

PYBULLET_REWARD = {"walk": 0.62, "jump": 0.55, "spinkick": 0.21, "backflip": 0.44}


def _phase0_run(policy: DeepMimicPolicy, skill: str) -> RolloutRecord:
    return rollout(RowByRow(policy), skill, [0.0], 10.0)[0]


@pytest.mark.parametrize("skill", sorted(PYBULLET_REWARD))
def test_policy_stays_up_for_10_s(skill):
    run = _phase0_run(DeepMimicPolicy.from_skill(skill), skill)
    assert not run.fell and run.steps == 300
    assert run.time_up == pytest.approx(10.0, abs=1e-6)
    assert run.reward_while_up >= 0.8 * PYBULLET_REWARD[skill]


def test_walk_finetuned_in_mujoco_meets_the_transfer_target():
    # The shipped PPO fine-tune (svae-finetune) closes walk's gap: issue 3's bar is 90% of pybullet.
    assert "walk" in finetuned_skills()
    run = _phase0_run(load_finetuned("walk"), "walk")
    assert not run.fell and run.time_up == pytest.approx(10.0, abs=1e-6)
    assert run.reward_while_up >= 0.9 * PYBULLET_REWARD["walk"]
