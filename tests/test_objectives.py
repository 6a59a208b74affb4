"""The objectives (eqs. 1, 6, 7 and our composition KL) on real DeepMimic clip windows (tests/clip_windows.py)."""

from __future__ import annotations

import doctest

import pytest
import torch
from clip_windows import ACTION_DIM, STATE_DIM, SUBSKILLS, composite_batch
from tensordict import TensorDict

from svae_torchrl import keys
from svae_torchrl.cvae.modules import (
    EncoderConfig,
    PolicyConfig,
    WaveNetConfig,
    make_encoder_network,
    make_policy_network,
    make_state_decoder_network,
    make_variational_network,
)
from svae_torchrl.cvae.modules.distributions import diag_gaussian_log_prob, kl_to_standard_normal
from svae_torchrl.cvae.objectives import (
    CompositionKLLoss,
    CVAELoss,
    NonVariationalMILoss,
    VariationalMILoss,
    composition_kl,
    cvae,
    nonvariational_mi,
    variational_mi,
)

LATENT = 4
ENCODER = EncoderConfig(hidden_size=16, attention_size=16)


def make_loss(kind: str, **kwargs):
    """A loss of the given kind over small, freshly seeded networks."""
    torch.manual_seed(0)
    nets = (make_encoder_network(STATE_DIM, LATENT, ENCODER),
            make_state_decoder_network(STATE_DIM, LATENT, WaveNetConfig(16, 16, dilations=(1, 2, 4))),
            make_policy_network(STATE_DIM, LATENT, ACTION_DIM, PolicyConfig(hidden_sizes=(32,))))
    if kind == "cvae":
        return CVAELoss(*nets, **kwargs)
    if kind == "variational":
        return VariationalMILoss(*nets, make_variational_network(STATE_DIM, LATENT, ACTION_DIM, ENCODER), **kwargs)
    if kind == "nonvariational":
        return NonVariationalMILoss(*nets, **kwargs)
    return CompositionKLLoss(*nets, **kwargs)


def total(out: TensorDict) -> torch.Tensor:
    return sum(value for key, value in out.items() if key.startswith("loss_"))


def seeded(loss, data, seed: int = 123) -> TensorDict:
    """The loss with its noise (z, V, tau~ draws) fixed, so two evaluations differ only by the parameters."""
    torch.manual_seed(seed)
    return loss(data)


@pytest.fixture(scope="module")
def data() -> TensorDict:
    return composite_batch(6, 8)


MI_KINDS = ["variational", "nonvariational"]
ALL_KINDS = ["cvae", *MI_KINDS, "composition"]


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_forward_gives_finite_losses_and_detached_diagnostics(kind, data):
    out = make_loss(kind)(data)
    assert set(out.keys()) == set(make_loss(kind).out_keys)
    for key, value in out.items():
        assert value.shape == () and torch.isfinite(value), key
        assert value.requires_grad == key.startswith("loss_"), key


def test_cvae_kl_term_is_beta_times_the_analytic_kl_per_state_entry(data):
    """loss_kl = beta * KL / (T x D): the KL over the number of state entries the window's state term averages."""
    loss = make_loss("cvae", beta=0.25)
    out = loss(data)
    kl = torch.cat([kl_to_standard_normal(*loss.posterior(data[keys.COMPLEX])).flatten(),
                    kl_to_standard_normal(*loss.posterior(data[keys.SUBSKILLS])).flatten()]).mean()
    entries = data[keys.COMPLEX].batch_size[-1] * STATE_DIM  # both groups' windows have 8 steps here
    torch.testing.assert_close(out["kl"], kl.detach())
    torch.testing.assert_close(out["loss_kl"], 0.25 * kl / entries)
    loss.beta = 0.5  # schedulable
    torch.testing.assert_close(loss(data)["loss_kl"], 0.5 * kl / entries)


def test_reconstruction_terms_are_per_step_per_entry_means(data):
    """loss_action is -log pi averaged over steps and action entries; loss_state the decoder's step_nll averaged
    over steps: neither grows with the window length or the state width."""
    loss = make_loss("cvae", reconstruct=("complex",))
    windows = data[keys.COMPLEX]
    torch.manual_seed(5)
    out = loss(TensorDict({keys.COMPLEX: windows}, batch_size=[6]))
    torch.manual_seed(5)
    loc, scale = loss.posterior(windows)
    decoded = loss.decode(windows, loc + scale * torch.randn_like(loc))
    action_nll = -diag_gaussian_log_prob(windows[keys.ACTION], decoded[keys.ACTION_LOC], decoded[keys.ACTION_SCALE])
    torch.testing.assert_close(out["loss_action"], action_nll.mean() / ACTION_DIM)
    decoder = loss.state_decoder_network.module
    params = (decoded[keys.NEXT_STATE_LOC], decoded[keys.NEXT_STATE_SCALE], decoded[keys.NEXT_STATE_LOGITS])
    torch.testing.assert_close(out["loss_state"],
                               decoder.step_nll(params, windows[keys.STATE], windows[keys.NEXT_STATE]).mean())


def test_the_rollout_term_is_the_free_running_error_and_trains_the_encoder_through_z(data):
    """loss_rollout = rollout_weight x MSE (state stds) of the decoder's own rollout from each window's first
    state under that window's z; its gradient reaches the encoder, which teacher forcing barely asks for."""
    loss = make_loss("cvae", rollout_weight=2.0)
    assert {"loss_rollout", "rollout_mse"} <= set(loss.out_keys)
    torch.manual_seed(7)
    out = loss(data)
    torch.manual_seed(7)
    groups = []
    for key in (keys.COMPLEX, keys.SUBSKILLS):
        loc, scale = loss.posterior(data[key])
        z = loc + scale * torch.randn_like(loc)
        groups.append((data[key], z))
    decoder = loss.state_decoder_network.module
    expected = []
    for windows, z in groups:
        states = windows[keys.STATE].reshape(-1, 8, STATE_DIM)
        generated = decoder.rollout(states[:, 0], z.reshape(-1, LATENT), 8)[:, 1:]
        target = windows[keys.NEXT_STATE].reshape(-1, 8, STATE_DIM)
        expected.append(decoder.state_error(generated, target).pow(2).mean(dim=(1, 2)))
    torch.testing.assert_close(out["rollout_mse"], torch.cat(expected).mean())
    torch.testing.assert_close(out["loss_rollout"].detach(), 2.0 * out["rollout_mse"])
    out["loss_rollout"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.encoder_network.parameters())
    assert "loss_rollout" not in make_loss("cvae")(data).keys()  # off by default: eq. 1 alone


def test_a_few_steps_on_the_rollout_term_lower_the_free_running_error(data):
    loss = make_loss("cvae", rollout_weight=1.0, rollout_noise=0.05)
    optimiser = torch.optim.Adam(loss.parameters(), lr=3e-3)
    before = seeded(loss, data)["rollout_mse"]
    for step in range(15):
        optimiser.zero_grad()
        seeded(loss, data, seed=step)["loss_rollout"].backward()
        optimiser.step()
    assert seeded(loss, data)["rollout_mse"] < 0.7 * before


def test_cvae_reconstructs_a_plain_window_batch():
    windows = composite_batch(4, 8)[keys.COMPLEX]
    out = make_loss("cvae", reconstruct=("complex",))(TensorDict({keys.COMPLEX: windows}, batch_size=[4]))
    assert torch.isfinite(total(out))


@pytest.mark.parametrize("kind", MI_KINDS)
@pytest.mark.parametrize("source", ["subskill_sum", "complex_posterior"])
def test_a_gradient_step_on_the_mi_term_raises_its_bound(kind, source, data):
    """The sign check: the paper's "+ lambda L_I" would lower the bound; -lambda * bound / entries raises it."""
    loss = make_loss(kind, lmbda=2.0, tau_source=source)
    before = seeded(loss, data)
    entries = LATENT * (len(SUBSKILLS) if kind == "nonvariational" else 1)  # eq. 7 scores M x L entries
    torch.testing.assert_close(before["loss_mi"].detach(), -2.0 * before["mi_bound"] / entries)
    before["loss_mi"].backward()
    with torch.no_grad():
        for p in loss.parameters():
            if p.grad is not None:
                p -= 1e-3 * p.grad
    after = seeded(loss, data)
    assert after["mi_bound"] > before["mi_bound"] + 1e-4


def test_with_tau_generated_from_V_training_makes_the_variational_bound_positive_on_real_windows():
    """Eq. 6 with tau~ decoded from V: Q_alpha learns to read V back from tau~, so the bound on I(V; tau~)
    rises above 0. From the complex window's posterior, which the batch draws independently of the subskill
    windows, I(V; tau~) = 0 and the bound stays near 0."""
    late_bounds = {}
    for source in ("subskill_sum", "complex_posterior"):
        loss = make_loss("variational", lmbda=5.0, tau_source=source)
        optimiser = torch.optim.Adam(loss.parameters(), lr=3e-3)
        bounds = []
        for step in range(60):
            out = seeded(loss, composite_batch(8, 8, seed=step), seed=step)
            optimiser.zero_grad()
            total(out).backward()
            optimiser.step()
            bounds.append(out["mi_bound"].item())
        late_bounds[source] = sum(bounds[-15:]) / 15
    assert late_bounds["subskill_sum"] > 0.5, late_bounds
    assert late_bounds["subskill_sum"] > late_bounds["complex_posterior"] + 0.5, late_bounds


def test_a_gradient_step_on_the_composition_term_lowers_its_kl(data):
    loss = make_loss("composition", lmbda=2.0)
    before = seeded(loss, data)
    before["loss_composition"].backward()
    with torch.no_grad():
        for p in loss.parameters():
            if p.grad is not None:
                p -= 1e-3 * p.grad
    assert seeded(loss, data)["composition_kl"] < before["composition_kl"] - 1e-4


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_each_loss_decreases_over_a_few_dozen_steps_on_real_windows(kind, data):
    loss = make_loss(kind, lmbda=0.5) if kind != "cvae" else make_loss(kind)
    optimiser = torch.optim.Adam(loss.parameters(), lr=3e-3)
    before = total(seeded(loss, data)).item()
    for step in range(30):
        optimiser.zero_grad()
        total(seeded(loss, data, seed=step)).backward()
        optimiser.step()
    after = total(seeded(loss, data)).item()
    assert after < before - 0.1 * abs(before), (before, after)


@pytest.mark.parametrize("kind", MI_KINDS)
def test_both_tau_sources_generate_tau_and_train_the_decoders(kind, data):
    """With tau_source="subskill_sum" the bound ignores the complex window beyond its first state; with
    "complex_posterior" it
    depends on it (through q(z | complex)). Either way the bound's gradient reaches the state decoder through
    tau~, and the policy where the bound reads tau~'s actions (Q_alpha of eq. 6; eq. 7's q(z | s_1:T) does not)."""
    later_changed = data.clone()
    later_changed[keys.COMPLEX, keys.STATE][:, 1:] += 0.5
    for source in ("subskill_sum", "complex_posterior"):
        loss = make_loss(kind, tau_source=source, num_samples=2)
        out = seeded(loss, data)
        depends = not torch.isclose(out["mi_bound"], seeded(loss, later_changed)["mi_bound"])
        assert depends == (source == "complex_posterior"), source
        out["loss_mi"].backward()
        for net, reached in ((loss.state_decoder_network, True), (loss.policy_network, kind == "variational")):
            assert reached == any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters()), source


def test_tau_is_the_cached_rollout_from_the_complex_first_state(data):
    loss = make_loss("nonvariational", tau_mode="mean")
    first = data[keys.COMPLEX, keys.STATE][:, 0]
    z = torch.randn(6, LATENT)
    tau = loss.generate(first, z, steps=7)
    assert tau.batch_size == (6, 8)
    expected = loss.state_decoder_network.module.rollout(first, z, 7)
    torch.testing.assert_close(tau[keys.STATE], expected)
    torch.testing.assert_close(tau[keys.ACTION], tau[keys.ACTION_LOC])


def test_sampled_tau_is_a_differentiable_draw_around_the_mean(data):
    loss = make_loss("variational", tau_mode="sample")
    first = data[keys.COMPLEX, keys.STATE][:, 0]
    z = torch.randn(6, LATENT, requires_grad=True)
    tau = loss.generate(first, z, steps=7)
    mean_states = loss.state_decoder_network.module.rollout(first, z, 7, mode="mean")
    assert not torch.allclose(tau[keys.STATE][:, 1:], mean_states[:, 1:])
    assert not torch.allclose(tau[keys.ACTION], tau[keys.ACTION_LOC])
    (grad,) = torch.autograd.grad(tau[keys.STATE].sum() + tau[keys.ACTION].sum(), z)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_set_keys_renames_the_groups(data):
    loss = make_loss("composition")
    loss.set_keys(complex="spinkick", subskills=("demos", "parts"))
    renamed = TensorDict({"spinkick": data[keys.COMPLEX], "demos": {"parts": data[keys.SUBSKILLS]}}, batch_size=[6])
    reference = seeded(make_loss("composition"), data)
    torch.testing.assert_close(seeded(loss, renamed)["composition_kl"], reference["composition_kl"])


def test_bad_inputs_fail_with_clear_errors(data):
    loss = make_loss("nonvariational")
    with pytest.raises(ValueError, match="needs a 'subskills' window batch"):
        loss(data.exclude(keys.SUBSKILLS))
    with pytest.raises(ValueError, match="NaN"):
        broken = data.clone()
        broken[keys.SUBSKILLS, keys.NEXT_STATE][0, 1, 2, 3] = float("nan")
        loss(broken)
    with pytest.raises(ValueError, match=r"subskills windows must have batch size \[B, M, T\]"):
        loss(TensorDict({keys.COMPLEX: data[keys.COMPLEX], keys.SUBSKILLS: data[keys.SUBSKILLS][:, 0]}, [6]))
    with pytest.raises(ValueError, match="need T >= 2"):
        loss(TensorDict({keys.COMPLEX: data[keys.COMPLEX][:, :1], keys.SUBSKILLS: data[keys.SUBSKILLS]}, [6]))
    wrong_state = data.clone()
    wrong_state[keys.COMPLEX].set(keys.STATE, torch.zeros(6, 8, STATE_DIM + 1))
    with pytest.raises(ValueError, match="must have shape"):
        loss(wrong_state)
    wrong_action = data.clone()
    wrong_action[keys.COMPLEX].set(keys.ACTION, torch.zeros(6, 8, ACTION_DIM - 1))
    with pytest.raises(ValueError, match="action targets"):
        loss(wrong_action)
    with pytest.raises(ValueError, match="tau_source"):
        make_loss("nonvariational", tau_source="subskills")
    with pytest.raises(ValueError, match="reconstruct"):
        make_loss("cvae", reconstruct=("everything",))


@pytest.mark.parametrize("module", [cvae, variational_mi, nonvariational_mi, composition_kl])
def test_docstring_examples_run(module):
    torch.manual_seed(0)
    result = doctest.testmod(module, raise_on_error=False)
    assert result.attempted > 0 and result.failed == 0
