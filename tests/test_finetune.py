"""PPO fine-tuning of DeepMimic's policies in mjhumanoid: the critic, DeepMimic's exploration, real PPO steps."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mjhumanoid.experts import DeepMimicCritic, DeepMimicPolicy, read_checkpoint, skill_checkpoint
from svae_torchrl.finetune import EXPLORATORY, ExplorationGate, FinetuneConfig, _normalise_advantage, finetune

CRITIC = "agent/main/critic"
NORM = "agent/resource"


def test_critic_matches_independent_numpy_forward_pass():
    t = {k: v.astype(np.float64) for k, v in read_checkpoint(skill_checkpoint("walk")).items()}
    states = t[f"{NORM}/s_norm/mean"] + t[f"{NORM}/s_norm/std"] * np.random.default_rng(0).standard_normal((64, 197))
    x = (states - t[f"{NORM}/s_norm/mean"]) / t[f"{NORM}/s_norm/std"]
    h = np.maximum(x @ t[f"{CRITIC}/0/dense/kernel"] + t[f"{CRITIC}/0/dense/bias"], 0)
    h = np.maximum(h @ t[f"{CRITIC}/1/dense/kernel"] + t[f"{CRITIC}/1/dense/bias"], 0)
    want = (h @ t[f"{CRITIC}/dense/kernel"] + t[f"{CRITIC}/dense/bias"]) * t[f"{NORM}/val_norm/std"] \
        + t[f"{NORM}/val_norm/mean"]
    with torch.no_grad():
        got = DeepMimicCritic.from_skill("walk")(torch.as_tensor(states, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)


def test_critic_rejects_an_actor_only_checkpoint():
    tensors = {k: v for k, v in read_checkpoint(skill_checkpoint("walk")).items() if "critic" not in k}
    with pytest.raises(ValueError, match="missing tensors"):
        DeepMimicCritic.from_tensors(tensors)


def test_exploration_gate_explores_at_its_rate_and_takes_the_mean_otherwise():
    torch.manual_seed(0)
    loc, sampled = torch.zeros(20000, 36), torch.ones(20000, 36)
    action, explore = ExplorationGate(0.2)(loc, sampled)
    assert explore.shape == (20000, 1)
    assert explore.float().mean().item() == pytest.approx(0.2, abs=0.01)
    assert torch.equal(action, explore.float().expand(-1, 36))


def test_advantage_is_normalised_over_exploratory_steps_and_clipped():
    adv = torch.cat([torch.randn(1000, 1) * 3 + 5, torch.full((10, 1), 1e3)])
    explored = torch.ones(1010, 1, dtype=torch.bool)
    explored[1000:] = False
    batch = TensorDict({"advantage": adv, EXPLORATORY: explored}, batch_size=[1010])
    _normalise_advantage(batch, clip=4.0)
    assert batch["advantage"][:1000].mean().item() == pytest.approx(0.0, abs=0.01)
    assert batch["advantage"][:1000].std().item() == pytest.approx(1.0, abs=0.05)
    assert torch.all(batch["advantage"][1000:] == 4.0)


def test_missing_finetuned_weights_say_how_to_make_them(tmp_path):
    with pytest.raises(FileNotFoundError, match="finetune_policy.py"):
        DeepMimicPolicy.from_finetuned("jump", path=tmp_path / "jump.pt")


def test_ppo_iterations_on_real_episodes_move_the_actor_and_its_workers(tmp_path):
    config = FinetuneConfig(skill="walk", iterations=3, frames_per_batch=256, workers=2, envs_per_worker=4, epochs=1,
                            minibatch=64,
                            critic_warmup=1, actor_lr=1e-4, eval_interval=1, eval_seconds=0.5, eval_random_starts=1,
                            out_dir=str(tmp_path), progress=False)
    result = finetune(config)
    assert sorted(result.evaluations) == [0, 1, 2, 3]
    with (tmp_path / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3]  # 0: the pre-trained actor's evaluation
    for r in rows[1:]:
        assert 0.05 < float(r["exploratory"]) < 0.45  # DeepMimic's rate 0.2 over 256 steps
        assert 0.0 < float(r["batch_reward"]) <= 1.0 and np.isfinite(float(r["loss_critic"]))
        # The workers acted with the weights the learner has at collection time (synced every iteration).
        assert float(r["policy_lag"]) < 1e-4
    # Only the critic learns in the warm-up iteration: the deterministic evaluation is unchanged, and the
    # workers' actions in iteration 2 are still the pre-trained actor's. From iteration 2 the actor moves, and
    # iteration 3's workers act with the moved actor.
    assert result.evaluations[1] == result.evaluations[0]
    assert float(rows[2]["drift_from_pretrained"]) < 1e-4
    assert float(rows[3]["drift_from_pretrained"]) > 1e-3
    assert np.isfinite(float(rows[3]["loss_objective"]))
    card = json.loads((tmp_path / "card.json").read_text())
    assert card["frames"] == 768 and card["pretrained"] == result.evaluations[0]
    pretrained = DeepMimicPolicy.from_skill("walk")
    tuned = DeepMimicPolicy.from_finetuned("walk", path=result.last_weights)  # loads with weights_only=True
    assert not torch.equal(tuned.hidden0.weight, pretrained.hidden0.weight)
    best = DeepMimicPolicy.from_finetuned("walk", path=result.best_weights)
    if result.best_iteration == 0:  # nothing beat the pre-trained actor: it is what best.pt holds
        assert torch.equal(best.hidden0.weight, pretrained.hidden0.weight)
    if result.best_iteration == 3:
        assert torch.equal(best.hidden0.weight, tuned.hidden0.weight)


def test_a_stopped_run_resumes_from_its_checkpoint_and_refuses_other_settings(tmp_path):
    def config(**kw):
        return FinetuneConfig(**{**dict(skill="walk", iterations=2, frames_per_batch=128, workers=1,
                                        envs_per_worker=4,
                                        epochs=1, minibatch=64, critic_warmup=0, actor_lr=1e-4, eval_interval=1,
                                        eval_seconds=0.3, eval_random_starts=1, checkpoint_interval=1,
                                        out_dir=str(tmp_path), progress=False), **kw})

    finetune(config())
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert saved["iteration"] == 2 and saved["generation"] == 0
    with pytest.raises(ValueError, match="--resume true"):
        finetune(config(iterations=3))
    with pytest.raises(ValueError, match="actor_lr"):
        finetune(config(iterations=3, actor_lr=1e-3, resume=True))
    result = finetune(config(iterations=3, resume=True))
    with (tmp_path / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3]
    assert float(rows[1]["batch_reward"]) == pytest.approx(saved["rows"][1]["batch_reward"])  # the log carried over
    card = json.loads((tmp_path / "card.json").read_text())
    assert card["resumed"] == 1 and card["frames"] == 3 * 128 and sorted(result.evaluations) == [0, 1, 2, 3]
    assert card["wall_s"] > saved["wall_s"] > 0  # the training time of both starts
    # The resumed learner started from the saved weights: iteration 3's drift is measured from them.
    resumed = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert resumed["iteration"] == 3 and resumed["generation"] == 1
    assert not torch.equal(resumed["policy"]["output.weight"], saved["policy"]["output.weight"])
