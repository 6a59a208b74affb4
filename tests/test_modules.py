"""The CVAE's networks: Gaussian algebra, WaveNet incremental generation, encoder, policy, TensorDict wrappers."""

from __future__ import annotations

import math

import pytest
import torch
from clip_windows import ACTION_DIM, STATE_DIM, composite_batch
from hypothesis import given, settings
from hypothesis import strategies as st

from svae_torchrl import keys
from svae_torchrl.modules import (
    ConditionalWaveNet,
    DiagGaussianMixture,
    EncoderConfig,
    GaussianPolicy,
    PolicyConfig,
    TrajectoryEncoder,
    WaveNetConfig,
    make_encoder_network,
    make_policy_network,
    make_state_decoder_network,
    make_variational_network,
)
from svae_torchrl.modules.distributions import (
    diag_gaussian_entropy,
    diag_gaussian_log_prob,
    kl_diag_gaussians,
    kl_to_standard_normal,
    sum_of_independent_gaussians,
)
from svae_torchrl.normalizer import StateNormalizer

LATENT = 4
SMALL_WAVENET = WaveNetConfig(residual_channels=16, skip_channels=16, dilations=(1, 2, 4))


def test_entropy_of_V_matches_a_monte_carlo_estimate():
    """H(V) of eq. 5 for V = z_1 + z_2 + z_3 against a histogram estimate from samples of the z_i themselves."""
    gen = torch.Generator().manual_seed(0)
    loc = torch.randn(3, 2, generator=gen, dtype=torch.float64)
    scale = 0.2 + torch.rand(3, 2, generator=gen, dtype=torch.float64)
    samples = (loc + scale * torch.randn(400_000, 3, 2, generator=gen, dtype=torch.float64)).sum(1)  # [S, L]
    estimate = 0.0
    for dim in range(samples.shape[1]):
        counts = torch.histc(samples[:, dim], bins=400)
        width = (samples[:, dim].max() - samples[:, dim].min()) / 400
        p = counts[counts > 0] / counts.sum()
        estimate += float(-(p * (p / width).log()).sum())
    v_loc, v_scale = sum_of_independent_gaussians(loc, scale)
    assert torch.allclose(v_loc, loc.sum(0)) and torch.allclose(samples.std(0), v_scale, rtol=1e-2)
    assert float(diag_gaussian_entropy(v_scale)) == pytest.approx(estimate, abs=0.02)


def test_gaussian_closed_forms_match_torch_distributions():
    gen = torch.Generator().manual_seed(1)
    loc_p, loc_q, x = (torch.randn(5, 3, generator=gen) for _ in range(3))
    scale_p, scale_q = (0.1 + torch.rand(5, 3, generator=gen) for _ in range(2))
    p, q = torch.distributions.Normal(loc_p, scale_p), torch.distributions.Normal(loc_q, scale_q)
    std = torch.distributions.Normal(torch.zeros(3), torch.ones(3))
    torch.testing.assert_close(kl_diag_gaussians(loc_p, scale_p, loc_q, scale_q),
                               torch.distributions.kl_divergence(p, q).sum(-1))
    torch.testing.assert_close(kl_to_standard_normal(loc_p, scale_p),
                               torch.distributions.kl_divergence(p, std).sum(-1))
    torch.testing.assert_close(diag_gaussian_log_prob(x, loc_p, scale_p), p.log_prob(x).sum(-1))
    torch.testing.assert_close(diag_gaussian_entropy(scale_p), p.entropy().sum(-1))


@pytest.mark.parametrize("components", [1, 3])
def test_mixture_matches_torch_mixture(components):
    gen = torch.Generator().manual_seed(2)
    loc, x = torch.randn(4, components, 5, generator=gen), torch.randn(4, 5, generator=gen)
    scale, logits = 0.1 + torch.rand(4, components, 5, generator=gen), torch.randn(4, components, generator=gen)
    reference = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(logits=logits),
        torch.distributions.Independent(torch.distributions.Normal(loc, scale), 1))
    mixture = DiagGaussianMixture(loc, scale, logits)
    torch.testing.assert_close(mixture.log_prob(x), reference.log_prob(x))
    torch.testing.assert_close(mixture.mean, reference.mean)
    assert mixture.sample().shape == (4, 5)


@pytest.mark.parametrize("config", [
    SMALL_WAVENET,
    WaveNetConfig(residual_channels=8, skip_channels=12, kernel_size=3, dilations=(1, 3), num_stacks=2,
                  num_mixtures=3, predict_delta=False),
])
def test_incremental_steps_equal_the_full_forward_pass(config):
    """Feeding s_1..s_T one at a time through the per-layer queues gives the teacher-forced outputs at every t,
    past the receptive field (so every queue has wrapped)."""
    torch.manual_seed(0)
    net = ConditionalWaveNet(STATE_DIM, LATENT, config)
    steps = net.receptive_field + 5
    states, z = torch.randn(3, steps, STATE_DIM), torch.randn(3, LATENT)
    full = net(states, z)
    cache = net.init_cache(z)
    for t in range(steps):
        params, cache = net.step(states[:, t], cache)
        for incremental, reference in zip(params, full, strict=True):
            torch.testing.assert_close(incremental, reference[:, t], atol=1e-5, rtol=1e-5)


@settings(max_examples=15, deadline=None)
@given(kernel_size=st.integers(2, 4), dilations=st.lists(st.integers(1, 5), min_size=1, max_size=3),
       num_stacks=st.integers(1, 2), num_mixtures=st.integers(1, 3), batch=st.integers(1, 3), seed=st.integers(0, 99))
def test_incremental_steps_equal_the_full_pass_for_any_architecture(kernel_size, dilations, num_stacks, num_mixtures,
                                                                    batch, seed):
    torch.manual_seed(seed)
    config = WaveNetConfig(residual_channels=6, skip_channels=5, kernel_size=kernel_size, dilations=tuple(dilations),
                           num_stacks=num_stacks, num_mixtures=num_mixtures)
    net = ConditionalWaveNet(3, 2, config)
    steps = net.receptive_field + 2
    states, z = torch.randn(batch, steps, 3), torch.randn(batch, 2)
    full, cache = net(states, z), net.init_cache(z)
    for t in range(steps):
        params, cache = net.step(states[:, t], cache)
        for incremental, reference in zip(params, full, strict=True):
            torch.testing.assert_close(incremental, reference[:, t], atol=1e-5, rtol=1e-5)


def test_full_pass_is_causal_and_accepts_per_step_z():
    torch.manual_seed(0)
    net = ConditionalWaveNet(STATE_DIM, LATENT, SMALL_WAVENET)
    states, z = torch.randn(2, 12, STATE_DIM), torch.randn(2, LATENT)
    loc = net(states, z)[0]
    changed = states.clone()
    changed[:, 7:] += 1.0
    torch.testing.assert_close(net(changed, z)[0][:, :7], loc[:, :7])
    assert not torch.allclose(net(changed, z)[0][:, 7:], loc[:, 7:])
    torch.testing.assert_close(net(states, z.unsqueeze(1).expand(2, 12, LATENT))[0], loc)


@pytest.mark.parametrize(("mode", "mixtures", "delta"), [("mean", 2, True), ("sample", 2, True), ("mean", 1, True),
                                                          ("mean", 1, False), ("sample", 1, False)])
def test_cached_rollout_equals_naive_rollout_values_and_gradients(mode, mixtures, delta):
    """Also with a fitted state normaliser (folded into the cached path's weights) and the single-Gaussian
    mean rollout, which computes only the mean."""
    torch.manual_seed(0)
    normalizer = StateNormalizer(STATE_DIM).fit_(3.0 * torch.randn(50, STATE_DIM) + 1.0)
    config = WaveNetConfig(16, 16, dilations=(1, 2, 4), num_mixtures=mixtures, predict_delta=delta)
    net = ConditionalWaveNet(STATE_DIM, LATENT, config, normalizer)
    first = torch.randn(3, STATE_DIM)
    z = torch.randn(3, LATENT, requires_grad=True)
    outputs, grads = [], []
    for rollout in (net.rollout, net.rollout_naive):
        torch.manual_seed(1)
        states = rollout(first, z, 15, mode=mode)
        (grad,) = torch.autograd.grad(states.pow(2).sum(), z)
        outputs.append(states)
        grads.append(grad)
    assert outputs[0].shape == (3, 16, STATE_DIM)
    torch.testing.assert_close(outputs[0][:, 0], first)
    torch.testing.assert_close(outputs[0], outputs[1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grads[0], grads[1], atol=1e-4, rtol=1e-4)


def test_encoder_posterior_is_per_window_and_repeated_over_time():
    torch.manual_seed(0)
    encoder = TrajectoryEncoder(STATE_DIM, LATENT, EncoderConfig(hidden_size=16, attention_size=8))
    states = composite_batch(4, 8)[keys.SUBSKILLS, keys.STATE]  # [B, M, T, D]
    loc, scale = encoder.encode(states)
    assert loc.shape == scale.shape == (4, 3, LATENT) and (scale > 0).all()
    flat_loc, _ = encoder.encode(states.flatten(0, 1))
    torch.testing.assert_close(loc.flatten(0, 1), flat_loc)
    loc_t, _ = encoder(states)
    assert loc_t.shape == (4, 3, 8, LATENT)
    torch.testing.assert_close(loc_t[..., 5, :], loc)
    torch.testing.assert_close(encoder.encode(states[:1])[0], loc[:1], atol=1e-6, rtol=1e-5)  # rows independent


def test_policy_outputs_a_bounded_gaussian():
    config = PolicyConfig(hidden_sizes=(32,), min_log_std=-3.0, max_log_std=0.5)
    policy = GaussianPolicy(STATE_DIM, LATENT, ACTION_DIM, config)
    loc, scale = policy(torch.randn(5, 7, STATE_DIM), torch.randn(5, 7, LATENT) * 100)
    assert loc.shape == scale.shape == (5, 7, ACTION_DIM)
    assert (scale >= math.exp(-3.0) - 1e-6).all() and (scale <= math.exp(0.5) + 1e-6).all()


def test_tensordict_wrappers_write_documented_keys_on_real_windows():
    windows = composite_batch(2, 8)[keys.SUBSKILLS]  # [B, M, T]
    encoder = make_encoder_network(STATE_DIM, LATENT, EncoderConfig(hidden_size=16, attention_size=8))
    decoder = make_state_decoder_network(STATE_DIM, LATENT, WaveNetConfig(16, 16, dilations=(1, 2), num_mixtures=2))
    policy = make_policy_network(STATE_DIM, LATENT, ACTION_DIM, PolicyConfig(hidden_sizes=(32,)))
    q_alpha = make_variational_network(STATE_DIM, LATENT, ACTION_DIM, EncoderConfig(hidden_size=16, attention_size=8))
    out = encoder(windows.copy())
    out.set(keys.Z, out[keys.Z_LOC])
    out = q_alpha(policy(decoder(out)))
    expected = {
        keys.Z_LOC: (2, 3, 8, LATENT), keys.Z_SCALE: (2, 3, 8, LATENT),
        keys.NEXT_STATE_LOC: (2, 3, 8, 2, STATE_DIM), keys.NEXT_STATE_SCALE: (2, 3, 8, 2, STATE_DIM),
        keys.NEXT_STATE_LOGITS: (2, 3, 8, 2), keys.ACTION_LOC: (2, 3, 8, ACTION_DIM),
        keys.ACTION_SCALE: (2, 3, 8, ACTION_DIM), keys.Q_V_LOC: (2, 3, 8, LATENT), keys.Q_V_SCALE: (2, 3, 8, LATENT),
    }
    assert {key: tuple(out[key].shape) for key in expected} == expected


def test_bad_inputs_fail_with_clear_errors():
    net = ConditionalWaveNet(STATE_DIM, LATENT, SMALL_WAVENET)
    encoder = TrajectoryEncoder(STATE_DIM, LATENT, EncoderConfig(hidden_size=8, attention_size=8))
    policy = GaussianPolicy(STATE_DIM, LATENT, ACTION_DIM, PolicyConfig(hidden_sizes=(8,)))
    states, z = torch.randn(2, 6, STATE_DIM), torch.randn(2, LATENT)
    nan_states = states.clone()
    nan_states[1, 3, 0] = float("nan")
    with pytest.raises(ValueError, match=rf"state must have shape \[\.\.\., {STATE_DIM}\]"):
        net(torch.randn(2, 6, STATE_DIM + 1), z)
    with pytest.raises(ValueError, match="NaN"):
        net(nan_states, z)
    with pytest.raises(ValueError, match="does not match state"):
        net(states, torch.randn(3, LATENT))
    with pytest.raises(ValueError, match="encoder input must have shape"):
        encoder.encode(torch.randn(2, 6, 5))
    with pytest.raises(ValueError, match="NaN"):
        encoder.encode(nan_states)
    with pytest.raises(ValueError, match="share their leading dims"):
        policy(states, z)
    with pytest.raises(ValueError, match="mode must be"):
        net.rollout(states[:, 0], z, 3, mode="argmax")
    with pytest.raises(ValueError, match="rollout takes first_state"):
        net.rollout(states, z, 3)
    with pytest.raises(ValueError, match="kernel_size >= 2"):
        ConditionalWaveNet(STATE_DIM, LATENT, WaveNetConfig(kernel_size=1))


def test_memoised_rollout_weights_follow_parameter_and_normaliser_updates():
    """Without gradients the cached path's rearranged weights are reused; an optimiser step, a loaded state
    dict or a refitted normaliser must still show in the next rollout."""
    torch.manual_seed(0)
    normalizer = StateNormalizer(STATE_DIM)
    net = ConditionalWaveNet(STATE_DIM, LATENT, SMALL_WAVENET, normalizer)
    first, z = torch.randn(2, STATE_DIM), torch.randn(2, LATENT)
    with torch.inference_mode():
        before = net.rollout(first, z, 6)
    optimiser = torch.optim.SGD(net.parameters(), lr=0.1)
    net(torch.randn(2, 6, STATE_DIM), z)[0].sum().backward()
    optimiser.step()
    normalizer.fit_(2.0 * torch.randn(40, STATE_DIM))
    with torch.no_grad():
        after, reference = net.rollout(first, z, 6), net.rollout_naive(first, z, 6)
    assert not torch.allclose(after, before)
    torch.testing.assert_close(after, reference, atol=1e-5, rtol=1e-5)
