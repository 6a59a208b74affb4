"""Eq. 1 of the paper: the trajectory CVAE's reconstruction + KL loss."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor
from torchrl.objectives import LossModule

from svae_torchrl import keys
from svae_torchrl.modules.distributions import DiagGaussianMixture, diag_gaussian_log_prob, kl_to_standard_normal

Group = Literal["complex", "subskills"]
GROUPS: tuple[Group, ...] = ("complex", "subskills")
Posterior = tuple[Tensor, Tensor]  # (loc, scale), one per window: [*window_batch[:-1], latent_dim]


class CVAELoss(LossModule):
    """The CVAE objective, eq. 1 of the paper (section 2)::

        L = -E_{z ~ q(z|s_1:T)} [ sum_t log pi(a_t|s_t,z) + log P(s_t+1|s_1:t,z) ] + beta * KL(q(z|s_1:T) || N(0, I))

    per window, averaged over windows. The expectation uses one reparameterised sample of z per window; the
    KL is analytic. ``beta = 1`` is the paper's objective (beta != 1 is the beta-CVAE of its section 5).

    Input: a composition batch (layout in :mod:`svae_torchrl.keys`): the windows of every group named in
    ``reconstruct`` are reconstructed, all windows weighted equally. A plain window batch ``w`` [B, T] is
    ``TensorDict({"complex": w}, batch_size=w.batch_size[:1])`` with ``reconstruct=("complex",)``. Windows
    must be complete (no padding masks are read).

    Args:
        encoder_network: q(z | s_1:T), see :func:`svae_torchrl.modules.make_encoder_network`.
        state_decoder_network: P(s_t+1 | s_1:t, z), see :func:`svae_torchrl.modules.make_state_decoder_network`.
        policy_network: pi(a_t | s_t, z), see :func:`svae_torchrl.modules.make_policy_network`.

    Keyword Args:
        beta: weight of the KL term (schedulable: ``loss.beta = 0.1``). Default 1.0.
        reconstruct: which groups of the batch eq. 1 is applied to. Default ``("complex", "subskills")``.

    Returns (from ``forward``): ``loss_action``, ``loss_state``, ``loss_kl`` (beta * KL), whose sum is eq. 1,
    and detached diagnostics ``kl`` (unweighted, per window), ``action_mse`` and ``state_mse`` (one-step,
    teacher-forced, of the predicted means).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from svae_torchrl.modules import (EncoderConfig, PolicyConfig, WaveNetConfig, make_encoder_network,
        ...     make_policy_network, make_state_decoder_network)
        >>> from svae_torchrl.objectives import CVAELoss
        >>> state_dim, action_dim, latent_dim = 6, 2, 3
        >>> loss = CVAELoss(
        ...     make_encoder_network(state_dim, latent_dim, EncoderConfig(hidden_size=8, attention_size=8)),
        ...     make_state_decoder_network(state_dim, latent_dim, WaveNetConfig(8, 8, dilations=(1, 2))),
        ...     make_policy_network(state_dim, latent_dim, action_dim, PolicyConfig(hidden_sizes=(16,))),
        ...     beta=0.5)
        >>> def windows(*batch):
        ...     return TensorDict({"state": torch.randn(*batch, state_dim), "action": torch.randn(*batch, action_dim),
        ...                        ("next", "state"): torch.randn(*batch, state_dim)}, batch_size=batch)
        >>> data = TensorDict({"complex": windows(4, 10), "subskills": windows(4, 3, 10)}, batch_size=[4])
        >>> out = loss(data)
        >>> sorted(out.keys())
        ['action_mse', 'kl', 'loss_action', 'loss_kl', 'loss_state', 'state_mse']
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (defaults from :mod:`svae_torchrl.keys`).

        Attributes:
            complex: the complex-skill window batch [B, T_c] in the input.
            subskills: the subskill window batches [B, M, T_s] in the input.
            state, action, next_state: per-step entries of a window batch.
            z: where the loss writes the latent the decoders read.
            z_loc, z_scale: the encoder's outputs.
            action_loc, action_scale: the policy's outputs.
            next_state_loc, next_state_scale, next_state_logits: the state decoder's outputs.
        """

        complex: NestedKey = keys.COMPLEX
        subskills: NestedKey = keys.SUBSKILLS
        state: NestedKey = keys.STATE
        action: NestedKey = keys.ACTION
        next_state: NestedKey = keys.NEXT_STATE
        z: NestedKey = keys.Z
        z_loc: NestedKey = keys.Z_LOC
        z_scale: NestedKey = keys.Z_SCALE
        action_loc: NestedKey = keys.ACTION_LOC
        action_scale: NestedKey = keys.ACTION_SCALE
        next_state_loc: NestedKey = keys.NEXT_STATE_LOC
        next_state_scale: NestedKey = keys.NEXT_STATE_SCALE
        next_state_logits: NestedKey = keys.NEXT_STATE_LOGITS

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_action", "loss_state", "loss_kl", "kl", "action_mse", "state_mse"]
    _schedulable_buffers = frozenset({"beta"})

    def __init__(
        self,
        encoder_network: TensorDictModule,
        state_decoder_network: TensorDictModule,
        policy_network: TensorDictModule,
        *,
        beta: float = 1.0,
        reconstruct: Iterable[Group] = GROUPS,
    ) -> None:
        super().__init__()
        self.encoder_network = encoder_network
        self.state_decoder_network = state_decoder_network
        self.policy_network = policy_network
        self.register_coeff_buffer("beta", beta)
        self.reconstruct: tuple[Group, ...] = tuple(reconstruct)
        if not self.reconstruct or any(g not in GROUPS for g in self.reconstruct):
            raise ValueError(f"reconstruct must name one or more of {GROUPS}, got {self.reconstruct}")

    @property
    def functional(self) -> bool:
        """The networks are used as they are (not functionalised): there are no target networks."""
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator to forward keys to."""

    @property
    def _required_groups(self) -> tuple[Group, ...]:
        return self.reconstruct

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        out = []
        for group in self._required_groups:
            names = (k.state, k.action, k.next_state) if group in self.reconstruct else (k.state,)
            out += [unravel_key((self._group_key(group), name)) for name in names]
        return out

    def _group_key(self, group: Group) -> NestedKey:
        return self.tensor_keys.complex if group == "complex" else self.tensor_keys.subskills

    def _windows(self, tensordict: TensorDictBase) -> dict[Group, TensorDictBase]:
        """The window batches of the required groups, checked: layout, presence and finiteness of entries."""
        k = self.tensor_keys
        out = {}
        for group in self._required_groups:
            windows = tensordict.get(self._group_key(group), default=None)
            if not isinstance(windows, TensorDictBase):
                raise ValueError(f"{type(self).__name__} needs a {self._group_key(group)!r} window batch in its "
                                 "input (layout: svae_torchrl.keys)")
            time_dims = 1 if group == "complex" else 2  # [B, T] or [B, M, T] under the outer [B]
            if windows.batch_dims != tensordict.batch_dims + time_dims:
                raise ValueError(f"{group} windows must have batch size {'[B, T]' if time_dims == 1 else '[B, M, T]'}"
                                 f" under the input's [B]; got {list(windows.batch_size)} under "
                                 f"{list(tensordict.batch_size)}")
            names = (k.state, k.action, k.next_state) if group in self.reconstruct else (k.state,)
            for name in names:
                value = windows.get(name, default=None)
                if value is None:
                    raise ValueError(f"{group} windows have no {name!r} entry")
                if not torch.isfinite(value).all():
                    raise ValueError(f"{group} windows: {name!r} contains NaN or inf values")
            out[group] = windows
        return out

    def posterior(self, windows: TensorDictBase) -> Posterior:
        """q(z | s_1:T) of each window: (loc, scale), [*windows.batch_size[:-1], latent_dim]."""
        k = self.tensor_keys
        encoded = self.encoder_network(windows.select(*self.encoder_network.in_keys))
        return encoded.get(k.z_loc)[..., 0, :], encoded.get(k.z_scale)[..., 0, :]

    def decode(self, windows: TensorDictBase, z: Tensor) -> TensorDictBase:
        """A shallow copy of the windows with z (one per window, repeated over T) and both decoders' outputs."""
        decoded = windows.copy()
        decoded.set(self.tensor_keys.z, z.unsqueeze(-2).expand(*windows.batch_size, z.shape[-1]))
        return self.state_decoder_network(self.policy_network(decoded))

    def loss_action(self, decoded: TensorDictBase) -> Tensor:
        """-sum_t log pi(a_t | s_t, z) per window."""
        k = self.tensor_keys
        action = decoded.get(k.action)
        loc = decoded.get(k.action_loc)
        _check_same_shape(action, loc, "action")
        return -diag_gaussian_log_prob(action, loc, decoded.get(k.action_scale)).sum(-1)

    def loss_state(self, decoded: TensorDictBase) -> Tensor:
        """-sum_t log P(s_t+1 | s_1:t, z) per window."""
        next_state = decoded.get(self.tensor_keys.next_state)
        mixture = self._next_state_mixture(decoded)
        _check_same_shape(next_state, mixture.mean, "next state")
        return -mixture.log_prob(next_state).sum(-1)

    def loss_kl(self, posterior: Posterior) -> Tensor:
        """KL(q(z | s_1:T) || N(0, I)) per window (unweighted)."""
        return kl_to_standard_normal(*posterior)

    def _next_state_mixture(self, decoded: TensorDictBase) -> DiagGaussianMixture:
        k = self.tensor_keys
        return DiagGaussianMixture(decoded.get(k.next_state_loc), decoded.get(k.next_state_scale),
                                   decoded.get(k.next_state_logits))

    def _reconstruction_terms(self, windows: Mapping[Group, TensorDictBase],
                              posteriors: Mapping[Group, Posterior]) -> dict[str, Tensor]:
        """Eq. 1 over the windows of the reconstructed groups, each window weighted equally."""
        k = self.tensor_keys
        action_nll, state_nll, kl, action_se, state_se = [], [], [], [], []
        for group in self.reconstruct:
            loc, scale = posteriors[group]
            decoded = self.decode(windows[group], loc + scale * torch.randn_like(loc))
            action_nll.append(self.loss_action(decoded).flatten())
            state_nll.append(self.loss_state(decoded).flatten())
            kl.append(self.loss_kl(posteriors[group]).flatten())
            with torch.no_grad():
                action_se.append((decoded.get(k.action_loc) - decoded.get(k.action)).pow(2).flatten())
                state_se.append((self._next_state_mixture(decoded).mean - decoded.get(k.next_state)).pow(2).flatten())
        kl_mean = torch.cat(kl).mean()
        return {
            "loss_action": torch.cat(action_nll).mean(),
            "loss_state": torch.cat(state_nll).mean(),
            "loss_kl": self.beta * kl_mean,
            "kl": kl_mean.detach(),
            "action_mse": torch.cat(action_se).mean(),
            "state_mse": torch.cat(state_se).mean(),
        }

    def _shaping_terms(self, windows: Mapping[Group, TensorDictBase],
                       posteriors: Mapping[Group, Posterior]) -> dict[str, Tensor]:
        """Terms that shape the latent space; eq. 1 has none (subclasses add theirs)."""
        return {}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        windows = self._windows(tensordict)
        posteriors = {group: self.posterior(w) for group, w in windows.items()}
        out = self._reconstruction_terms(windows, posteriors)
        out.update(self._shaping_terms(windows, posteriors))
        return TensorDict(out, batch_size=[])


def _check_same_shape(target: Tensor, prediction: Tensor, name: str) -> None:
    if target.shape != prediction.shape:
        raise ValueError(f"{name} targets {tuple(target.shape)} do not match the decoder's predictions "
                         f"{tuple(prediction.shape)}: check the data's dimensions against the networks'")
