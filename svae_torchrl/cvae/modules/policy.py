"""The action decoder pi(a_t | s_t, z): an MLP with a diagonal-Gaussian output (paper, Figure 1)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from svae_torchrl.cvae.modules._checks import check_input
from svae_torchrl.cvae.normalizer import StateNormalizer


@dataclass(frozen=True)
class PolicyConfig:
    """Sizes of a :class:`GaussianPolicy`; the defaults train at a useful rate on a 2-core CPU."""

    hidden_sizes: tuple[int, ...] = (256, 256)  # ELU hidden layers
    min_log_std: float = -5.0  # clamp of the log-std head
    max_log_std: float = 1.0


class GaussianPolicy(nn.Module):
    """pi(a | s, z) = N(loc(s, z), diag(scale(s, z)^2)), both from one MLP over [s, z].

    Args:
        state_dim: dimension of a state.
        latent_dim: dimension of z.
        action_dim: dimension of an action.
        config: layer sizes.
        normalizer: applied to the state before the MLP (None: the identity); shared with the other networks.
    """

    def __init__(self, state_dim: int, latent_dim: int, action_dim: int, config: PolicyConfig = PolicyConfig(),
                 normalizer: StateNormalizer | None = None):
        super().__init__()
        if min(state_dim, latent_dim, action_dim) < 1:
            raise ValueError(f"dimensions must be positive, got {state_dim}, {latent_dim}, {action_dim}")
        if normalizer is not None and normalizer.dim != state_dim:
            raise ValueError(f"the normaliser is for {normalizer.dim}-D states, not {state_dim}-D")
        self.normalizer = normalizer
        self.state_dim, self.latent_dim, self.action_dim, self.config = state_dim, latent_dim, action_dim, config
        layers: list[nn.Module] = []
        width = state_dim + latent_dim
        for hidden in config.hidden_sizes:
            layers += [nn.Linear(width, hidden), nn.ELU()]
            width = hidden
        layers.append(nn.Linear(width, 2 * action_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, state: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        """Raw state [..., state_dim], z [..., latent_dim], same leading dims -> (loc, scale), [..., action_dim]."""
        check_input(state, "state", last_dim=self.state_dim)
        check_input(z, "z", last_dim=self.latent_dim)
        if z.shape[:-1] != state.shape[:-1]:
            raise ValueError(f"z {tuple(z.shape)} and state {tuple(state.shape)} must share their leading dims")
        if self.normalizer is not None:
            state = self.normalizer(state)
        loc, log_std = self.net(torch.cat([state, z], dim=-1)).chunk(2, dim=-1)
        return loc, log_std.clamp(self.config.min_log_std, self.config.max_log_std).exp()
