"""Altered expert weights are refused with a clear error naming the file, instead of loaded and acted on.

The attack files are the real shipped weights (``mjhumanoid/experts/finetuned/``) and DeepMimic's checkpoints,
copied into ``tmp_path`` and altered there: a sign flip (the card's digest catches it), a normaliser std of 0 (NaN
actions), entries scaled by 1e30, a truncated file, a reshaped normaliser.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mjhumanoid.experts import SKILLS, deepmimic_policy, read_checkpoint, skill_checkpoint, zoo
from mjhumanoid.experts import evaluate as ev
from mjhumanoid.experts.acting import batched_expert
from mjhumanoid.experts.deepmimic_policy import MAX_MAGNITUDE, MAX_WEIGHT, MIN_STD, DeepMimicPolicy

SHIPPED = zoo.FINETUNED_DIR
NORM = "agent/resource"


@pytest.fixture
def shipped_copy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A temporary FINETUNED_DIR holding copies of the shipped walk and kick weights and cards."""
    folder = tmp_path / "finetuned"
    folder.mkdir()
    for skill in ("walk", "kick"):
        for suffix in (".pt", ".json"):
            shutil.copyfile(SHIPPED / f"{skill}{suffix}", folder / f"{skill}{suffix}")
    monkeypatch.setattr(zoo, "FINETUNED_DIR", folder)
    return folder


def _named(path: Path) -> str:
    """``path`` as a regular expression matching itself."""
    return re.escape(str(path))


def _altered(source: Path, target: Path, name: str, change) -> Path:
    """``source``'s state dict with entry ``name`` replaced by ``change(entry)``, saved at ``target``."""
    state = torch.load(source, weights_only=True)
    state[name] = change(state[name].clone())
    torch.save(state, target)
    return target


def test_a_sign_flipped_shipped_walk_is_refused_naming_the_weights_and_its_card(shipped_copy: Path) -> None:
    assert zoo.load_finetuned("walk").weights_sha256() == json.loads((shipped_copy / "walk.json").read_text())[
        "weights_sha256"]  # the untouched copy loads: its card's digest is the policy's
    weights, card = shipped_copy / "walk.pt", shipped_copy / "walk.json"
    _altered(weights, weights, "output.weight", lambda w: -w)
    flipped = torch.load(weights, weights_only=True)["output.weight"]
    assert bool(torch.isfinite(flipped).all()) and float(flipped.abs().max()) < MAX_WEIGHT  # plausible-looking
    refused = rf"^{_named(weights)} does not hold the weights its card {_named(card)} records"
    with pytest.raises(ValueError, match=refused):
        zoo.load_finetuned("walk")
    with pytest.raises(ValueError, match=rf"{_named(weights)} does not hold"):
        zoo.load_finetuned("walk", path=weights)  # the shipped file named explicitly is the shipped file
    with pytest.raises(ValueError, match=rf"{_named(weights)} does not hold"):
        batched_expert("deepmimic_finetuned", "walk")  # what svae-collect acts with
    with pytest.raises(SystemExit, match=rf"^evaluate: {_named(weights)} does not hold"):  # a message, no traceback
        ev.main(["--skill", "walk", "--expert", "deepmimic_finetuned", "--starts", "1", "--seconds", "0.1"])


def test_a_card_recording_other_weights_refuses_a_shipped_residual_policy(shipped_copy: Path) -> None:
    card = shipped_copy / "kick.json"
    record = json.loads(card.read_text())
    assert zoo.load_finetuned("kick").weights_sha256() == record["weights_sha256"]
    record["weights_sha256"] = "0" * 64
    card.write_text(json.dumps(record))
    refused = rf"^{_named(shipped_copy / 'kick.pt')} .* card {_named(card)} records .*the card's 0000"
    with pytest.raises(ValueError, match=refused):
        zoo.load_finetuned("kick")


def test_a_card_without_a_digest_and_a_candidate_outside_the_folder_load_unchecked(shipped_copy: Path,
                                                                                   tmp_path: Path) -> None:
    """Only the shipped file is held to a card: a run's candidate, or weights dropped in with a hand-written card
    that records no digest (tests/test_presets.py does so), load as they are."""
    candidate = _altered(shipped_copy / "walk.pt", tmp_path / "best.pt", "output.weight", lambda w: -w)
    assert zoo.load_finetuned("walk", path=candidate).weights_sha256() != zoo.load_finetuned("walk").weights_sha256()
    shutil.copyfile(candidate, shipped_copy / "walk.pt")
    (shipped_copy / "walk.json").write_text('{"skill": "walk"}')
    loaded = zoo.load_finetuned("walk")
    assert torch.equal(loaded.output.weight, torch.load(candidate, weights_only=True)["output.weight"])


@pytest.mark.parametrize("skill, name, change, message", [
    ("walk", "state_std", lambda v: v.index_fill_(0, torch.tensor([5]), 0.0), "state_std .* below MIN_STD = 1e-06"),
    ("walk", "action_std", lambda v: -v, "action_std .* below MIN_STD = 1e-06"),
    ("walk", "state_mean", lambda v: v * 1e30, "state_mean .* beyond the plausible MAX_MAGNITUDE = 10000"),
    ("walk", "output.weight", lambda v: v * 1e30, "output.weight .* beyond the plausible MAX_WEIGHT = 1000"),
    ("walk", "hidden0.bias", lambda v: v + 1e4, "hidden0.bias .* beyond the plausible MAX_WEIGHT = 1000"),
    ("kick", "feedforward", lambda v: v * 1e30, "feedforward .* beyond the plausible MAX_MAGNITUDE = 10000"),
])
def test_implausible_normalisers_and_weights_are_refused_naming_the_file_and_the_bound(
        tmp_path: Path, skill: str, name: str, change, message: str) -> None:
    path = _altered(SHIPPED / f"{skill}.pt", tmp_path / f"{skill}.pt", name, change)
    with pytest.raises(ValueError, match=rf"^{_named(path)} is not a plausible DeepMimic actor: {message}"):
        zoo.load_finetuned(skill, path=path)


def test_a_zero_state_std_would_make_every_action_nan(tmp_path: Path) -> None:
    """Why the std bound exists: the poisoned file is finite, yet the actor it builds acts NaN."""
    state = torch.load(SHIPPED / "walk.pt", weights_only=True)
    state["state_std"][5] = 0.0
    policy = DeepMimicPolicy()
    policy.load_state_dict(state)
    with torch.no_grad():
        action = policy(state["state_mean"] + 0.1)
    assert not bool(torch.isfinite(action).any())


def test_shipped_actors_sit_orders_of_magnitude_inside_the_bounds() -> None:
    """The bounds refuse nothing real: every shipped fine-tuned actor and every DeepMimic actor is at least 100x
    inside each of them."""
    states = [torch.load(p, weights_only=True) for p in sorted(SHIPPED.glob("*.pt"))]
    states += [DeepMimicPolicy.from_skill(skill).state_dict() for skill in SKILLS]
    assert len(states) == len(zoo.finetuned_skills()) + len(SKILLS) >= 10
    layers = max(float(v.abs().max()) for s in states for k, v in s.items() if k.split(".")[0] in
                 ("hidden0", "hidden1", "output"))
    others = max(float(v.abs().max()) for s in states for k, v in s.items() if "." not in k)
    smallest_std = min(float(v.min()) for s in states for k, v in s.items() if k.endswith("_std"))
    assert layers * 100 < MAX_WEIGHT and others * 100 < MAX_MAGNITUDE and smallest_std > MIN_STD * 100


def test_unreadable_or_reshaped_weights_are_refused_naming_the_file(tmp_path: Path) -> None:
    cut = tmp_path / "cut.pt"
    cut.write_bytes((SHIPPED / "walk.pt").read_bytes()[:5000])
    with pytest.raises(ValueError, match=rf"^{_named(cut)} cannot be read as a torch state dict"):
        zoo.load_finetuned("walk", path=cut)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file at all")
    with pytest.raises(ValueError, match=rf"^{_named(garbage)} cannot be read as a torch state dict"):
        zoo.load_finetuned("walk", path=garbage)
    short = _altered(SHIPPED / "walk.pt", tmp_path / "short.pt", "state_mean", lambda v: v[:100])
    with pytest.raises(ValueError, match=rf"^{_named(short)} is not a plausible DeepMimic actor: .*state_mean"):
        zoo.load_finetuned("walk", path=short)
    vector = _altered(SHIPPED / "walk.pt", tmp_path / "vector.pt", "hidden0.weight", lambda v: v[0])
    with pytest.raises(ValueError, match=rf"^{_named(vector)} is not a plausible DeepMimic actor: .*matrices"):
        zoo.load_finetuned("walk", path=vector)


@pytest.mark.parametrize("tensor, change, message", [
    (f"{NORM}/s_norm/std", lambda v: np.zeros_like(v), "s_norm/std has non-positive entries"),
    (f"{NORM}/a_norm/std", lambda v: v * 0.0, "action_std .* below MIN_STD"),
    (f"{NORM}/a_norm/mean", lambda v: v + 1e30, "action_mean .* beyond the plausible MAX_MAGNITUDE"),
    ("agent/main/actor/dense/kernel", lambda v: v * 1e30, "output.weight .* beyond the plausible MAX_WEIGHT"),
])
def test_a_deepmimic_checkpoint_with_implausible_tensors_is_refused(tensor: str, change, message: str) -> None:
    tensors = read_checkpoint(skill_checkpoint("walk"))
    with pytest.raises(ValueError, match=message):
        DeepMimicPolicy.from_tensors(tensors | {tensor: change(tensors[tensor])})
    assert deepmimic_policy.check_plausible(DeepMimicPolicy.from_tensors(tensors).state_dict()) is None
