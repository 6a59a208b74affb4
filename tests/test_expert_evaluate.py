"""python -m mjhumanoid.experts.evaluate: held-out starts from their own stream, each run the dm_control env's
under the named expert, a markdown table and a JSON record, and issue 14's targets judged only at their setting."""

from __future__ import annotations

import json
import math

import pytest

import mjhumanoid
from mjhumanoid.experts import evaluate as ev
from mjhumanoid.experts.acting import dm_control_policy


def test_held_out_starts_are_seeded_and_not_fine_tunings_selection_starts():
    from svae_torchrl.rl.ppo import FinetuneConfig, _eval_starts

    starts = ev.held_out_starts("walk", 20, seed=0)
    assert starts == ev.held_out_starts("walk", 20, seed=0) != ev.held_out_starts("walk", 20, seed=1)
    cycle = mjhumanoid.load("walk").task.clip.cycle_time
    assert all(0.0 <= t < cycle for t in starts)
    selection = _eval_starts(FinetuneConfig(skill="walk", eval_random_starts=20))
    assert not set(starts) & set(selection)


def test_a_run_is_the_dm_control_episode_of_the_named_expert():
    result = ev.evaluate_expert("walk", "deepmimic_finetuned", starts=1, seconds=1.0)
    for record in (result.phase0, result.runs[0]):
        env = mjhumanoid.load("walk", task_kwargs={"start_time": record.start_time},
                              environment_kwargs={"time_limit": 1.0})
        act, ts, total, steps = dm_control_policy("deepmimic_finetuned", env), env.reset(), 0.0, 0
        while not ts.last():
            ts = env.step(act(ts))
            total, steps = total + ts.reward, steps + 1
        assert (record.reward_sum, record.steps, record.time_up) == (total, steps, float(env.physics.data.time))


def test_all_covers_every_network_expert_and_the_tracker_for_the_rest():
    from mjhumanoid.catalogue import load_catalogue
    from mjhumanoid.experts import SKILLS, finetuned_skills

    pairs, catalogue = ev.shipped_experts(), load_catalogue()
    want = {(s, "deepmimic") for s in catalogue if s in SKILLS}
    want |= {(s, "deepmimic_finetuned") for s in finetuned_skills()}
    want |= {(s, "tracking") for s in catalogue if s not in SKILLS and s not in finetuned_skills()}
    assert set(pairs) == want and len(pairs) == len(set(pairs))
    assert ("walk", "deepmimic_finetuned") in pairs and ("walk", "tracking") not in pairs


def test_targets_are_judged_only_at_twenty_starts_of_ten_seconds():
    base = {"skill": "spinkick", "starts": 20, "up_to_the_end": 19, "reward": 0.1, "phase0_reward": 0.3,
            "phase0_fell": False}
    assert ev.target_met(base) is True
    assert ev.target_met({**base, "up_to_the_end": 18}) is False
    assert ev.target_met({**base, "phase0_reward": 0.2}) is False
    assert ev.target_met({**base, "skill": "kick"}) is False  # kick's bar is the mean reward, 0.5
    assert ev.target_met({**base, "skill": "walk"}) is None
    short = ev.evaluate_expert("spinkick", "deepmimic", starts=2, seconds=0.5)
    assert short.summary()["target_met"] is None


def test_the_command_prints_a_table_and_writes_every_run(tmp_path, capsys):
    out = tmp_path / "experts.json"
    ev.main(["--skill", "kick", "--expert", "tracking", "--starts", "3", "--seconds", "10", "--json", str(out)])
    table = capsys.readouterr().out
    assert "| kick | tracking |" in table and "/3 |" in table
    record = json.loads(out.read_text())
    (kick,) = record["evaluations"]
    assert record["stream"] == ev.HELD_OUT_STREAM and len(kick["runs"]) == 3
    env = mjhumanoid.load("kick")
    cycle = env.task.clip.cycle_time
    for run in kick["runs"]:  # kick does not loop: each run's horizon is the clip's remainder
        assert run["horizon_steps"] == math.ceil((cycle - run["start_time"]) / env.control_timestep())
        assert run["time_up"] <= run["horizon_steps"] * env.control_timestep() + 1e-6
    # Below the table: the phases the falling runs started from, as the JSON has them.
    fell = sorted((run["start_time"], run["time_up"]) for run in kick["runs"] if run["fell"])
    assert fell, "the tracker without the assist falls on kick: the line has something to list"
    (line,) = [line for line in table.splitlines() if line.startswith("kick tracking: falls from")]
    listed = [p.split() for p in line.split("phases ")[1].split(", ")]
    assert [(float(p[0]), p[2]) for p in listed] == [(round(t / cycle, 3), f"{up:.2f}") for t, up in fell]
    assert ev.fall_lines([ev.evaluate_expert("walk", "deepmimic_finetuned", starts=2, seconds=1.0)]) == []
    with pytest.raises(SystemExit):
        ev.main(["--skill", "kick"])
    with pytest.raises(SystemExit):
        ev.main(["--skill", "kick", "--expert", "deepmimic"])  # no DeepMimic policy for kick


def test_a_residual_policy_shipped_later_is_evaluated_and_becomes_the_default(tmp_path, monkeypatch):
    """Weights for a clip DeepMimic has no policy for, dropped into FINETUNED_DIR (a temporary one here), need no
    code change: --all evaluates them in the tracker's place and the presets collect with them."""
    import torch

    from mjhumanoid.experts import DeepMimicPolicy
    from mjhumanoid.experts import zoo as weights
    from mjhumanoid.experts.residual_policy import ResidualPolicy
    from svae_torchrl.reproduce.presets import DemoSpec, default_expert

    folder = tmp_path / "finetuned"
    folder.mkdir()
    policy = ResidualPolicy.for_clip("kick", warm_start=DeepMimicPolicy.from_skill("walk"))
    torch.save(policy.state_dict(), folder / "kick.pt")
    (folder / "kick.json").write_text('{"skill": "kick", "made_by": "tests/test_expert_evaluate.py (untrained)"}')
    monkeypatch.setattr(weights, "FINETUNED_DIR", folder)
    pairs = ev.shipped_experts()
    assert ("kick", "deepmimic_finetuned") in pairs and ("kick", "tracking") not in pairs
    assert default_expert("kick") == "deepmimic_finetuned"
    assert DemoSpec().collect_config("kick")["expert"] == "deepmimic_finetuned"
    result = ev.evaluate_expert("kick", "deepmimic_finetuned", starts=1, seconds=0.5)
    env = mjhumanoid.load("kick", task_kwargs={"start_time": 0.0}, environment_kwargs={"time_limit": 0.5})
    act, ts, total = dm_control_policy("deepmimic_finetuned", env), env.reset(), 0.0
    while not ts.last():
        ts = env.step(act(ts))
        total += ts.reward
    assert result.phase0.reward_sum == total


def test_weights_evaluate_a_candidate_in_place_of_the_shipped_policy(tmp_path):
    import torch

    from mjhumanoid.experts import FINETUNED_DIR, DeepMimicPolicy

    shipped = ev.evaluate_expert("walk", "deepmimic_finetuned", starts=2, seconds=0.5)
    same = ev.evaluate_expert("walk", "deepmimic_finetuned", starts=2, seconds=0.5, weights=FINETUNED_DIR / "walk.pt")
    assert same.as_dict() == shipped.as_dict()
    candidate = DeepMimicPolicy.from_skill("walk").state_dict()
    torch.save(candidate, tmp_path / "best.pt")
    other = ev.evaluate_expert("walk", "deepmimic_finetuned", starts=2, seconds=0.5, weights=tmp_path / "best.pt")
    pretrained = ev.evaluate_expert("walk", "deepmimic", starts=2, seconds=0.5)
    assert [r.reward for r in other.runs] == [r.reward for r in pretrained.runs]
    with pytest.raises(SystemExit):
        ev.main(["--all", "--weights", str(tmp_path / "best.pt")])
