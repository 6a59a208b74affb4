"""The rollout primitive runs each start as the dm_control env would run it alone, bit for bit, with one batched
policy call per control step; non-looping clips end with the clip; fine-tuning's evaluation is a call of it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import mjhumanoid
from mjhumanoid.experts import DeepMimicPolicy
from mjhumanoid.experts.acting import batched_expert, dm_control_policy
from mjhumanoid.rollout import RowByRow, rollout
from mjhumanoid.tasks import CONTROL_TIMESTEP


def _single_env_run(clip: str, start: float, seconds: float, make_policy) -> tuple[float, float, int, bool]:
    """(time up, reward sum, steps, fell) of one dm_control episode of ``make_policy(env)``'s policy."""
    env = mjhumanoid.load(clip, task_kwargs={"start_time": start}, environment_kwargs={"time_limit": seconds})
    policy = make_policy(env)
    ts, total, steps = env.reset(), 0.0, 0
    while not ts.last():
        ts = env.step(policy(ts))
        total += ts.reward
        steps += 1
    return float(env.physics.data.time), total, steps, ts.discount == 0.0


def _deepmimic_act(policy):
    """The loop fine-tuning's evaluation ran before the rollout primitive: the mean action, float32 in."""
    @torch.no_grad()
    def act(ts):
        return policy(torch.as_tensor(ts.observation["state"], dtype=torch.float32)).double().numpy()
    return lambda env: act


@pytest.fixture(scope="module")
def spinkick():
    return DeepMimicPolicy.from_skill("spinkick")


STARTS = [0.0, 0.6, 1.1]  # DeepMimic's spinkick falls from 1.1 s within 4 s (110 steps), stays up from the others


def test_each_run_is_the_single_env_episode_bit_for_bit_with_row_by_row(spinkick):
    calls = []

    def policy(state):
        calls.append(state.shape)
        return RowByRow(spinkick)(state)

    records = rollout(policy, "spinkick", STARTS, 4.0)
    singles = [_single_env_run("spinkick", t, 4.0, _deepmimic_act(spinkick)) for t in STARTS]
    for record, (up, total, steps, fell), start in zip(records, singles, STARTS, strict=True):
        assert (record.time_up, record.reward_sum, record.steps, record.fell) == (up, total, steps, fell)
        assert record.start_time == start and record.horizon_steps == 120
        assert record.reward == total / 120 and record.reward_while_up == total / steps
    assert [r.fell for r in records] == [False, False, True]  # the comparison covers a fall
    assert calls == [(3, 197)] * 120  # one batched call per control step, every row, until the last run ends


def test_a_plain_batched_forward_agrees_to_float32_rounding(spinkick):
    """Without RowByRow the batched product rounds differently (float32, ~1e-7 relative) from one row's; the runs
    then drift apart slowly: over 2 s here, reward sums agree to 1e-4 relative, falls and times up exactly."""
    state = torch.as_tensor(mjhumanoid.load("spinkick").reset().observation["state"], dtype=torch.float32)
    with torch.no_grad():
        batch = spinkick(state.expand(8, -1).contiguous())
        alone = spinkick(state)
    torch.testing.assert_close(batch, alone.expand(8, -1), rtol=1e-5, atol=1e-5)
    batched = rollout(spinkick, "spinkick", STARTS, 2.0)
    exact = rollout(RowByRow(spinkick), "spinkick", STARTS, 2.0)
    for a, b in zip(batched, exact, strict=True):
        assert (a.time_up, a.steps, a.fell) == (b.time_up, b.steps, b.fell)
        assert math.isclose(a.reward_sum, b.reward_sum, rel_tol=1e-4)


def test_a_non_looping_clip_ends_with_the_clip_and_the_tracker_reads_clip_time():
    kick = mjhumanoid.load("kick").task.clip
    assert kick.loop == "none"
    starts = [0.0, 1.0]
    expert = batched_expert("tracking", "kick")
    records = rollout(expert.policy, "kick", starts, 10.0, reads=expert.reads)
    for record, start in zip(records, starts, strict=True):
        horizon = kick.cycle_time - start
        assert record.horizon_steps == math.ceil(horizon / CONTROL_TIMESTEP) < 300
        assert (record.time_up, record.reward_sum, record.steps, record.fell) == \
            _single_env_run("kick", start, horizon, lambda env: dm_control_policy("tracking", env))
    with pytest.raises(ValueError, match="past the end of 'kick'"):
        rollout(expert.policy, "kick", [kick.cycle_time], 1.0, reads=expert.reads)


def test_finetune_evaluation_is_the_single_env_loop(spinkick):
    from svae_torchrl.rl.ppo import evaluate_policy

    runs = evaluate_policy(spinkick, "spinkick", STARTS, 4.0)
    singles = [_single_env_run("spinkick", t, 4.0, _deepmimic_act(spinkick)) for t in STARTS]
    assert runs == [(up, total / round(4.0 / CONTROL_TIMESTEP)) for up, total, _, _ in singles]


def test_bad_arguments_fail_clearly(spinkick):
    with pytest.raises(ValueError, match="at least one start"):
        rollout(spinkick, "walk", [], 1.0)
    with pytest.raises(ValueError, match="reads must name"):
        rollout(spinkick, "walk", [0.0], 1.0, reads=("phase",))
    with pytest.raises(ValueError, match="shape"):
        rollout(lambda s: np.zeros((len(s), 35)), "walk", [0.0], 1.0)
    assert np.isfinite(rollout(lambda s: np.zeros((len(s), 36)), "walk", [0.0], 0.2)[0].reward)


def test_docstring_example_runs():
    import doctest

    import mjhumanoid.rollout

    result = doctest.testmod(mjhumanoid.rollout, raise_on_error=False)
    assert result.attempted > 0 and result.failed == 0
