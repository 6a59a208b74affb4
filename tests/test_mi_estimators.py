"""Eqs. 6 and 7 on Gaussian latents with a known I(V; tau~) (svae_torchrl.cvae.mi_estimators).

Monte-Carlo tolerances are Z standard errors of the estimate (or of a difference of two independent ones),
so a correct estimator fails a check with probability ~6e-7; the seeds are fixed, so the tests are deterministic.
"""

import math

import pytest

from svae_torchrl.cvae.mi_estimators import counterexample, estimator_check, scale_sweep

SAMPLES = 20_000
Z = 5.0
SETTINGS = [dict(latent_dim=16, num_subskills=3, scale=1.0, noise=1.0),
            dict(latent_dim=4, num_subskills=2, scale=0.7, noise=0.3)]


def _eq7_closed_form(latent_dim: int, num_subskills: int, scale: float, noise: float) -> float:
    """H(V) - M H(z_i | tau~) for tau~ = V + noise, written out."""
    m, var, noise_var = num_subskills, scale**2, noise**2
    return (0.5 * latent_dim * math.log(2 * math.pi * math.e * m * var)
            - 0.5 * m * latent_dim * math.log(2 * math.pi * math.e * var * ((m - 1) * var + noise_var)
                                              / (m * var + noise_var)))


@pytest.mark.parametrize("settings", SETTINGS)
def test_eq6_with_the_exact_posterior_recovers_the_true_mi(settings):
    check = estimator_check(**settings, samples=SAMPLES, seed=1)
    l, m, s, sigma = (settings[k] for k in ("latent_dim", "num_subskills", "scale", "noise"))
    assert check["true_mi"] == pytest.approx(0.5 * l * math.log(1 + m * s**2 / sigma**2), rel=1e-12)
    # log p(V | tau~) is a constant minus chi^2_L / 2: its per-sample variance is L / 2
    assert check["variational_mi_se"] == pytest.approx(math.sqrt(l / 2 / SAMPLES), rel=0.05)
    assert abs(check["variational_mi"] - check["true_mi"]) < Z * check["variational_mi_se"]


@pytest.mark.parametrize("settings", SETTINGS)
def test_eq6_with_a_misspecified_q_is_below_the_true_mi(settings):
    check = estimator_check(**settings, samples=SAMPLES, seed=2)
    se = check["misspecified_variational_mi_se"]
    assert abs(check["misspecified_variational_mi"] - check["misspecified_variational_mi_exact"]) < Z * se
    assert check["misspecified_variational_mi"] < check["true_mi"] - Z * se
    assert check["misspecified_variational_mi"] < check["variational_mi"]


@pytest.mark.parametrize("settings", SETTINGS)
def test_eq7_with_the_exact_conditionals_matches_its_closed_form(settings):
    check = estimator_check(**settings, samples=SAMPLES, seed=3)
    assert check["nonvariational_mi_exact"] == pytest.approx(_eq7_closed_form(**settings), rel=1e-12)
    assert abs(check["nonvariational_mi"] - check["nonvariational_mi_exact"]) < Z * check["nonvariational_mi_se"]


@pytest.mark.parametrize("scale", [0.5, math.sqrt(0.1), 0.1])
def test_eq7_is_not_a_lower_bound_in_the_counterexample(scale):
    check = counterexample(scale, samples=SAMPLES, seed=4)
    assert check["true_mi"] == 0.0
    assert abs(check["variational_mi"]) < Z * check["variational_mi_se"]  # eq. 6 with p(V | tau~) = p(V)
    assert check["nonvariational_mi_exact"] == pytest.approx(
        math.log(2) - 0.5 * math.log(math.pi * math.e * scale**2), rel=1e-12)
    assert abs(check["nonvariational_mi"] - check["nonvariational_mi_exact"]) < Z * check["nonvariational_mi_se"]
    assert check["nonvariational_mi"] > check["true_mi"] + Z * check["nonvariational_mi_se"]


def test_counterexample_eq7_is_negative_at_unit_scale():
    """At s = 1 eq. 7 happens to sit below I = 0 (ln 2 - 1/2 ln(pi e) = -0.379): its sign is set by the scale."""
    check = counterexample(1.0, samples=SAMPLES, seed=4)
    assert check["positive_below_scale"] < 1.0
    assert check["nonvariational_mi"] < -Z * check["nonvariational_mi_se"]


def test_scale_sweep_shifts_eq7_by_one_minus_m_l_ln_s_and_leaves_eq6():
    sweep = scale_sweep((1.0, 0.5, 0.1), latent_dim=16, num_subskills=3, noise=1.0, samples=SAMPLES, seed=5)
    for row in sweep:
        assert row["predicted_shift"] == pytest.approx((1 - 3) * 16 * math.log(row["scale"]), abs=1e-12)
        assert row["nonvariational_shift"] == pytest.approx(row["predicted_shift"], abs=1e-8)
        assert row["variational_shift"] == pytest.approx(0.0, abs=1e-8)
        assert row["true_mi"] == pytest.approx(sweep[0]["true_mi"], rel=1e-12)


@pytest.mark.parametrize("scale", [0.5, 0.1])
def test_eq7_shift_under_scaling_holds_with_independent_draws(scale):
    l, m = 16, 3
    base = estimator_check(l, m, 1.0, 1.0, samples=SAMPLES, seed=6)
    scaled = estimator_check(l, m, scale, scale, samples=SAMPLES, seed=7)
    for key, shift in (("nonvariational_mi", (1 - m) * l * math.log(scale)), ("variational_mi", 0.0)):
        tolerance = Z * math.hypot(base[f"{key}_se"], scaled[f"{key}_se"])
        assert abs(scaled[key] - base[key] - shift) < tolerance, key
