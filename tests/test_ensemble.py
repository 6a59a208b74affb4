"""An ensemble step trains each member as the same seed trained alone (up to float reordering)."""

from __future__ import annotations

import pytest
import torch
from clip_windows import COMPLEX, SUBSKILLS, TINY_TRAIN_ARGS, clip_episode

from svae_torchrl.cvae.batches import CompositionBatches, EpisodeWindows
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.ensemble import EnsembleStep
from svae_torchrl.cvae.training import build_loss, fit_delta_normalizer, fit_normalizer, seed_everything, train

STEPS, SEEDS = 20, (0, 1, 2)


def _batches(config: TrainConfig) -> CompositionBatches:
    windows = (config.complex_window, *[config.subskill_window] * len(SUBSKILLS))
    sources = [EpisodeWindows([clip_episode(name)], window, skill=name, seed=config.seed + i)
               for i, (name, window) in enumerate(zip((COMPLEX, *SUBSKILLS), windows, strict=True))]
    return CompositionBatches(sources[0], sources[1:])


def _config(tmp_path, objective: str, seed: int) -> TrainConfig:
    return TrainConfig.from_args([*TINY_TRAIN_ARGS, "--objective", objective, "--seed", str(seed),
                                  "--steps", str(STEPS), "--log_interval", "0", "--checkpoint_interval", "0",
                                  "--rollout_weight", "1", "--rollout_noise", "0.1", "--lr", "3e-3",
                                  "--out_dir", str(tmp_path / f"{objective}_{seed}")])


def _member(config: TrainConfig):
    """What training builds before its first step, and the generator state it then has."""
    seed_everything(config.seed)
    batches = _batches(config)
    loss = build_loss(config, batches.state_dim, batches.action_dim, fit_normalizer(config, batches),
                      fit_delta_normalizer(config, batches))
    return loss, batches, torch.get_rng_state()


@pytest.mark.parametrize("objective", ["cvae", "variational_mi", "nonvariational_mi", "composition_kl"])
def test_each_member_computes_what_its_seed_computes_alone(objective, tmp_path):
    configs = [_config(tmp_path, objective, seed) for seed in SEEDS]
    alone = [train(config, _batches(config)) for config in configs]
    members = [_member(config) for config in configs]
    step = EnsembleStep([m[0] for m in members], lr=configs[0].lr, max_grad_norm=configs[0].max_grad_norm,
                        rng_states=[m[2] for m in members])
    losses = torch.stack([step([b.sample(configs[0].batch_size) for _, b, _ in members])["loss"]
                          for _ in range(STEPS)])  # [steps, K]
    expected = torch.tensor([[run.losses[s] for run in alone] for s in range(1, STEPS + 1)])
    torch.testing.assert_close(losses, expected, rtol=1e-5, atol=1e-5)
    assert len({round(v, 4) for v in losses[-1].tolist()}) == len(SEEDS)  # the members did differ
    trained = build_loss(configs[1], members[1][1].state_dim, members[1][1].action_dim)
    trained.load_state_dict(step.member_state_dict(1))  # a member's weights load into its solo model


def test_members_of_another_size_or_objective_are_refused(tmp_path):
    small, other = (_member(_config(tmp_path, o, 0)) for o in ("cvae", "composition_kl"))
    wide = _member(TrainConfig.from_args([*TINY_TRAIN_ARGS, "--latent_dim", "5", "--out_dir", str(tmp_path / "w")]))
    with pytest.raises(ValueError, match="one objective"):
        EnsembleStep([small[0], other[0]], lr=1e-3, max_grad_norm=1.0, rng_states=[small[2], other[2]])
    with pytest.raises(ValueError, match="differ in size"):
        EnsembleStep([small[0], wide[0]], lr=1e-3, max_grad_norm=1.0, rng_states=[small[2], wide[2]])
