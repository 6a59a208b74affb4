"""The residual policy: the clip tracker's action plus a network that starts at zero, loadable as a shipped expert;
PPO from it on a clip DeepMimic ships no policy for, whose episodes end with the clip."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import mjhumanoid
from mjhumanoid.experts import DeepMimicPolicy, TrackingExpert
from mjhumanoid.experts.residual_policy import ResidualPolicy
from mjhumanoid.experts.zoo import load_finetuned
from mjhumanoid.vector import VectorImitation
from svae_torchrl.rl.ppo import FinetuneConfig, finetune


def test_at_initialisation_it_is_the_tracker_on_real_states():
    policy, tracker = ResidualPolicy.for_clip("kick", DeepMimicPolicy.from_skill("spinkick")), TrackingExpert("kick")
    env = mjhumanoid.load("kick", task_kwargs={"start_time": 0.3, "extra_observations": True})
    ts = env.reset()
    for _ in range(30):
        want = tracker.action(float(ts.observation["clip_time"][0]))
        with torch.no_grad():
            got = policy(torch.as_tensor(ts.observation["state"], dtype=torch.float32)).double().numpy()
        # the table's nearest phase is within 0.4 ms of the clip time; float32 states
        np.testing.assert_allclose(got, want, atol=0.02)
        ts = env.step(want)
    assert not ts.last()
    with torch.no_grad():
        assert float(policy.residual(torch.as_tensor(ts.observation["state"], dtype=torch.float32)).abs().max()) == 0


def test_shipped_form_loads_back_as_a_residual_policy_with_weights_only(tmp_path):
    policy = ResidualPolicy.for_clip("spin", DeepMimicPolicy.from_skill("walk"))
    with torch.no_grad():
        policy.output.weight.normal_(0, 0.01)
    torch.save(policy.state_dict(), tmp_path / "spin.pt")
    loaded = load_finetuned("spin", path=tmp_path / "spin.pt")
    assert isinstance(loaded, ResidualPolicy)
    states = torch.randn(8, 197)
    with torch.no_grad():
        assert torch.equal(loaded(states), policy(states))


def test_end_with_clip_truncates_a_non_looping_clip_where_it_ends():
    vec = VectorImitation("kick", 2, seeds=[0, 1], time_limit=10.0, task_kwargs={"start_time": 1.2},
                          end_with_clip=True)
    tracker, ends = TrackingExpert("kick"), []
    cycle = vec.envs[0].task.clip.cycle_time
    for _ in range(20):
        vec.step(np.stack([tracker.action(t) for t in vec.clip_time]))
        ends.append(vec.truncated.copy())
        if vec.done.all():
            break
    assert vec.truncated.all() and not vec.terminated.any()
    assert vec.clip_time[0] == pytest.approx(cycle, abs=1 / 30)  # within the last control step of the clip
    looping = VectorImitation("walk", 1, seeds=[0], time_limit=10.0, end_with_clip=True)
    for _ in range(40):  # 1.3 s: past walk's cycle, which loops
        looping.step(looping.envs[0].task.clip_pose_action(looping.envs[0].physics, looping.clip_time[0])[None])
    assert not looping.truncated.any()


def test_unknown_init_from_is_refused():
    for bad in ("residual", "deepmimic:kick", "scratch"):
        with pytest.raises(ValueError, match="init_from"):
            FinetuneConfig(skill="kick", init_from=bad)


@pytest.mark.slow
def test_ppo_from_the_residual_tracker_trains_a_kick(tmp_path):
    config = FinetuneConfig(skill="kick", init_from="residual:spinkick", iterations=2, frames_per_batch=256,
                            workers=1, envs_per_worker=8, epochs=1, minibatch=64, critic_warmup=1, actor_lr=1e-4,
                            exploration_rate=1.0, eval_interval=1, eval_seconds=0.5, eval_random_starts=1,
                            out_dir=str(tmp_path), progress=False)
    result = finetune(config)
    card = json.loads((tmp_path / "card.json").read_text())
    assert card["policy"] == "ResidualPolicy" and "--init_from residual:spinkick" in card["command"]
    tuned = load_finetuned("kick", path=result.last_weights)
    assert isinstance(tuned, ResidualPolicy)
    assert float(tuned.output.weight.detach().abs().max()) > 0  # the correction moved off zero in the actor's step
    plot = subprocess.run([sys.executable, "scripts/plot_finetune.py", str(tmp_path), "--out",
                           str(tmp_path / "c.png")], cwd=Path(__file__).resolve().parents[1], capture_output=True,
                          text=True)
    assert plot.returncode == 0, plot.stderr
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
