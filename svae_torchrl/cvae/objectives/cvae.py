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
from svae_torchrl.cvae.modules._checks import all_finite
from svae_torchrl.cvae.modules.distributions import DiagGaussianMixture, diag_gaussian_log_prob, kl_to_standard_normal
from svae_torchrl.cvae.modules.noise import standard_normal

Group = Literal["complex", "subskills"]
GROUPS: tuple[Group, ...] = ("complex", "subskills")
Posterior = tuple[Tensor, Tensor]  # (loc, scale), one per window: [*window_batch[:-1], latent_dim]


class CVAELoss(LossModule):
    """The CVAE objective, eq. 1 of the paper (section 2)::

        L = -E_{z ~ q(z|s_1:T)} [ sum_t log pi(a_t|s_t,z) + log P(s_t+1|s_1:t,z) ] + beta * KL(q(z|s_1:T) || N(0, I))

    per window, averaged over windows. The expectation uses one reparameterised sample of z per window; the
    KL is analytic. ``beta = 1`` is the paper's objective (beta != 1 is the beta-CVAE of its section 5).

    Scale (so that weights mean something): summed over T x 197 entries eq. 1 is large enough a window to drown any
    term added to it (measured: docs/code-notes.md#objectivescvae). Here each reconstruction term is a per-step,
    per-dimension mean (the state term in the decoder's units, deltas over their own std:
    :meth:`ConditionalWaveNet.step_nll`), and the KL is divided by T x D, the number of state entries its window's
    state term averages over, so ``beta = 1`` keeps eq. 1's balance between the KL and the state term (the action
    term, a per-dimension mean too, weighs as much as the state term instead of A/D as much).

    Free running (``rollout_weight`` > 0, beyond the paper): the decoder is evaluated free-running but eq. 1 trains it
    teacher-forced, and the two differ: free-running errors grow well past the one-step error (measured in the first
    reproduction: docs/code-notes.md#objectivescvae). ``loss_rollout`` = rollout_weight x the mean squared error, over
    the window's steps and the state entries in units of the state std (phase wrapped), between the decoder's own
    rollout from the window's first state under the same z (:meth:`ConditionalWaveNet.rollout`, valid states, fed back
    with ``rollout_noise`` state stds of Gaussian noise) and the window's states s_2:T+1. It is the free-running
    Gaussian NLL of the demonstration at unit variance in those units, less its constant, times 2; the gradient
    reaches the decoder and, through z, the encoder.

    Input: a composition batch (layout in :mod:`svae_torchrl.keys`): the windows of every group named in
    ``reconstruct`` are reconstructed, all windows weighted equally. A plain window batch ``w`` [B, T] is
    ``TensorDict({"complex": w}, batch_size=w.batch_size[:1])`` with ``reconstruct=("complex",)``. Windows
    must be complete (no padding masks are read).

    Args:
        encoder_network: q(z | s_1:T), see :func:`svae_torchrl.cvae.modules.make_encoder_network`.
        state_decoder_network: P(s_t+1 | s_1:t, z), see :func:`svae_torchrl.cvae.modules.make_state_decoder_network`.
        policy_network: pi(a_t | s_t, z), see :func:`svae_torchrl.cvae.modules.make_policy_network`.

    Keyword Args:
        beta: weight of the KL term (schedulable: ``loss.beta = 0.1``). Default 1.0.
        reconstruct: which groups of the batch eq. 1 is applied to. Default ``("complex", "subskills")``.
        rollout_weight: weight of the free-running term (0: eq. 1 alone, the paper's). Default 0.
        rollout_noise: std of the noise fed back in that rollout, in state stds. Default 0.

    Returns (from ``forward``): ``loss_action``, ``loss_state``, ``loss_kl`` (beta * KL / (T x D)), whose sum is
    eq. 1 rescaled, and detached diagnostics ``kl`` (unweighted, nats per window), ``action_mse`` and
    ``state_mse`` (one-step, teacher-forced, of the predicted means, raw units) and ``z_scale`` (the mean
    posterior scale over every window encoded: a shrinking latent shows there); with ``rollout_weight`` > 0
    also ``loss_rollout`` and detached ``rollout_mse`` (unweighted).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from svae_torchrl.cvae.modules import (EncoderConfig, PolicyConfig, WaveNetConfig, make_encoder_network,
        ...     make_policy_network, make_state_decoder_network)
        >>> from svae_torchrl.cvae.objectives import CVAELoss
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
        ['action_mse', 'kl', 'loss_action', 'loss_kl', 'loss_state', 'state_mse', 'z_scale']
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
    out_keys = ["loss_action", "loss_state", "loss_kl", "kl", "action_mse", "state_mse", "z_scale"]
    _schedulable_buffers = frozenset({"beta"})

    def __init__(
        self,
        encoder_network: TensorDictModule,
        state_decoder_network: TensorDictModule,
        policy_network: TensorDictModule,
        *,
        beta: float = 1.0,
        reconstruct: Iterable[Group] = GROUPS,
        rollout_weight: float = 0.0,
        rollout_noise: float = 0.0,
    ) -> None:
        super().__init__()
        self.encoder_network = encoder_network
        self.state_decoder_network = state_decoder_network
        self.policy_network = policy_network
        self.register_coeff_buffer("beta", beta)
        self.reconstruct: tuple[Group, ...] = tuple(reconstruct)
        if not self.reconstruct or any(g not in GROUPS for g in self.reconstruct):
            raise ValueError(f"reconstruct must name one or more of {GROUPS}, got {self.reconstruct}")
        if rollout_weight < 0 or rollout_noise < 0:
            raise ValueError(f"rollout_weight and rollout_noise must be >= 0, got {rollout_weight}, {rollout_noise}")
        decoder = getattr(state_decoder_network, "module", None)
        if not all(callable(getattr(decoder, name, None)) for name in ("step_nll", "rollout", "state_error")):
            raise ValueError("state_decoder_network.module must provide step_nll, rollout and state_error, "
                             "e.g. make_state_decoder_network(...)")
        self.rollout_weight, self.rollout_noise = float(rollout_weight), float(rollout_noise)
        if self.rollout_weight > 0:
            self.out_keys = [*self.out_keys, "loss_rollout", "rollout_mse"]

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
                if not all_finite(value):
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
        """-log pi(a_t | s_t, z) per step and action entry, averaged over both: one per window."""
        k = self.tensor_keys
        action = decoded.get(k.action)
        loc = decoded.get(k.action_loc)
        _check_same_shape(action, loc, "action")
        return -diag_gaussian_log_prob(action, loc, decoded.get(k.action_scale)).mean(-1) / action.shape[-1]

    def loss_state(self, decoded: TensorDictBase) -> Tensor:
        """-log P(s_t+1 | s_1:t, z) per step and state entry (:meth:`ConditionalWaveNet.step_nll`), averaged
        over both: one per window."""
        k = self.tensor_keys
        next_state, state = decoded.get(k.next_state), decoded.get(k.state)
        params = (decoded.get(k.next_state_loc), decoded.get(k.next_state_scale), decoded.get(k.next_state_logits))
        _check_same_shape(next_state, params[0][..., 0, :], "next state")
        return self.state_decoder_network.module.step_nll(params, state, next_state).mean(-1)

    def loss_kl(self, posterior: Posterior) -> Tensor:
        """KL(q(z | s_1:T) || N(0, I)) per window (unweighted, nats)."""
        return kl_to_standard_normal(*posterior)

    def rollout_error(self, groups: Iterable[tuple[TensorDictBase, Tensor]]) -> Tensor:
        """Mean squared error per window of the decoder's free-running rollout (noise ``rollout_noise``) from
        each window's first state under its z against its s_2:T+1, in state stds (phase wrapped), for (windows
        [..., T], z [..., L]) pairs; concatenated, [N]. Windows of one length share one rollout call (a rollout
        costs per step, hardly per row)."""
        k = self.tensor_keys
        decoder = self.state_decoder_network.module
        by_length: dict[int, list[tuple[Tensor, Tensor, Tensor]]] = {}
        for windows, z in groups:
            states, next_states = windows.get(k.state), windows.get(k.next_state)
            steps, dim = states.shape[-2:]
            by_length.setdefault(steps, []).append((states.reshape(-1, steps, dim),
                                                    next_states.reshape(-1, steps, dim), z.reshape(-1, z.shape[-1])))
        errors = []
        for steps, parts in by_length.items():
            states, next_states, z = (torch.cat(p) for p in zip(*parts, strict=True))
            generated = decoder.rollout(states[:, 0], z, steps, noise_std=self.rollout_noise)[:, 1:]
            errors.append(decoder.state_error(generated, next_states).pow(2).mean(dim=(-2, -1)))
        return torch.cat(errors)

    def _next_state_mixture(self, decoded: TensorDictBase) -> DiagGaussianMixture:
        k = self.tensor_keys
        return DiagGaussianMixture(decoded.get(k.next_state_loc), decoded.get(k.next_state_scale),
                                   decoded.get(k.next_state_logits))

    def _reconstruction_terms(self, windows: Mapping[Group, TensorDictBase],
                              posteriors: Mapping[Group, Posterior]) -> dict[str, Tensor]:
        """Eq. 1 (rescaled, see the class) over the windows of the reconstructed groups, each window weighted
        equally; and the free-running term when ``rollout_weight`` > 0."""
        k = self.tensor_keys
        action_nll, state_nll, kl, scaled_kl, action_se, state_se, latents = [], [], [], [], [], [], []
        for group in self.reconstruct:
            loc, scale = posteriors[group]
            z = loc + scale * standard_normal(loc.shape, loc)
            decoded = self.decode(windows[group], z)
            action_nll.append(self.loss_action(decoded).flatten())
            state_nll.append(self.loss_state(decoded).flatten())
            window_kl = self.loss_kl(posteriors[group]).flatten()
            kl.append(window_kl)
            scaled_kl.append(window_kl / (windows[group].batch_size[-1] * decoded.get(k.state).shape[-1]))
            latents.append((windows[group], z))
            with torch.no_grad():
                action_se.append((decoded.get(k.action_loc) - decoded.get(k.action)).pow(2).flatten())
                state_se.append((self._next_state_mixture(decoded).mean - decoded.get(k.next_state)).pow(2).flatten())
        out = {
            "loss_action": torch.cat(action_nll).mean(),
            "loss_state": torch.cat(state_nll).mean(),
            "loss_kl": self.beta * torch.cat(scaled_kl).mean(),
            "kl": torch.cat(kl).mean().detach(),
            "action_mse": torch.cat(action_se).mean(),
            "state_mse": torch.cat(state_se).mean(),
        }
        if self.rollout_weight > 0:
            rollout_mse = self.rollout_error(latents).mean()
            out.update(loss_rollout=self.rollout_weight * rollout_mse, rollout_mse=rollout_mse.detach())
        return out

    def _shaping_terms(self, windows: Mapping[Group, TensorDictBase],
                       posteriors: Mapping[Group, Posterior]) -> dict[str, Tensor]:
        """Terms that shape the latent space; eq. 1 has none (subclasses add theirs)."""
        return {}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        windows = self._windows(tensordict)
        posteriors = {group: self.posterior(w) for group, w in windows.items()}
        out = self._reconstruction_terms(windows, posteriors)
        out.update(self._shaping_terms(windows, posteriors))
        out["z_scale"] = torch.cat([scale.flatten() for _, scale in posteriors.values()]).mean().detach()
        return TensorDict(out, batch_size=[])


def _check_same_shape(target: Tensor, prediction: Tensor, name: str) -> None:
    if target.shape != prediction.shape:
        raise ValueError(f"{name} targets {tuple(target.shape)} do not match the decoder's predictions "
                         f"{tuple(prediction.shape)}: check the data's dimensions against the networks'")
