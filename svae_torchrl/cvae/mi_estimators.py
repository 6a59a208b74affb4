"""The two mutual-information estimators (eqs. 6 and 7) checked on Gaussian latents with a known I(V; tau~).

M subskill latents z_i ~ N(0, s^2 I_L) iid, V = z_1 + ... + z_M and tau~ = sum_i a_i z_i + noise, noise ~
N(0, sigma^2 I_L). Everything is jointly Gaussian, so I(V; tau~), p(V | tau~) and p(z_i | tau~) are analytic and
each estimator can be evaluated by Monte Carlo with the exact conditional in place of the learned one:

- eq. 6: H(V) + E log Q(V | tau~); with Q = p(V | tau~) it equals I(V; tau~), with any other Q it is below.
- eq. 7: H(V) + sum_i E log p(z_i | tau~) = H(V) - sum_i H(z_i | tau~), even with the exact conditionals.

a = (1, ..., 1) gives tau~ = V + noise, with I = L/2 ln(1 + M s^2 / sigma^2); a = (1, -1) and sigma = 0 give the
counterexample tau~ = z_1 - z_2, independent of V = z_1 + z_2 (I = 0). ``python -m svae_torchrl.cvae.mi_estimators``
prints the default checks as JSON (docs/mi-estimators.md).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import torch
from torch import Tensor

from svae_torchrl.cvae.modules.distributions import (
    diag_gaussian_entropy,
    diag_gaussian_log_prob,
    sum_of_independent_gaussians,
)

_DTYPE = torch.float64
SAMPLES = 100_000


def _mean_and_se(per_sample: Tensor) -> tuple[float, float]:
    """Monte-Carlo mean of per-sample estimates [n] and its standard error std / sqrt(n)."""
    return per_sample.mean().item(), (per_sample.std() / math.sqrt(per_sample.numel())).item()


def _linear_gaussian(coefficients: Sequence[float], latent_dim: int, scale: float, noise: float, samples: int,
                     seed: int) -> tuple[dict[str, float], Tensor, Tensor]:
    """Eqs. 6 and 7 with the exact conditionals for tau~ = sum_i coefficients_i z_i + noise (see the module doc),
    and the draws of V and tau~ [samples, L] they were evaluated on.

    The draws are scale * eps from a generator seeded with ``seed`` (torch's global one is left alone), so two
    calls with the same seed and shape see the same eps: the common random numbers :func:`scale_sweep` relies on.
    """
    a = torch.tensor(coefficients, dtype=_DTYPE)  # [M]
    num_subskills = a.numel()
    generator = torch.Generator().manual_seed(seed)
    z = scale * torch.randn(samples, num_subskills, latent_dim, generator=generator, dtype=_DTYPE)
    tau = (a[:, None] * z).sum(-2) + noise * torch.randn(samples, latent_dim, generator=generator, dtype=_DTYPE)
    v = z.sum(-2)

    # V's law from the independent subskill laws (paper, section 3.2.1) and H(V) (eq. 5)
    prior_scale = torch.full((num_subskills, latent_dim), scale, dtype=_DTYPE)
    _, v_scale = sum_of_independent_gaussians(torch.zeros_like(prior_scale), prior_scale)
    entropy_v = diag_gaussian_entropy(v_scale)

    # Gaussian conditioning, per latent entry: p(x | tau) = N(cov(x, tau) / var(tau) tau, var(x) - cov^2 / var(tau))
    var_z = scale**2
    var_tau = var_z * a.pow(2).sum().item() + noise**2
    cov_v_tau = var_z * a.sum().item()
    var_v_post = num_subskills * var_z - cov_v_tau**2 / var_tau
    var_z_post = var_z * (1.0 - a.pow(2) * var_z / var_tau)  # [M]
    if var_v_post <= 0.0 or bool((var_z_post <= 0.0).any()):
        raise ValueError("tau~ determines V or a z_i (noise = 0 with tau~ = V?): p(. | tau~) has no density")
    v_post_scale = torch.full((latent_dim,), math.sqrt(var_v_post), dtype=_DTYPE)
    z_post_scale = var_z_post.sqrt()[:, None].expand(num_subskills, latent_dim)

    eq6 = entropy_v + diag_gaussian_log_prob(v, cov_v_tau / var_tau * tau, v_post_scale)
    z_post_loc = (a * var_z / var_tau)[:, None] * tau[:, None, :]  # [n, M, L]
    eq7 = entropy_v + diag_gaussian_log_prob(z, z_post_loc, z_post_scale).sum(-1)
    variational, variational_se = _mean_and_se(eq6)
    nonvariational, nonvariational_se = _mean_and_se(eq7)
    rho_squared = cov_v_tau**2 / (num_subskills * var_z * var_tau)  # squared correlation of V_d and tau~_d
    return {
        "true_mi": -0.5 * latent_dim * math.log1p(-rho_squared),
        "entropy_v": entropy_v.item(),
        "variational_mi": variational,
        "variational_mi_se": variational_se,
        "nonvariational_mi": nonvariational,
        "nonvariational_mi_se": nonvariational_se,
        "nonvariational_mi_exact": (entropy_v - diag_gaussian_entropy(z_post_scale).sum()).item(),
    }, v, tau


def estimator_check(latent_dim: int = 16, num_subskills: int = 3, scale: float = 1.0, noise: float = 1.0,
                    samples: int = SAMPLES, seed: int = 0) -> dict[str, float]:
    """Eqs. 6 and 7 (nats) against the true I(V; tau~) for tau~ = V + noise.

    ``variational_mi`` uses the exact posterior p(V | tau~), so it estimates I itself; ``misspecified_variational_mi``
    uses Q(V | tau~) = N(tau~, noise^2 I), which reads tau~ as V and ignores V's prior, so it is below I by
    E KL(p(V | tau~) || Q): its expectation is L/2 ln(M s^2 / sigma^2) (``misspecified_variational_mi_exact``).
    ``nonvariational_mi`` is eq. 7 with the exact p(z_i | tau~); ``*_se`` are Monte-Carlo standard errors.
    """
    if noise <= 0.0:
        raise ValueError(f"noise must be > 0 (tau~ = V otherwise, and I is infinite), got {noise}")
    result, v, tau = _linear_gaussian([1.0] * num_subskills, latent_dim, scale, noise, samples, seed)
    misspecified, misspecified_se = _mean_and_se(
        result["entropy_v"] + diag_gaussian_log_prob(v, tau, torch.full_like(tau, noise)))
    return {
        "latent_dim": latent_dim, "num_subskills": num_subskills, "scale": scale, "noise": noise,
        "samples": samples, "seed": seed, **result,
        "misspecified_variational_mi": misspecified,
        "misspecified_variational_mi_se": misspecified_se,
        "misspecified_variational_mi_exact": 0.5 * latent_dim * math.log(num_subskills * scale**2 / noise**2),
    }


def scale_sweep(scales: Sequence[float] = (1.0, 0.5, 0.1), latent_dim: int = 16, num_subskills: int = 3,
                noise: float = 1.0, samples: int = SAMPLES, seed: int = 0) -> list[dict[str, float]]:
    """Eqs. 6 and 7 as every latent and the noise are scaled by s: I(V; tau~) does not change, eq. 7 does.

    With z_i = s eps_i and noise s eta, every conditional's mean and scale carry a factor s, so each of the
    M log p(z_i | tau~) gains -L ln s and H(V) gains +L ln s: eq. 7 moves by (1 - M) L ln s (``predicted_shift``)
    while eq. 6 (H(V) + log p(V | tau~)) does not move. Every scale reuses ``seed`` (the same eps and eta), so
    the measured shifts, relative to ``scales[0]``, carry no Monte-Carlo error.
    """
    checks = [estimator_check(latent_dim, num_subskills, s, noise * s, samples, seed) for s in scales]
    first = checks[0]
    return [{
        "scale": c["scale"], "noise": c["noise"], "true_mi": c["true_mi"],
        "variational_mi": c["variational_mi"], "nonvariational_mi": c["nonvariational_mi"],
        "variational_shift": c["variational_mi"] - first["variational_mi"],
        "nonvariational_shift": c["nonvariational_mi"] - first["nonvariational_mi"],
        "predicted_shift": (num_subskills - 1) * latent_dim * math.log(first["scale"] / c["scale"]),
    } for c in checks]


def counterexample(scale: float = 1.0, samples: int = SAMPLES, seed: int = 0) -> dict[str, float]:
    """Scalar z_1, z_2 ~ N(0, s^2) iid and tau~ = z_1 - z_2: V = z_1 + z_2 is independent of tau~, so I = 0.

    Eq. 6 with the exact posterior (here p(V | tau~) = p(V)) gives 0; eq. 7 with the exact p(z_i | tau~) =
    N(+-tau~/2, s^2/2) gives ln 2 - 1/2 ln(pi e s^2) (``nonvariational_mi_exact``), above I = 0 for every
    s < 2 / sqrt(pi e) (``positive_below_scale``) and unbounded as s -> 0: it is not a lower bound.
    """
    result, _, _ = _linear_gaussian([1.0, -1.0], 1, scale, 0.0, samples, seed)
    return {"scale": scale, "samples": samples, "seed": seed, **result,
            "positive_below_scale": 2.0 / math.sqrt(math.pi * math.e)}


if __name__ == "__main__":
    print(json.dumps({"estimator_check": estimator_check(), "scale_sweep": scale_sweep(),
                      "counterexample": [counterexample(s) for s in (1.0, 0.5, math.sqrt(0.1), 0.1)]}, indent=2))
