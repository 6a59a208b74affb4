"""Eq. 7 of the paper: eq. 1 regularised by the mutual-information bound without variational inference."""

from __future__ import annotations

from collections.abc import Mapping

from tensordict import TensorDictBase
from torch import Tensor

from svae_torchrl.cvae.modules.distributions import diag_gaussian_log_prob
from svae_torchrl.cvae.objectives._composition import TrajectoryMILoss
from svae_torchrl.cvae.objectives.cvae import Group, Posterior


class NonVariationalMILoss(TrajectoryMILoss):
    """Eq. 7 (sections 3.2 and 3.4), with the sign that maximises the bound::

        L = eq. 1 - lmbda * [ H(V) + (1/N) sum_n sum_i log q(z_n,i | tau~_n) ]

    Section 3.2 bounds H(V | tau~) <= sum_i H(z_i | tau~) and replaces the unknown p(z_i | tau~) by the
    encoder q(z | tau~), so no extra network is trained. H(V) is analytic (eq. 5).

    Which z_n,i: the derivation's term is -H(z_i | tau~) = E_{(z_i, tau~)} log p(z_i | tau~), an expectation
    over the *joint* law of a subskill embedding and the generated trajectory; with q in place of p it is a
    Barber-Agakov lower bound, E_{(z_i, tau~)} log q(z_i | tau~) <= -H(z_i | tau~), so the estimate stays a
    lower bound on I(V; tau~). Hence z_n,i ~ q(z | subskill i window) (the same reparameterised draws that
    form V_n = sum_i z_n,i), scored under q(. | tau~_n), the encoder applied to the generated states. The
    paper's words "sampling z_i ~ q(z_i | tau~)" would make the term M * (-H(q(. | tau~))), which does not
    involve the subskills at all; we read them as notation for the expectation, not as a sampler.

    Args, keyword args: as :class:`TrajectoryMILoss` (``lmbda``, ``beta``, ``reconstruct``, ``tau_source``,
    ``tau_mode``, ``num_samples``, ``rollout_weight``, ``rollout_noise``); the networks as for :class:`CVAELoss`.

    Returns: eq. 1's entries (see :class:`CVAELoss`), ``loss_mi`` = -lmbda * mean bound / (M x L), and detached
    ``mi_bound``, ``entropy_v`` (H(V)), ``log_q`` ((1/N) sum_n sum_i log q(z_n,i | tau~_n)), ``additivity_error``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from svae_torchrl.cvae.modules import (EncoderConfig, PolicyConfig, WaveNetConfig, make_encoder_network,
        ...     make_policy_network, make_state_decoder_network)
        >>> from svae_torchrl.cvae.objectives import NonVariationalMILoss
        >>> state_dim, action_dim, latent_dim = 6, 2, 3
        >>> loss = NonVariationalMILoss(
        ...     make_encoder_network(state_dim, latent_dim, EncoderConfig(hidden_size=8, attention_size=8)),
        ...     make_state_decoder_network(state_dim, latent_dim, WaveNetConfig(8, 8, dilations=(1, 2))),
        ...     make_policy_network(state_dim, latent_dim, action_dim, PolicyConfig(hidden_sizes=(16,))),
        ...     lmbda=0.1, tau_source="subskill_sum", num_samples=2)
        >>> def windows(*batch):
        ...     return TensorDict({"state": torch.randn(*batch, state_dim), "action": torch.randn(*batch, action_dim),
        ...                        ("next", "state"): torch.randn(*batch, state_dim)}, batch_size=batch)
        >>> data = TensorDict({"complex": windows(4, 10), "subskills": windows(4, 3, 8)}, batch_size=[4])
        >>> out = loss(data)
        >>> bool(torch.isclose(out["mi_bound"], out["entropy_v"] + out["log_q"]))
        True
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    """

    def bound_entries(self, posteriors: Mapping[Group, Posterior]) -> int:
        """M x L: the bound's second term sums log q over the M subskill embeddings' L entries each."""
        return posteriors["subskills"][0].shape[-2] * posteriors["subskills"][0].shape[-1]

    def log_q(self, tau: TensorDictBase, subskill_z: Tensor, v: Tensor) -> Tensor:
        """sum_i log q(z_n,i | tau~_n), [N, B]."""
        loc, scale = self.posterior(tau)  # [N, B, L]
        return diag_gaussian_log_prob(subskill_z, loc.unsqueeze(-2), scale.unsqueeze(-2)).sum(-1)
