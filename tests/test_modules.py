"""The CVAE's networks: Gaussian algebra, WaveNet incremental generation, encoder, policy, TensorDict wrappers."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from clip_windows import ACTION_DIM, STATE_DIM, composite_batch
from hypothesis import given, settings
from hypothesis import strategies as st

from svae_torchrl import keys
from svae_torchrl.cvae.modules import (
    ConditionalWaveNet,
    DiagGaussianMixture,
    EncoderConfig,
    GaussianPolicy,
    PolicyConfig,
    StateLayout,
    TrajectoryEncoder,
    WaveNetConfig,
    make_encoder_network,
    make_policy_network,
    make_state_decoder_network,
    make_variational_network,
)
from svae_torchrl.cvae.modules.distributions import (
    diag_gaussian_entropy,
    diag_gaussian_log_prob,
    kl_diag_gaussians,
    kl_to_standard_normal,
    sum_of_independent_gaussians,
)
from svae_torchrl.cvae.normalizer import StateNormalizer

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


@pytest.fixture(scope="module")
def deepmimic_states() -> torch.Tensor:
    """Real 197-D states: the spin kick's clip poses at reference-state-initialised resets in mjhumanoid."""
    import mjhumanoid

    states = []
    for seed in range(4):
        env = mjhumanoid.load("spinkick", task_kwargs={"random": seed, "rsi": True})
        states.append(torch.as_tensor(env.reset().observation["state"], dtype=torch.float32))
        env.close()
    return torch.stack(states)


def test_the_deepmimic_layout_leaves_real_states_as_they_are_and_makes_others_valid(deepmimic_states):
    layout = StateLayout.deepmimic()
    torch.testing.assert_close(layout.project(deepmimic_states), deepmimic_states)
    torch.manual_seed(0)
    drifted = deepmimic_states + 0.5 * torch.randn_like(deepmimic_states)
    drifted[:, 0] = torch.tensor([-0.25, 0.5, 1.25, 2.0])
    valid = layout.project(drifted)
    quaternions = valid[:, layout.quaternion_index]  # [N, 15, 4]
    torch.testing.assert_close(quaternions.norm(dim=-1), torch.ones(4, 15))
    assert (quaternions[..., 0] >= 0).all()
    torch.testing.assert_close(valid[:, 0], torch.tensor([0.75, 0.5, 0.25, 0.0]))
    others = torch.ones(197, dtype=torch.bool)
    others[layout.quaternion_index.flatten()] = others[0] = False
    torch.testing.assert_close(valid[:, others], drifted[:, others])  # heights, positions, velocities untouched
    # A quaternion and its negation are one orientation: the projection gives the same state for both.
    flipped = drifted.clone()
    flipped[:, layout.quaternion_index] *= -1
    torch.testing.assert_close(layout.project(flipped), valid)


def test_phase_differences_wrap_across_the_end_of_a_cycle():
    layout = StateLayout.deepmimic()
    state, reference = torch.zeros(3, 197), torch.zeros(3, 197)
    state[:, 0], reference[:, 0] = torch.tensor([0.01, 0.99, 0.6]), torch.tensor([0.99, 0.01, 0.5])
    state[:, 5] = 2.0
    delta = layout.difference(state, reference)
    torch.testing.assert_close(delta[:, 0], torch.tensor([0.02, -0.02, 0.1]))
    torch.testing.assert_close(delta[:, 5], torch.full((3,), 2.0))


def deepmimic_decoder(states: torch.Tensor, mixtures: int = 1) -> ConditionalWaveNet:
    """A WaveNet over 197-D states with fitted state and delta normalisers and the valid-state layout."""
    torch.manual_seed(0)
    layout = StateLayout.deepmimic()
    normalizer = StateNormalizer(197).fit_(states)
    deltas = StateNormalizer(197).fit_(0.05 * torch.randn(64, 197), min_std=1e-3)
    return ConditionalWaveNet(197, LATENT, WaveNetConfig(16, 16, dilations=(1, 2), num_mixtures=mixtures),
                              normalizer, delta_normalizer=deltas, layout=layout)


@pytest.mark.parametrize(("mode", "mixtures"), [("mean", 1), ("mean", 2), ("sample", 1)])
def test_rollouts_generate_valid_states_and_the_cached_path_still_equals_the_naive_one(deepmimic_states, mode,
                                                                                    mixtures):
    net = deepmimic_decoder(deepmimic_states, mixtures)
    z = torch.randn(4, LATENT, requires_grad=True)
    outputs, grads = [], []
    for rollout in (net.rollout, net.rollout_naive):
        torch.manual_seed(1)
        states = rollout(deepmimic_states, z, 12, mode=mode)
        outputs.append(states)
        grads.append(torch.autograd.grad(states.pow(2).sum(), z)[0])
    torch.testing.assert_close(outputs[0], outputs[1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grads[0], grads[1], atol=1e-3, rtol=1e-3)  # float32 rounding over 12 x 197 entries
    generated = outputs[0][:, 1:]
    quaternions = generated[..., net.layout.quaternion_index]
    torch.testing.assert_close(quaternions.norm(dim=-1), torch.ones(4, 12, 15))
    assert (quaternions[..., 0] >= 0).all() and (generated[..., 0] >= 0).all() and (generated[..., 0] < 1).all()


def test_noise_is_fed_back_but_not_returned_and_off_by_default(deepmimic_states):
    net = deepmimic_decoder(deepmimic_states)
    z = torch.randn(4, LATENT)
    clean = net.rollout(deepmimic_states, z, 6)
    torch.manual_seed(3)
    noisy = net.rollout(deepmimic_states, z, 6, noise_std=0.1)
    torch.testing.assert_close(noisy[:, :2], clean[:, :2])  # s_2 is predicted from the demo's s_1: no noise yet
    assert not torch.allclose(noisy[:, 2:], clean[:, 2:])
    assert net.layout.project(noisy).sub(noisy).abs().max() < 1e-6  # what is returned is valid
    with pytest.raises(ValueError, match="noise_std"):
        net.rollout(deepmimic_states, z, 6, noise_std=-1.0)


def test_a_decoder_that_does_not_read_the_phase_predicts_the_same_from_any_phase_and_still_advances_it(
        deepmimic_states):
    """unread_inputs=(phase,): teacher-forced and cached (mean) predictions ignore the input phase, as the
    rollout's other entries do, while the phase is still advanced by the predicted delta; the weights and the
    checkpoint keys are those of a decoder that reads it."""
    net = deepmimic_decoder(deepmimic_states)
    blind = ConditionalWaveNet(197, LATENT, dataclasses.replace(net.config, unread_inputs=(0,)), net.normalizer,
                               delta_normalizer=net.delta_normalizer, layout=net.layout)
    blind.load_state_dict(net.state_dict())
    z, shifted = torch.randn(4, LATENT), deepmimic_states.clone()
    shifted[:, 0] = (shifted[:, 0] + 0.37) % 1.0
    windows = torch.stack([deepmimic_states, deepmimic_states.roll(1, 0)], 1)  # [4, 2, 197]
    moved = windows.clone()
    moved[..., 0] = (moved[..., 0] + 0.37) % 1.0
    delta = {name: (d(windows, z)[0] - windows.unsqueeze(-2), d(moved, z)[0] - moved.unsqueeze(-2))
             for name, d in (("reads", net), ("blind", blind))}
    torch.testing.assert_close(*delta["blind"], atol=1e-5, rtol=0)
    assert not torch.allclose(*delta["reads"], atol=1e-3)
    a, b = blind.rollout(deepmimic_states, z, 5), blind.rollout(shifted, z, 5)
    torch.testing.assert_close(a[..., 1:], b[..., 1:], atol=1e-5, rtol=0)
    torch.testing.assert_close(blind.layout.difference(b, a)[..., 0], torch.full((4, 6), 0.37), atol=1e-5, rtol=0)
    assert not torch.allclose(a[:, 1:, 0], a[:, :1, 0])  # the phase moves on
    torch.testing.assert_close(blind.rollout_naive(deepmimic_states, z, 5), a, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="unread_inputs"):
        ConditionalWaveNet(3, LATENT, WaveNetConfig(unread_inputs=(3,)))


def test_step_nll_is_the_raw_nll_in_units_of_the_delta_std_per_entry(deepmimic_states):
    """-log P in raw units = D x step_nll + sum_d log std_d (the change of variables to normalised deltas), and
    a phase step across the end of the cycle scores as the small step it is."""
    net = deepmimic_decoder(deepmimic_states)
    z = torch.randn(4, LATENT)
    state = deepmimic_states
    loc, scale, logits = (p[:, 0] for p in net(state.unsqueeze(1), z))
    next_state = loc[:, 0] + 0.3 * scale[:, 0] * torch.randn_like(state)
    next_state[:, 0] = torch.remainder(next_state[:, 0], 1.0)
    nll = net.step_nll((loc, scale, logits), state, next_state)
    raw = -diag_gaussian_log_prob(next_state + torch.floor(loc[:, 0, 0:1]) * (torch.arange(197) == 0), loc[:, 0],
                                  scale[:, 0])
    torch.testing.assert_close(197 * nll + net.delta_normalizer.scale.log().sum(), raw, atol=1e-3, rtol=1e-4)
