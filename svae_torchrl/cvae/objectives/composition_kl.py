"""Beyond the paper: eq. 1 plus an explicit KL between a complex skill's posterior and the sum of its subskills'."""

from __future__ import annotations

from collections.abc import Mapping

from tensordict import TensorDictBase
from torch import Tensor

from svae_torchrl.cvae.modules.distributions import kl_diag_gaussians
from svae_torchrl.cvae.objectives._composition import CompositionLoss, bound_dim
from svae_torchrl.cvae.objectives.cvae import Group, Posterior


class CompositionKLLoss(CompositionLoss):
    """Our composition objective (not in the paper)::

        L = eq. 1 + lmbda * KL( q(z | complex window) || N(sum_i loc_i, sum_i scale_i^2) ) / L_z

    where loc_i, scale_i parametrise q(z | subskill i window) (rows of the batch pair a complex window with
    one window of each subskill; layout in :mod:`svae_torchrl.keys`). N(sum loc_i, sum scale_i^2) is the law
    of V = z_1 + ... + z_M, so the term asks the complex skill's embedding to be distributed as the sum of
    its subskills' embeddings: the paper's goal z_A = z_a + ... + z_d (section 3), imposed directly, with no
    generated trajectory. Gradients reach both sides (the complex and the subskill posteriors). The KL (nats)
    is divided by the latent size L_z: per dimension, like eq. 1's rescaled terms (:class:`CVAELoss`).

    Args, keyword args: the networks, ``beta`` and ``reconstruct`` as for :class:`CVAELoss`; ``lmbda``: weight
    of the KL (schedulable). Default 1.0.

    Returns: eq. 1's entries (see :class:`CVAELoss`), ``loss_composition`` = lmbda * mean KL / L_z, and detached
    ``composition_kl`` (unweighted) and ``additivity_error`` (mean ||loc_complex - sum_i loc_i||).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from svae_torchrl.cvae.modules import (EncoderConfig, PolicyConfig, WaveNetConfig, make_encoder_network,
        ...     make_policy_network, make_state_decoder_network)
        >>> from svae_torchrl.cvae.objectives import CompositionKLLoss
        >>> state_dim, action_dim, latent_dim = 6, 2, 3
        >>> loss = CompositionKLLoss(
        ...     make_encoder_network(state_dim, latent_dim, EncoderConfig(hidden_size=8, attention_size=8)),
        ...     make_state_decoder_network(state_dim, latent_dim, WaveNetConfig(8, 8, dilations=(1, 2))),
        ...     make_policy_network(state_dim, latent_dim, action_dim, PolicyConfig(hidden_sizes=(16,))),
        ...     lmbda=1.0)
        >>> def windows(*batch):
        ...     return TensorDict({"state": torch.randn(*batch, state_dim), "action": torch.randn(*batch, action_dim),
        ...                        ("next", "state"): torch.randn(*batch, state_dim)}, batch_size=batch)
        >>> data = TensorDict({"complex": windows(4, 10), "subskills": windows(4, 3, 8)}, batch_size=[4])
        >>> out = loss(data)
        >>> bool(out["composition_kl"] >= 0)
        True
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    """

    out_keys = CompositionLoss.out_keys + ["loss_composition", "composition_kl"]

    def loss_composition(self, posteriors: Mapping[Group, Posterior]) -> Tensor:
        """KL(q(z | complex) || N(sum loc_i, sum scale_i^2)) per row, [B] (unweighted)."""
        return kl_diag_gaussians(*posteriors["complex"], *self.subskill_sum(posteriors["subskills"]))

    def _composition_terms(self, windows: Mapping[Group, TensorDictBase],
                           posteriors: Mapping[Group, Posterior]) -> dict[str, Tensor]:
        kl = self.loss_composition(posteriors).mean()
        return {"loss_composition": self.lmbda * kl / bound_dim(posteriors), "composition_kl": kl.detach()}
