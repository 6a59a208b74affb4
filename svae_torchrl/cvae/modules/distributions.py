"""Closed-form diagonal-Gaussian quantities and the decoder's Gaussian-mixture output.

Every function reduces over the last (event) dimension and broadcasts over the others.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from svae_torchrl.cvae.modules.noise import standard_normal
from svae_torchrl.cvae.modules.vmap_mode import in_ensemble_call

_LOG_2PI = math.log(2.0 * math.pi)


def diag_gaussian_log_prob(x: Tensor, loc: Tensor, scale: Tensor) -> Tensor:
    """log N(x; loc, diag(scale^2)), summed over the last dimension."""
    return (-0.5 * ((x - loc) / scale).pow(2) - scale.log() - 0.5 * _LOG_2PI).sum(-1)


def diag_gaussian_entropy(scale: Tensor) -> Tensor:
    """H(N(., diag(scale^2))) = sum_d 1/2 (1 + ln(2 pi scale_d^2)): the paper's eq. 5, per dimension, summed."""
    return (0.5 * (1.0 + _LOG_2PI) + scale.log()).sum(-1)


def kl_diag_gaussians(loc_p: Tensor, scale_p: Tensor, loc_q: Tensor, scale_q: Tensor) -> Tensor:
    """KL(N(loc_p, scale_p^2) || N(loc_q, scale_q^2)) for diagonal Gaussians, summed over the last dimension."""
    var_ratio = (scale_p / scale_q).pow(2)
    mean_term = ((loc_p - loc_q) / scale_q).pow(2)
    return 0.5 * (var_ratio + mean_term - 1.0 - var_ratio.log()).sum(-1)


def kl_to_standard_normal(loc: Tensor, scale: Tensor) -> Tensor:
    """KL(N(loc, scale^2) || N(0, I)), summed over the last dimension."""
    return 0.5 * (scale.pow(2) + loc.pow(2) - 1.0 - 2.0 * scale.log()).sum(-1)


def sum_of_independent_gaussians(loc: Tensor, scale: Tensor) -> tuple[Tensor, Tensor]:
    """The law of V = z_1 + ... + z_M for independent z_i ~ N(loc_i, scale_i^2) stacked on dim -2.

    V ~ N(sum_i loc_i, sum_i scale_i^2) (paper, section 3.2.1); returns its (loc, scale), [..., L].
    """
    return loc.sum(-2), scale.pow(2).sum(-2).sqrt()


def rsample_diag_gaussian(loc: Tensor, scale: Tensor, num_samples: int) -> Tensor:
    """Reparameterised samples loc + scale * eps on a new leading dimension: [num_samples, *loc.shape]."""
    eps = standard_normal((num_samples, *loc.shape), loc)
    return loc + scale * eps


class DiagGaussianMixture:
    """A mixture of K diagonal Gaussians over the last dimension (K = 1 is a plain diagonal Gaussian).

    Args:
        loc: component means, [..., K, D].
        scale: component standard deviations, [..., K, D].
        logits: unnormalised component log-weights, [..., K].
    """

    def __init__(self, loc: Tensor, scale: Tensor, logits: Tensor) -> None:
        if loc.shape != scale.shape or loc.shape[:-1] != logits.shape:
            raise ValueError(
                f"mixture parameters disagree: loc {tuple(loc.shape)}, scale {tuple(scale.shape)}, "
                f"logits {tuple(logits.shape)}; expected [..., K, D], [..., K, D], [..., K]"
            )
        self.loc, self.scale, self.logits = loc, scale, logits

    @property
    def num_components(self) -> int:
        return self.logits.shape[-1]

    def log_prob(self, x: Tensor) -> Tensor:
        """log p(x) for x [..., D]: logsumexp_k (log w_k + log N(x; loc_k, scale_k^2))."""
        component = diag_gaussian_log_prob(x.unsqueeze(-2), self.loc, self.scale)
        return torch.logsumexp(self.logits.log_softmax(-1) + component, dim=-1)

    @property
    def mean(self) -> Tensor:
        """E[x] = sum_k w_k loc_k, [..., D]; differentiable in every parameter."""
        if self.num_components == 1:
            return self.loc[..., 0, :]
        return (self.logits.softmax(-1).unsqueeze(-1) * self.loc).sum(-2)

    def sample(self) -> Tensor:
        """One sample, [..., D]: the component is drawn without gradient, then loc_k + scale_k * eps.

        Reparameterised within the chosen component, so gradients reach loc and scale (not the logits).
        """
        if self.num_components == 1:
            loc, scale = self.loc[..., 0, :], self.scale[..., 0, :]
        else:
            if in_ensemble_call():
                raise NotImplementedError("an ensemble step cannot sample a mixture's component (its draws are "
                                          "made ahead as Gaussian noise); train a num_mixtures > 1 model alone")
            with torch.no_grad():
                index = torch.distributions.Categorical(logits=self.logits).sample()
            index = index[..., None, None].expand(*index.shape, 1, self.loc.shape[-1])
            loc = self.loc.gather(-2, index).squeeze(-2)
            scale = self.scale.gather(-2, index).squeeze(-2)
        return loc + scale * standard_normal(loc.shape, loc)
