"""DeepMimicPolicy against an independent float64 numpy forward pass, plus its TorchRL wrapper and errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pybullet_data
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from mjhumanoid.experts import (
    EXPLORATION_NOISE,
    SKILLS,
    DeepMimicPolicy,
    deepmimic_policy,
    read_checkpoint,
    skill_checkpoint,
)
from mjhumanoid.experts.zoo import load_finetuned

ACTOR = "agent/main/actor"
NORM = "agent/resource"


@pytest.fixture(scope="module")
def checkpoints() -> dict[str, dict[str, np.ndarray]]:
    return {skill: read_checkpoint(skill_checkpoint(skill)) for skill in SKILLS}


@pytest.fixture(scope="module")
def walk() -> DeepMimicPolicy:
    return DeepMimicPolicy.from_skill("walk")


def numpy_actor(t: dict[str, np.ndarray], state: np.ndarray) -> np.ndarray:
    """DeepMimic's actor written out from pg_agent.py / tf_normalizer.py, in float64."""
    f = {name: value.astype(np.float64) for name, value in t.items()}
    x = (state.astype(np.float64) - f[f"{NORM}/s_norm/mean"]) / f[f"{NORM}/s_norm/std"]
    h = np.maximum(x @ f[f"{ACTOR}/0/dense/kernel"] + f[f"{ACTOR}/0/dense/bias"], 0)
    h = np.maximum(h @ f[f"{ACTOR}/1/dense/kernel"] + f[f"{ACTOR}/1/dense/bias"], 0)
    norm_action = h @ f[f"{ACTOR}/dense/kernel"] + f[f"{ACTOR}/dense/bias"]
    return norm_action * f[f"{NORM}/a_norm/std"] + f[f"{NORM}/a_norm/mean"]


def real_looking_states(t: dict[str, np.ndarray], batch: int, seed: int = 0) -> np.ndarray:
    """States spread like the ones the normaliser saw in training: mean + std * N(0, 1)."""
    noise = np.random.default_rng(seed).standard_normal((batch, 197))
    return (t[f"{NORM}/s_norm/mean"] + t[f"{NORM}/s_norm/std"] * noise).astype(np.float32)


@pytest.mark.parametrize("skill", SKILLS)
def test_matches_independent_numpy_forward_pass(skill: str, checkpoints: dict) -> None:
    t = checkpoints[skill]
    policy = DeepMimicPolicy.from_skill(skill)
    states = real_looking_states(t, 128)
    with torch.no_grad():
        actions = policy(torch.from_numpy(states)).numpy()
    expected = numpy_actor(t, states)
    assert actions.dtype == np.float32 and actions.shape == (128, 36)
    # float32 rounding: measured <= 2.6e-7 in normalised action units over all five skills.
    assert np.all(np.abs(actions - expected) <= 2e-6 * t[f"{NORM}/a_norm/std"])
    assert np.abs(expected - t[f"{NORM}/a_norm/mean"]).max() > 0.1  # the input actually moves the output


def test_parameters_and_normalisers_come_from_the_checkpoint(walk: DeepMimicPolicy, checkpoints: dict) -> None:
    t = checkpoints["walk"]
    assert all(p.dtype == torch.float32 for p in walk.parameters())
    assert all(b.dtype == torch.float32 for b in walk.buffers())
    assert (walk.state_size, walk.action_size) == (197, 36)
    np.testing.assert_array_equal(walk.hidden0.weight.detach().numpy(), t[f"{ACTOR}/0/dense/kernel"].T)
    np.testing.assert_array_equal(walk.output.bias.detach().numpy(), t[f"{ACTOR}/dense/bias"])
    np.testing.assert_array_equal(walk.state_std.numpy(), t[f"{NORM}/s_norm/std"])
    np.testing.assert_array_equal(walk.action_mean.numpy(), t[f"{NORM}/a_norm/mean"])
    # The phase input is normalised by DeepMimic's fixed offset -0.5 and scale 2 (never re-estimated).
    assert (walk.state_mean[0].item(), walk.state_std[0].item()) == (0.5, 0.5)


def test_exploration_std_is_the_agent_files_noise_times_action_std(walk: DeepMimicPolicy) -> None:
    agent = json.loads(Path(pybullet_data.getDataPath(), "data", "agents", "ct_agent_humanoid_ppo.txt").read_text())
    assert agent["ExpParamsBeg"]["Noise"] == agent["ExpParamsEnd"]["Noise"] == EXPLORATION_NOISE
    torch.testing.assert_close(walk.exploration_std, EXPLORATION_NOISE * walk.action_std)


@pytest.mark.parametrize("batch_shape", [(), (1,), (5,), (2, 3), (0,)])
def test_batch_shapes(batch_shape: tuple[int, ...], walk: DeepMimicPolicy, checkpoints: dict) -> None:
    n = int(np.prod(batch_shape))
    flat = torch.from_numpy(real_looking_states(checkpoints["walk"], n, seed=n))
    with torch.no_grad():
        actions = walk(flat.reshape(*batch_shape, 197))
        assert actions.shape == (*batch_shape, 36)
        torch.testing.assert_close(actions.reshape(n, 36), walk(flat), rtol=1e-6, atol=1e-6)


def test_double_precision_copy(walk: DeepMimicPolicy, checkpoints: dict) -> None:
    t = checkpoints["walk"]
    states = real_looking_states(t, 8)
    double = DeepMimicPolicy.from_skill("walk").double()
    with torch.no_grad():
        actions = double(torch.from_numpy(states).double()).numpy()
    np.testing.assert_allclose(actions, numpy_actor(t, states), rtol=1e-12, atol=1e-12)


def test_tensordict_module(walk: DeepMimicPolicy, checkpoints: dict) -> None:
    states = torch.from_numpy(real_looking_states(checkpoints["walk"], 4))
    module = walk.as_tensordict_module()
    assert isinstance(module, TensorDictModule) and module.in_keys == ["state"] and module.out_keys == ["action"]
    with torch.no_grad():
        out = module(TensorDict({"state": states}, batch_size=[4]))
        torch.testing.assert_close(out["action"], walk(states))
        nested = walk.as_tensordict_module(in_keys=[("observation", "state")], out_keys=[("agent", "action")])
        out = nested(TensorDict({"observation": {"state": states}}, batch_size=[4]))
        torch.testing.assert_close(out["agent", "action"], walk(states))
    with pytest.raises(ValueError, match="expected one input and one output key"):
        walk.as_tensordict_module(in_keys=["a", "b"])


def test_input_errors_are_clear(walk: DeepMimicPolicy) -> None:
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 197\], got \[3, 196\]"):
        walk(torch.zeros(3, 196))
    with pytest.raises(ValueError, match=r"got \[\]"):
        walk(torch.tensor(1.0))
    with pytest.raises(TypeError, match="expects torch.float32 states .* got torch.float64"):
        walk(torch.zeros(197, dtype=torch.float64))
    with pytest.raises(TypeError, match="got torch.int64"):
        walk(torch.zeros(197, dtype=torch.int64))
    with pytest.raises(TypeError, match="expects a torch.Tensor state, got ndarray"):
        walk(np.zeros(197, np.float32))


def test_unknown_skill_lists_the_valid_ones() -> None:
    with pytest.raises(
        ValueError,
        match="unknown DeepMimic skill 'run'; valid skills: walk, jump, spinkick, backflip, walk_COMenabled",
    ):
        DeepMimicPolicy.from_skill("run")


def test_bad_tensors_are_rejected_clearly(checkpoints: dict) -> None:
    t = checkpoints["walk"]
    with pytest.raises(ValueError, match=r"missing tensors \['agent/main/actor/0/dense/kernel'\]"):
        DeepMimicPolicy.from_tensors({k: v for k, v in t.items() if k != f"{ACTOR}/0/dense/kernel"})
    with pytest.raises(ValueError, match="goal-conditioned"):
        DeepMimicPolicy.from_tensors(t | {f"{NORM}/g_norm/mean": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match="incompatible shapes"):
        DeepMimicPolicy.from_tensors(t | {f"{ACTOR}/1/dense/kernel": np.zeros((1000, 512), np.float32)})
    with pytest.raises(ValueError, match=r"agent/main/actor/dense/bias has shape \[35\], expected \[36\]"):
        DeepMimicPolicy.from_tensors(t | {f"{ACTOR}/dense/bias": np.zeros(35, np.float32)})
    with pytest.raises(ValueError, match=r"s_norm/std has shape \[196\], expected \[197\]"):
        DeepMimicPolicy.from_tensors(t | {f"{NORM}/s_norm/std": np.ones(196, np.float32)})
    with pytest.raises(ValueError, match="non-positive"):
        DeepMimicPolicy.from_tensors(t | {f"{NORM}/s_norm/std": np.zeros(197, np.float32)})


def test_from_checkpoint_errors_name_the_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    prefix = skill_checkpoint("walk")
    monkeypatch.setattr(deepmimic_policy, "_USED", (*deepmimic_policy._USED, f"{ACTOR}/extra"))
    with pytest.raises(ValueError, match=rf"^{prefix}: not a DeepMimic actor checkpoint: missing tensors"):
        DeepMimicPolicy.from_checkpoint(prefix)
    (tmp_path / "cut.ckpt.index").write_bytes(Path(prefix + ".index").read_bytes())
    (tmp_path / "cut.ckpt.data-00000-of-00001").write_bytes(b"")
    with pytest.raises(ValueError, match="cut.ckpt.data-00000-of-00001: tensor .* but the shard has only 0"):
        DeepMimicPolicy.from_checkpoint(tmp_path / "cut.ckpt")


def test_weights_digest_names_the_weights_whatever_file_they_came_from(walk: DeepMimicPolicy, tmp_path: Path) -> None:
    """The digest a dataset card records: equal for the same weights read from a TF checkpoint or a ``.pt``,
    changed by one float32 step in one weight, and the one every shipped fine-tuned card states."""
    from mjhumanoid.experts import FINETUNED_DIR, finetuned_skills

    torch.save(walk.state_dict(), tmp_path / "walk.pt")
    assert load_finetuned("walk", tmp_path / "walk.pt").weights_sha256() == walk.weights_sha256()
    nudged = DeepMimicPolicy.from_skill("walk")
    with torch.no_grad():
        nudged.output.bias[0] = torch.nextafter(nudged.output.bias[0], torch.tensor(np.inf))
    assert nudged.weights_sha256() != walk.weights_sha256()
    assert finetuned_skills()
    for skill in finetuned_skills():
        card = json.loads((FINETUNED_DIR / f"{skill}.json").read_text())
        assert card["weights_sha256"] == load_finetuned(skill).weights_sha256(), skill
