"""The presets take the shipped experts by default: a fine-tuned policy where one is shipped (found at call time,
so weights added later need no code change), else DeepMimic's, else the tracker with the labelled root assist;
and the reproduction passes the demonstrations' noise settings through to the dataset card."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts import SKILLS as DEEPMIMIC_SKILLS
from mjhumanoid.experts import DeepMimicPolicy, finetuned_skills
from mjhumanoid.experts import zoo as weights
from svae_torchrl.reproduce.presets import EXPERT_SPECS, PRESETS, DemoSpec, default_expert, parse_expert
from svae_torchrl.rl.collect import collect_skill
from svae_torchrl.rl.data import WEIGHTS_DIGEST, load_skill, read_card, write_card


def test_defaults_are_the_shipped_fine_tuned_policy_then_deepmimic_then_tracking_with_assist():
    shipped = finetuned_skills()
    assert {"walk", "spinkick"} <= set(shipped)
    for skill in load_catalogue():
        want = ("deepmimic_finetuned" if skill in shipped else "deepmimic" if skill in DEEPMIMIC_SKILLS
                else "tracking+assist")
        assert default_expert(skill) == want, skill
    assert parse_expert("deepmimic_finetuned") == ("deepmimic_finetuned", False) and len(EXPERT_SPECS) == 4


@pytest.fixture
def finetuned_jump(tmp_path, monkeypatch):
    """A temporary FINETUNED_DIR holding the shipped weights and a jump policy 'fine-tuned' here (DeepMimic's with
    its output bias moved, so that its actions differ measurably)."""
    folder = tmp_path / "finetuned"
    folder.mkdir()
    for shipped in weights.FINETUNED_DIR.glob("*"):
        os.symlink(shipped, folder / shipped.name)
    actor = DeepMimicPolicy.from_skill("jump")
    with torch.no_grad():
        actor.output.bias += 0.05
    torch.save(actor.state_dict(), folder / "jump.pt")
    (folder / "jump.json").write_text('{"skill": "jump", "made_by": "tests/test_presets.py (a bias shift)"}')
    monkeypatch.setattr(weights, "FINETUNED_DIR", folder)
    return actor


def test_a_newly_shipped_fine_tune_becomes_the_default_and_collects_the_demos(tmp_path, finetuned_jump):
    assert default_expert("jump") == "deepmimic_finetuned" and default_expert("walk") == "deepmimic_finetuned"
    config = DemoSpec(episodes=1, time_limit=0.3).collect_config("jump")
    assert config["expert"] == "deepmimic_finetuned" and config["root_assist"] is False
    entry = collect_skill(tmp_path / "demos", "jump", config, num_envs=1)
    data, _ = load_skill(tmp_path / "demos", "jump")
    with torch.no_grad():
        tuned = torch.stack([finetuned_jump(s) for s in data["state"]])
        original = torch.stack([DeepMimicPolicy.from_skill("jump")(s) for s in data["state"]])
    assert torch.equal(data["action"], tuned) and not torch.equal(data["action"], original)
    assert entry["expert"] == "deepmimic_finetuned" and int(data["expert_id"][0]) == 2


@pytest.mark.slow
def test_the_reproduction_passes_noise_and_the_stored_action_to_the_card(tmp_path):
    from svae_torchrl.reproduce.demos import collect, dataset_notes

    preset = PRESETS["smoke"].replace(demos=DemoSpec(episodes=1, time_limit=0.2, noise_std=0.1,
                                                     noise_scale="a_norm", stored_action="expert"))
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    assert set(collect(tmp_path, preset, env)) == set(preset.skills())
    card = read_card(tmp_path)["skills"]
    for skill in preset.skills():
        assert {k: card[skill][k] for k in ("noise_std", "noise_scale", "stored_action")} == {
            "noise_std": 0.1, "noise_scale": "a_norm", "stored_action": "expert"}
    assert all("0.1 x DeepMimic's action-normaliser std per entry (stored: the expert's clean action)" in note
               for note in dataset_notes(tmp_path, preset.skills()))
    assert collect(tmp_path, preset, env) == []  # the card's settings are the preset's: nothing to redo
    network = next(s for s in preset.skills() if card[s]["expert"] != "tracking")
    tampered = read_card(tmp_path)
    tampered["skills"][network][WEIGHTS_DIGEST] = "0" * 64  # collected by other weights than those shipped now
    write_card(tmp_path, tampered)
    with pytest.raises(ValueError, match="not by those acting now"):
        collect(tmp_path, preset, env)
    with pytest.raises(ValueError, match="preset asks for"):
        collect(tmp_path, preset.replace(demos=DemoSpec(episodes=1, time_limit=0.2, noise_std=0.1,
                                                        stored_action="expert")), env)  # noise in action units
    with pytest.raises(ValueError, match="stored_action"):
        DemoSpec(stored_action="noisy")
    with pytest.raises(ValueError, match="noise_scale"):
        DemoSpec(noise_scale="radians")
