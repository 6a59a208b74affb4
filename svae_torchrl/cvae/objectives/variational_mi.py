"""Eq. 6 of the paper: eq. 1 regularised by the variational mutual-information bound L_I(tau~, Q_alpha)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor

from svae_torchrl import keys
from svae_torchrl.cvae.modules.distributions import diag_gaussian_log_prob
from svae_torchrl.cvae.objectives._composition import TauMode, TauSource, TrajectoryMILoss
from svae_torchrl.cvae.objectives.cvae import GROUPS, CVAELoss, Group


class VariationalMILoss(TrajectoryMILoss):
    """Eq. 6 (section 3.3), with the sign that maximises the bound::

        L = eq. 1 - lmbda * L_I(tau~, Q_alpha),   L_I = E_{V, tau~} [ log Q_alpha(V | tau~) ] + H(V)

    L_I lower-bounds I(V; tau~) (section 3.1, as in InfoGAN) for any Q_alpha; Q_alpha, a learned diagonal
    Gaussian over V given tau~ (``variational_network``), is trained by the same loss, which tightens the bound.
    V = z_1 + ... + z_M with z_i ~ q(z | subskill i window), reparameterised; H(V) analytic (eq. 5); tau~ and
    its sources as in :class:`TrajectoryMILoss`.

    Args:
        encoder_network, state_decoder_network, policy_network: as for :class:`CVAELoss`.
        variational_network: Q_alpha(V | tau~), reading tau~'s state and action; see
            :func:`svae_torchrl.cvae.modules.make_variational_network`.

    Keyword Args:
        lmbda: the paper's lambda > 0, weight of the bound (schedulable). Default 1.0.
        beta: weight of eq. 1's KL term. Default 1.0.
        reconstruct: groups eq. 1 is applied to. Default ``("complex", "subskills")``.
        tau_source: ``"subskill_sum"`` (default: V) or ``"complex_posterior"`` (the paper's reading): the latent
            tau~ is generated from (see :class:`TrajectoryMILoss`).
        tau_mode: ``"mean"`` (default) or ``"sample"``: how the rollout feeds back its predictions.
        num_samples: N draws of (z_1:M, V, tau~) per row. Default 1.
        rollout_weight, rollout_noise: the free-running term, as for :class:`CVAELoss`. Default 0 (off).

    Returns: eq. 1's entries (see :class:`CVAELoss`), ``loss_mi`` = -lmbda * mean bound / L, and detached
    ``mi_bound``, ``entropy_v`` (H(V)), ``log_q`` (E log Q_alpha(V|tau~)), ``additivity_error``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from svae_torchrl.cvae.modules import (EncoderConfig, PolicyConfig, WaveNetConfig, make_encoder_network,
        ...     make_policy_network, make_state_decoder_network, make_variational_network)
        >>> from svae_torchrl.cvae.objectives import VariationalMILoss
        >>> state_dim, action_dim, latent_dim = 6, 2, 3
        >>> small = EncoderConfig(hidden_size=8, attention_size=8)
        >>> loss = VariationalMILoss(
        ...     make_encoder_network(state_dim, latent_dim, small),
        ...     make_state_decoder_network(state_dim, latent_dim, WaveNetConfig(8, 8, dilations=(1, 2))),
        ...     make_policy_network(state_dim, latent_dim, action_dim, PolicyConfig(hidden_sizes=(16,))),
        ...     make_variational_network(state_dim, latent_dim, action_dim, small),
        ...     lmbda=0.1, tau_source="complex_posterior")
        >>> def windows(*batch):
        ...     return TensorDict({"state": torch.randn(*batch, state_dim), "action": torch.randn(*batch, action_dim),
        ...                        ("next", "state"): torch.randn(*batch, state_dim)}, batch_size=batch)
        >>> data = TensorDict({"complex": windows(4, 10), "subskills": windows(4, 3, 8)}, batch_size=[4])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_action', 'loss_kl', 'loss_mi', 'loss_state']
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    """

    @dataclass
    class _AcceptedKeys(CVAELoss._AcceptedKeys):
        """As :class:`CVAELoss`'s, plus q_v_loc, q_v_scale: the variational network's outputs."""

        q_v_loc: NestedKey = keys.Q_V_LOC
        q_v_scale: NestedKey = keys.Q_V_SCALE

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        encoder_network: TensorDictModule,
        state_decoder_network: TensorDictModule,
        policy_network: TensorDictModule,
        variational_network: TensorDictModule,
        *,
        lmbda: float = 1.0,
        beta: float = 1.0,
        reconstruct: Iterable[Group] = GROUPS,
        tau_source: TauSource = "subskill_sum",
        tau_mode: TauMode = "mean",
        num_samples: int = 1,
        rollout_weight: float = 0.0,
        rollout_noise: float = 0.0,
    ) -> None:
        super().__init__(encoder_network, state_decoder_network, policy_network, lmbda=lmbda, beta=beta,
                         reconstruct=reconstruct, tau_source=tau_source, tau_mode=tau_mode, num_samples=num_samples,
                         rollout_weight=rollout_weight, rollout_noise=rollout_noise)
        self.variational_network = variational_network

    def log_q(self, tau: TensorDictBase, subskill_z: Tensor, v: Tensor) -> Tensor:
        """log Q_alpha(V_n | tau~_n), [N, B]."""
        k = self.tensor_keys
        q = self.variational_network(tau.select(*self.variational_network.in_keys))
        return diag_gaussian_log_prob(v, q.get(k.q_v_loc)[..., 0, :], q.get(k.q_v_scale)[..., 0, :])
