"""Per-dimension state normalisation: (s - mean) / std, with the statistics held as buffers.

DeepMimic's 197-D state mixes entries of very different spread (phase and positions small, joint velocities much
larger: docs/code-notes.md#normalizer), so the networks read normalised states. One :class:`StateNormalizer` is shared
by the encoder, the state decoder, the policy and Q_alpha (:func:`svae_torchrl.cvae.training.build_loss`); each
network normalises its own inputs and the state decoder returns its distribution in raw units, so every network keeps
raw states in and raw states out. The statistics are fitted once, from the training demonstrations, and saved with the
model's state dict (a fresh normaliser is the identity: mean 0, std 1).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

DEFAULT_MIN_STD = 0.05  # floor of the fitted std (state units): dims nearly constant in the data stay O(1)


class StateNormalizer(nn.Module):
    """x -> (x - loc) / scale over the last dimension, and back.

    Args:
        dim: width of a state.
    """

    loc: Tensor
    scale: Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"dim must be positive, got {dim}")
        self.dim = dim
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    @torch.no_grad()
    def fit_(self, states: Tensor, *, min_std: float = DEFAULT_MIN_STD) -> StateNormalizer:
        """Set loc, scale to the per-dimension mean and std (floored at ``min_std``) of states [..., dim]."""
        if states.shape[-1] != self.dim or states.numel() == 0:
            raise ValueError(f"need states [..., {self.dim}] to fit the normaliser, got {tuple(states.shape)}")
        if min_std <= 0:
            raise ValueError(f"min_std must be positive, got {min_std}")
        flat = states.reshape(-1, self.dim).double()
        self.loc.copy_(flat.mean(0))
        self.scale.copy_(flat.std(0, correction=0).clamp_min(min_std))
        return self

    def forward(self, x: Tensor) -> Tensor:
        """Normalised x, [..., dim]."""
        return (x - self.loc) / self.scale

    def denormalize(self, x: Tensor) -> Tensor:
        """Raw units again: loc + scale * x."""
        return self.loc + self.scale * x
