"""The state normaliser: fitted statistics, the inverse map, and networks that keep raw states in and out."""

from __future__ import annotations

import pytest
import torch
from clip_windows import ACTION_DIM, STATE_DIM, composite_batch

from svae_torchrl import keys
from svae_torchrl.cvae.modules import ConditionalWaveNet, GaussianPolicy, PolicyConfig, WaveNetConfig
from svae_torchrl.cvae.normalizer import StateNormalizer


@pytest.fixture(scope="module")
def states() -> torch.Tensor:
    return composite_batch(8, 8)[keys.COMPLEX, keys.STATE]  # real clip states, [B, T, D]


def test_fit_gives_zero_mean_unit_std_with_a_floor(states):
    normalizer = StateNormalizer(STATE_DIM).fit_(states, min_std=0.05)
    flat = states.reshape(-1, STATE_DIM)
    spread = flat.std(0, correction=0)
    assert (spread < 0.05).any() and (spread > 0.05).any()  # the clips have nearly constant entries too
    torch.testing.assert_close(normalizer(flat).mean(0), torch.zeros(STATE_DIM), atol=1e-5, rtol=0)
    wide = spread > 0.05
    torch.testing.assert_close(normalizer(flat).std(0, correction=0)[wide], torch.ones(int(wide.sum())))
    assert (normalizer.scale >= 0.05).all()
    torch.testing.assert_close(normalizer.denormalize(normalizer(flat)), flat, atol=1e-5, rtol=1e-5)
    assert set(normalizer.state_dict()) == {"loc", "scale"}
    with pytest.raises(ValueError, match="need states"):
        normalizer.fit_(flat[:, :3])


def test_networks_see_normalised_states_and_answer_in_raw_units(states):
    """A network with a normaliser equals the same weights without one on pre-normalised states, with its
    state distribution mapped back to raw units (the Gaussian NLL differs by sum log std only)."""
    torch.manual_seed(0)
    normalizer = StateNormalizer(STATE_DIM).fit_(states)
    config = WaveNetConfig(16, 16, dilations=(1, 2))
    raw, plain = ConditionalWaveNet(STATE_DIM, 3, config, normalizer), ConditionalWaveNet(STATE_DIM, 3, config)
    plain.load_state_dict(raw.state_dict(), strict=False)
    z = torch.randn(states.shape[0], 3)
    loc, scale, _ = raw(states, z)
    loc_n, scale_n, _ = plain(normalizer(states), z)
    torch.testing.assert_close(loc, normalizer.denormalize(loc_n), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(scale, normalizer.scale * scale_n)

    policy = GaussianPolicy(STATE_DIM, 3, ACTION_DIM, PolicyConfig(hidden_sizes=(8,)), normalizer)
    bare = GaussianPolicy(STATE_DIM, 3, ACTION_DIM, PolicyConfig(hidden_sizes=(8,)))
    bare.load_state_dict(policy.state_dict(), strict=False)
    zt = z[:, None].expand(*states.shape[:-1], 3)
    torch.testing.assert_close(policy(states, zt)[0], bare(normalizer(states), zt)[0])
