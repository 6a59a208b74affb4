"""DeepMimic's pre-trained humanoid3d PPO actors as torch / TorchRL modules.

The actor is pybullet's ``PGAgent._build_net_actor`` (pybullet_envs/deep_mimic/learning/pg_agent.py)
with the ``fc_2layers_1024units`` net::

    a = unnormalize_a(W2 relu(W1 relu(W0 normalize_s(s) + b0) + b1) + b2)

where ``normalize_s(s) = (s - s_norm.mean) / s_norm.std`` and ``unnormalize_a(n) = n * a_norm.std +
a_norm.mean`` (tf_normalizer.py ``normalize_tf`` / ``unnormalize_tf``).  DeepMimic builds every
normaliser with ``clip=np.inf``, so nothing is clipped, and action bounds only enter the training loss
(``calc_bound_loss``), so actions are not clipped either.  The forward pass is the deterministic mean
action the agent takes when not training (``_enable_stoch_policy`` is false).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Mapping
from typing import TypeVar

import numpy as np
import torch
from tensordict import NestedKey
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from mjhumanoid.experts.deepmimic_files import skill_checkpoint
from mjhumanoid.experts.tf_checkpoint import CheckpointReader

__all__ = ["EXPLORATION_NOISE", "MAX_MAGNITUDE", "MAX_WEIGHT", "MIN_STD", "DeepMimicPolicy", "check_plausible"]

# ExpParams "Noise" in pybullet_data/data/agents/ct_agent_humanoid_ppo.txt (the same at start and end
# of training): PPOAgent samples a = mean + noise * N(0, 1) * a_norm.std (ppo_agent.py, _build_nets).
EXPLORATION_NOISE = 0.05

# What a trained actor's entries stay within, with orders of magnitude to spare: the shipped actors (DeepMimic's
# and the fine-tuned ones) have normaliser stds >= 0.02, normaliser and feedforward entries |x| <= 12.6 (backflip's
# a_norm std) and layer weights and biases |w| <= 0.27.
MIN_STD = 1e-6  # normaliser stds: a state divided by 0 makes every action NaN
MAX_MAGNITUDE = 1e4  # normaliser means and stds, residual feedforward (state and action units)
MAX_WEIGHT = 1e3  # hidden and output layers' weights and biases
_LAYER_PREFIXES = ("hidden0.", "hidden1.", "output.")

_ACTOR = "agent/main/actor"
_LAYERS = (f"{_ACTOR}/0/dense", f"{_ACTOR}/1/dense", f"{_ACTOR}/dense")
_NORM = "agent/resource"
_USED = (
    *(f"{layer}/{part}" for layer in _LAYERS for part in ("kernel", "bias")),
    *(f"{_NORM}/{norm}/{stat}" for norm in ("s_norm", "a_norm", "g_norm") for stat in ("mean", "std")),
)


T = TypeVar("T")


def check_plausible(state: Mapping[str, Tensor]) -> None:
    """Refuse an actor state dict no training makes, with a ``ValueError`` naming the entry and the bound: a NaN or
    inf, a normaliser std (``*_std``) below :data:`MIN_STD`, a layer entry beyond :data:`MAX_WEIGHT` or another
    beyond :data:`MAX_MAGNITUDE` (weights scaled by 1e30 act as confidently as real ones, but not sanely)."""
    for name, value in state.items():
        if not value.is_floating_point() or not value.numel():
            continue
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name} holds NaN or inf")
        largest = float(value.abs().max())
        bound, label = (MAX_WEIGHT, "MAX_WEIGHT") if name.startswith(_LAYER_PREFIXES) else (
            MAX_MAGNITUDE, "MAX_MAGNITUDE")
        if largest > bound:
            raise ValueError(f"{name} has an entry of magnitude {largest:.3g}, beyond the plausible {label} = "
                             f"{bound:g}")
        if name.endswith("_std") and (smallest := float(value.min())) < MIN_STD:
            raise ValueError(f"{name} has an entry {smallest:.3g}, below MIN_STD = {MIN_STD:g} (a normaliser std "
                             "must be positive)")


def build_from_checkpoint(prefix: str | os.PathLike[str], names: tuple[str, ...],
                          build: Callable[[Mapping[str, np.ndarray]], T]) -> T:
    """Read those of ``names`` a DeepMimic TensorFlow checkpoint holds and ``build`` a module from them; a
    ``ValueError`` from ``build`` is re-raised naming the checkpoint."""
    reader = CheckpointReader(prefix)
    tensors = {name: reader.read(name) for name in names if name in reader}
    try:
        return build(tensors)
    except ValueError as error:
        raise ValueError(f"{os.fspath(prefix)}: {error}") from None


def require_tensors(tensors: Mapping[str, np.ndarray], names: tuple[str, ...], what: str) -> None:
    """Fail with the list of ``names`` missing from ``tensors`` (a DeepMimic ``what`` checkpoint's variables)."""
    missing = [name for name in names if name not in tensors]
    if missing:
        raise ValueError(f"not a DeepMimic {what} checkpoint: missing tensors {missing}")


def mlp_kernels(tensors: Mapping[str, np.ndarray], layers: tuple[str, ...]) -> list[np.ndarray]:
    """The kernels (in, out) of a chain of dense layers, checked to chain."""
    kernels = [tensors[f"{layer}/kernel"] for layer in layers]
    if any(k.ndim != 2 for k in kernels) or any(a.shape[1] != b.shape[0] for a, b in zip(kernels, kernels[1:])):
        raise ValueError(f"dense kernels have incompatible shapes {[list(k.shape) for k in kernels]}")
    return kernels


def copy_mlp(tensors: Mapping[str, np.ndarray], layers: tuple[str, ...], modules: tuple[nn.Linear, ...]) -> None:
    """Copy TensorFlow dense layers (kernel (in, out), bias) into torch ``nn.Linear`` modules."""
    for module, name, kernel in zip(modules, layers, mlp_kernels(tensors, layers), strict=True):
        module.weight.copy_(torch.as_tensor(np.asarray(kernel.T, dtype=np.float32)))
        module.bias.copy_(checkpoint_vector(tensors, f"{name}/bias", kernel.shape[1]))


def checkpoint_vector(tensors: Mapping[str, np.ndarray], name: str, size: int) -> Tensor:
    value = tensors[name]
    if value.shape != (size,):
        raise ValueError(f"{name} has shape {list(value.shape)}, expected [{size}]")
    return torch.as_tensor(np.asarray(value, dtype=np.float32))


class DeepMimicPolicy(nn.Module):
    """DeepMimic PPO actor: normalise state, 2 ReLU layers, linear, de-normalise action.

    ``forward(state[..., state_size]) -> action[..., action_size]`` gives the mean (deterministic)
    action, i.e. PD targets in DeepMimic's action layout.  ``exploration_std`` is the per-dimension
    std of the Gaussian noise DeepMimic added while training, for building a stochastic policy.
    """

    state_mean: Tensor
    state_std: Tensor
    action_mean: Tensor
    action_std: Tensor

    def __init__(
        self, state_size: int = 197, action_size: int = 36, hidden_sizes: tuple[int, int] = (1024, 512)
    ) -> None:
        super().__init__()
        self.hidden0 = nn.Linear(state_size, hidden_sizes[0])
        self.hidden1 = nn.Linear(hidden_sizes[0], hidden_sizes[1])
        self.output = nn.Linear(hidden_sizes[1], action_size)
        self.register_buffer("state_mean", torch.zeros(state_size))
        self.register_buffer("state_std", torch.ones(state_size))
        self.register_buffer("action_mean", torch.zeros(action_size))
        self.register_buffer("action_std", torch.ones(action_size))

    @property
    def state_size(self) -> int:
        return self.hidden0.in_features

    @property
    def action_size(self) -> int:
        return self.output.out_features

    @property
    def exploration_std(self) -> Tensor:
        """Std of DeepMimic's training-time action noise, in action units."""
        return EXPLORATION_NOISE * self.action_std

    @classmethod
    def from_skill(cls, skill: str) -> DeepMimicPolicy:
        """Load a pre-trained skill shipped with pybullet: one of :data:`SKILLS`."""
        return cls.from_checkpoint(skill_checkpoint(skill))

    @classmethod
    def from_checkpoint(cls, prefix: str | os.PathLike[str]) -> DeepMimicPolicy:
        """Load the actor from a DeepMimic TensorFlow checkpoint (path without ``.index``)."""
        return build_from_checkpoint(prefix, _USED, cls.from_tensors)

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, np.ndarray]) -> DeepMimicPolicy:
        """Build the actor from DeepMimic's TensorFlow variables, keyed by their checkpoint names."""
        require_tensors(tensors, _USED, "actor")
        if tensors[f"{_NORM}/g_norm/mean"].size:
            raise ValueError("goal-conditioned policies (non-empty g_norm) are not supported")
        kernels = mlp_kernels(tensors, _LAYERS)
        state_size, action_size = kernels[0].shape[0], kernels[2].shape[1]
        policy = cls(state_size, action_size, (kernels[0].shape[1], kernels[1].shape[1]))
        with torch.no_grad():
            copy_mlp(tensors, _LAYERS, (policy.hidden0, policy.hidden1, policy.output))
            policy.state_mean.copy_(checkpoint_vector(tensors, f"{_NORM}/s_norm/mean", state_size))
            policy.state_std.copy_(checkpoint_vector(tensors, f"{_NORM}/s_norm/std", state_size))
            policy.action_mean.copy_(checkpoint_vector(tensors, f"{_NORM}/a_norm/mean", action_size))
            policy.action_std.copy_(checkpoint_vector(tensors, f"{_NORM}/a_norm/std", action_size))
        if not bool((policy.state_std > 0).all()):
            raise ValueError("s_norm/std has non-positive entries")
        check_plausible(policy.state_dict())
        return policy

    def weights_sha256(self) -> str:
        """SHA-256 of the state dict (every entry's name, dtype, shape and bytes, in name order): which weights
        acted, whatever file they were read from (a TensorFlow checkpoint or a fine-tuned ``.pt``)."""
        digest = hashlib.sha256()
        for name, value in sorted(self.state_dict().items()):
            digest.update(f"{name}|{value.dtype}|{list(value.shape)}|".encode())
            digest.update(value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
        return digest.hexdigest()

    def forward(self, state: Tensor) -> Tensor:
        """Mean action for ``state`` of shape ``[..., state_size]``."""
        if not isinstance(state, Tensor):
            raise TypeError(f"DeepMimicPolicy expects a torch.Tensor state, got {type(state).__name__}")
        if state.dtype != self.state_mean.dtype:
            raise TypeError(
                f"DeepMimicPolicy expects {self.state_mean.dtype} states (its parameter dtype), got {state.dtype}"
            )
        if state.ndim == 0 or state.shape[-1] != self.state_size:
            raise ValueError(
                f"DeepMimicPolicy expects states of shape [..., {self.state_size}], got {list(state.shape)}"
            )
        hidden = torch.relu(self.hidden0((state - self.state_mean) / self.state_std))
        hidden = torch.relu(self.hidden1(hidden))
        return self.output(hidden) * self.action_std + self.action_mean

    def as_tensordict_module(
        self, in_keys: NestedKey | list[NestedKey] = "state", out_keys: NestedKey | list[NestedKey] = "action"
    ) -> TensorDictModule:
        """Wrap as a TorchRL policy reading the state at ``in_keys`` and writing the action at ``out_keys``.

        Keys follow tensordict's convention: a string or tuple is one (nested) key, a list is a list of keys.
        """
        module = TensorDictModule(self, in_keys=in_keys, out_keys=out_keys)
        if len(module.in_keys) != 1 or len(module.out_keys) != 1:
            raise ValueError(f"expected one input and one output key, got {module.in_keys} -> {module.out_keys}")
        return module
