"""DeepMimic's pre-trained humanoid3d PPO critics as torch modules: the value baseline for fine-tuning.

The critic is pybullet's ``PGAgent._build_net_critic`` with the ``fc_2layers_1024units`` net, its output
de-normalised by ``val_norm`` (tf_normalizer.py)::

    V(s) = val_norm.std * (W2 relu(W1 relu(W0 normalize_s(s) + b0) + b1) + b2) + val_norm.mean

It estimates the discounted return (DeepMimic's discount 0.95) of the imitation reward under pybullet's
dynamics; :mod:`svae_torchrl.rl.ppo` starts PPO from it.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor, nn

from mjhumanoid.experts.deepmimic_files import skill_checkpoint
from mjhumanoid.experts.deepmimic_policy import (
    build_from_checkpoint,
    checkpoint_vector,
    copy_mlp,
    mlp_kernels,
    require_tensors,
)

__all__ = ["DeepMimicCritic"]

_CRITIC = "agent/main/critic"
_LAYERS = (f"{_CRITIC}/0/dense", f"{_CRITIC}/1/dense", f"{_CRITIC}/dense")
_NORM = "agent/resource"
_USED = (
    *(f"{layer}/{part}" for layer in _LAYERS for part in ("kernel", "bias")),
    *(f"{_NORM}/{norm}/{stat}" for norm in ("s_norm", "val_norm") for stat in ("mean", "std")),
)


class DeepMimicCritic(nn.Module):
    """DeepMimic PPO critic: ``forward(state[..., 197]) -> value[..., 1]``, the expected discounted return."""

    state_mean: Tensor
    state_std: Tensor
    value_mean: Tensor
    value_std: Tensor

    def __init__(self, state_size: int = 197, hidden_sizes: tuple[int, int] = (1024, 512)) -> None:
        super().__init__()
        self.hidden0 = nn.Linear(state_size, hidden_sizes[0])
        self.hidden1 = nn.Linear(hidden_sizes[0], hidden_sizes[1])
        self.output = nn.Linear(hidden_sizes[1], 1)
        self.register_buffer("state_mean", torch.zeros(state_size))
        self.register_buffer("state_std", torch.ones(state_size))
        self.register_buffer("value_mean", torch.zeros(1))
        self.register_buffer("value_std", torch.ones(1))

    @classmethod
    def from_skill(cls, skill: str) -> DeepMimicCritic:
        """The critic trained with a pre-trained skill shipped with pybullet."""
        return cls.from_checkpoint(skill_checkpoint(skill))

    @classmethod
    def from_checkpoint(cls, prefix: str | os.PathLike[str]) -> DeepMimicCritic:
        """Load the critic from a DeepMimic TensorFlow checkpoint (path without ``.index``)."""
        return build_from_checkpoint(prefix, _USED, cls.from_tensors)

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, np.ndarray]) -> DeepMimicCritic:
        """Build the critic from DeepMimic's TensorFlow variables, keyed by their checkpoint names."""
        require_tensors(tensors, _USED, "critic")
        kernels = mlp_kernels(tensors, _LAYERS)
        if kernels[2].shape[1] != 1:
            raise ValueError(f"critic output has {kernels[2].shape[1]} units, expected 1")
        state_size = kernels[0].shape[0]
        critic = cls(state_size, (kernels[0].shape[1], kernels[1].shape[1]))
        with torch.no_grad():
            copy_mlp(tensors, _LAYERS, (critic.hidden0, critic.hidden1, critic.output))
            critic.state_mean.copy_(checkpoint_vector(tensors, f"{_NORM}/s_norm/mean", state_size))
            critic.state_std.copy_(checkpoint_vector(tensors, f"{_NORM}/s_norm/std", state_size))
            critic.value_mean.copy_(checkpoint_vector(tensors, f"{_NORM}/val_norm/mean", 1))
            critic.value_std.copy_(checkpoint_vector(tensors, f"{_NORM}/val_norm/std", 1))
        if not bool((critic.state_std > 0).all()):
            raise ValueError("s_norm/std has non-positive entries")
        return critic

    def forward(self, state: Tensor) -> Tensor:
        if state.ndim == 0 or state.shape[-1] != self.hidden0.in_features:
            raise ValueError(f"DeepMimicCritic expects states of shape [..., {self.hidden0.in_features}], "
                             f"got {list(state.shape)}")
        hidden = torch.relu(self.hidden0((state - self.state_mean) / self.state_std))
        hidden = torch.relu(self.hidden1(hidden))
        return self.output(hidden) * self.value_std + self.value_mean
