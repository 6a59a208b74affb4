"""The state decoder P(s_t+1 | s_1:t, z): a conditional WaveNet with cached incremental generation.

Causal dilated convolutions with gated tanh * sigmoid units, residual and skip connections (van den Oord et
al., 2016), and the latent z as global conditioning. The output is a mixture of K diagonal Gaussians over
s_t+1 (K = 1: one Gaussian).

Every convolution is written channel-last: a kernel-k, dilation-d causal convolution is a linear map of the k
taps x[t - (k-1) d], ..., x[t - d], x[t]. The full (teacher-forced) pass gathers those taps for all t at once;
the one-step update takes them from a per-layer queue of the last (k-1) d inputs (fast-wavenet style,
Paine et al., 2016). Both paths use the same weights and code, so they agree to rounding, and generation
costs O(1) per step instead of re-running the stack over the whole prefix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from svae_torchrl.modules._checks import check_input
from svae_torchrl.modules.distributions import DiagGaussianMixture

RolloutMode = Literal["mean", "sample"]
MixtureParams = tuple[Tensor, Tensor, Tensor]  # loc [..., K, D], scale [..., K, D], logits [..., K]


@dataclass(frozen=True)
class WaveNetConfig:
    """Sizes of a :class:`ConditionalWaveNet`; the defaults train at a useful rate on a 2-core CPU."""

    residual_channels: int = 64  # width of the residual stream
    skip_channels: int = 64  # width of the skip stream and of the output head
    kernel_size: int = 2  # taps per dilated convolution (>= 2)
    dilations: tuple[int, ...] = (1, 2, 4, 8, 16)  # one stack; receptive field 1 + (k-1) * sum(dilations)
    num_stacks: int = 1  # how many times the dilation stack repeats
    num_mixtures: int = 1  # K Gaussian components per next state (1: a single Gaussian)
    predict_delta: bool = True  # component means are s_t + delta (an easier target than s_t+1 itself)
    min_log_std: float = -7.0  # clamp of the log-std head
    max_log_std: float = 2.0


@dataclass(frozen=True)
class WaveNetCache:
    """Per-layer state for incremental generation.

    condition: per layer, the latent's projection [N, 2C] (z is fixed during a rollout, so computed once).
    queues: per layer, its last (k-1) * dilation inputs [N, (k-1) * dilation, C], oldest first.
    """

    condition: tuple[Tensor, ...]
    queues: tuple[Tensor, ...]


class _GatedResidualLayer(nn.Module):
    """One WaveNet layer: dilated causal conv + conditioning -> tanh * sigmoid gate -> residual and skip."""

    def __init__(self, channels: int, skip_channels: int, latent_dim: int, kernel_size: int, dilation: int):
        super().__init__()
        self.channels, self.skip_channels = channels, skip_channels
        self.kernel_size, self.dilation = kernel_size, dilation
        self.history = (kernel_size - 1) * dilation  # past inputs this layer needs
        self.dilated = nn.Linear(kernel_size * channels, 2 * channels)  # taps ordered oldest first
        self.condition = nn.Linear(latent_dim, 2 * channels, bias=False)
        self.residual_and_skip = nn.Linear(channels, channels + skip_channels)  # the two 1x1 convs, fused

    def _gate(self, taps: Tensor, condition: Tensor) -> tuple[Tensor, Tensor]:
        filt, gate = (self.dilated(taps) + condition).chunk(2, dim=-1)
        activation = torch.tanh(filt) * torch.sigmoid(gate)
        residual, skip = self.residual_and_skip(activation).split([self.channels, self.skip_channels], dim=-1)
        return residual, skip

    def forward(self, x: Tensor, condition: Tensor) -> tuple[Tensor, Tensor]:
        """x [N, T, C], condition [N, 1 or T, 2C] -> (layer output [N, T, C], skip [N, T, S])."""
        steps = x.shape[-2]
        padded = F.pad(x, (0, 0, self.history, 0))  # zeros before t = 1: causal
        taps = torch.cat([padded[:, j * self.dilation: j * self.dilation + steps] for j in range(self.kernel_size)],
                         dim=-1)
        residual, skip = self._gate(taps, condition)
        return x + residual, skip

    def step(self, x: Tensor, condition: Tensor, queue: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """x [N, C] at time t, condition [N, 2C], queue [N, history, C] -> (output, skip, next queue)."""
        window = torch.cat([queue, x.unsqueeze(-2)], dim=-2)  # inputs t - history, ..., t
        taps = window[:, :: self.dilation].flatten(1)  # [N, k * C], same order as forward
        residual, skip = self._gate(taps, condition)
        return x + residual, skip, window[:, 1:]


class ConditionalWaveNet(nn.Module):
    """P(s_t+1 | s_1:t, z) as a mixture of K diagonal Gaussians.

    Args:
        state_dim: dimension of a state.
        latent_dim: dimension of the conditioning latent z.
        config: layer sizes and output options.
    """

    def __init__(self, state_dim: int, latent_dim: int, config: WaveNetConfig = WaveNetConfig()) -> None:
        super().__init__()
        if state_dim < 1 or latent_dim < 1:
            raise ValueError(f"state_dim and latent_dim must be positive, got {state_dim}, {latent_dim}")
        if config.kernel_size < 2 or not config.dilations or min(config.dilations) < 1 or config.num_stacks < 1:
            raise ValueError(f"need kernel_size >= 2, positive dilations and num_stacks >= 1, got {config}")
        if config.num_mixtures < 1:
            raise ValueError(f"num_mixtures must be >= 1, got {config.num_mixtures}")
        self.state_dim, self.latent_dim, self.config = state_dim, latent_dim, config
        channels, skip = config.residual_channels, config.skip_channels
        self.input = nn.Linear(state_dim, channels)
        self.layers = nn.ModuleList(
            _GatedResidualLayer(channels, skip, latent_dim, config.kernel_size, dilation)
            for _ in range(config.num_stacks)
            for dilation in config.dilations
        )
        outputs = config.num_mixtures * (2 * state_dim + 1)  # per component: a logit, D means, D log-stds
        self.head = nn.Sequential(nn.ReLU(), nn.Linear(skip, skip), nn.ReLU(), nn.Linear(skip, outputs))

    @property
    def receptive_field(self) -> int:
        """How many states (the current one included) a prediction can see."""
        return 1 + sum(layer.history for layer in self.layers)

    def _mixture_params(self, skip_sum: Tensor, state: Tensor) -> MixtureParams:
        """Head output for skip sums [..., S] at states [..., D] -> (loc, scale, logits)."""
        k, d = self.config.num_mixtures, self.state_dim
        out = self.head(skip_sum)
        logits = out[..., :k]
        loc, log_std = out[..., k:].unflatten(-1, (2, k, d)).unbind(-3)
        if self.config.predict_delta:
            loc = loc + state.unsqueeze(-2)
        scale = log_std.clamp(self.config.min_log_std, self.config.max_log_std).exp()
        return loc, scale, logits

    def forward(self, state: Tensor, z: Tensor) -> MixtureParams:
        """Teacher-forced pass: output t parametrises P(s_t+1 | s_1:t, z).

        Args:
            state: s_1:T, [..., T, state_dim].
            z: [..., latent_dim] (one per sequence), or [..., T, latent_dim] (per step; a z repeated over T
                gives the same result as the per-sequence form).

        Returns:
            loc [..., T, K, D], scale [..., T, K, D], logits [..., T, K].
        """
        check_input(state, "state", last_dim=self.state_dim, min_ndim=2)
        check_input(z, "z", last_dim=self.latent_dim)
        batch, steps = state.shape[:-2], state.shape[-2]
        if z.ndim == state.ndim - 1:
            z = z.unsqueeze(-2)
        if z.ndim != state.ndim or z.shape[:-2] != batch or z.shape[-2] not in (1, steps):
            raise ValueError(f"z {tuple(z.shape)} does not match state {tuple(state.shape)}: "
                             "expected [..., latent_dim] or [..., T, latent_dim] with the same leading dims")
        return self._teacher_forced(state, z)

    def _teacher_forced(self, state: Tensor, z: Tensor) -> MixtureParams:
        """:meth:`forward` on checked inputs, z [..., 1 or T, L]."""
        batch, steps = state.shape[:-2], state.shape[-2]
        x = self.input(state.reshape(-1, steps, self.state_dim))
        z = z.reshape(x.shape[0], -1, self.latent_dim)
        skip_sum = 0.0
        for layer in self.layers:
            x, skip = layer(x, layer.condition(z))
            skip_sum = skip_sum + skip
        loc, scale, logits = self._mixture_params(skip_sum, state.reshape(-1, steps, self.state_dim))
        return (loc.reshape(*batch, *loc.shape[1:]), scale.reshape(*batch, *scale.shape[1:]),
                logits.reshape(*batch, *logits.shape[1:]))

    def init_cache(self, z: Tensor) -> WaveNetCache:
        """An empty cache (all-zero history, as the causal padding of :meth:`forward`) for latents z [N, L]."""
        check_input(z, "z", last_dim=self.latent_dim, min_ndim=2)
        if z.ndim != 2:
            raise ValueError(f"init_cache takes z of shape [N, {self.latent_dim}], got {tuple(z.shape)}")
        channels = self.config.residual_channels
        return WaveNetCache(
            condition=tuple(layer.condition(z) for layer in self.layers),
            queues=tuple(z.new_zeros(z.shape[0], layer.history, channels) for layer in self.layers),
        )

    def step(self, state: Tensor, cache: WaveNetCache) -> tuple[MixtureParams, WaveNetCache]:
        """Feed s_t [N, D]; returns the parameters of P(s_t+1 | s_1:t, z) ([N, K, D], [N, K, D], [N, K]) and
        the cache for time t + 1. The cache is not modified in place, so the step is differentiable."""
        x = self.input(state)
        skip_sum, queues = 0.0, []
        for layer, condition, queue in zip(self.layers, cache.condition, cache.queues, strict=True):
            x, skip, queue = layer.step(x, condition, queue)
            skip_sum = skip_sum + skip
            queues.append(queue)
        return self._mixture_params(skip_sum, state), WaveNetCache(cache.condition, tuple(queues))

    @staticmethod
    def _draw(params: MixtureParams, mode: RolloutMode) -> Tensor:
        mixture = DiagGaussianMixture(*params)
        return mixture.mean if mode == "mean" else mixture.sample()

    def _check_rollout(self, first_state: Tensor, z: Tensor, steps: int, mode: str) -> None:
        check_input(first_state, "first_state", last_dim=self.state_dim, min_ndim=2)
        check_input(z, "z", last_dim=self.latent_dim, min_ndim=2)
        if first_state.ndim != 2 or z.shape[:-1] != first_state.shape[:-1]:
            raise ValueError(f"rollout takes first_state [N, {self.state_dim}] and z [N, {self.latent_dim}], "
                             f"got {tuple(first_state.shape)} and {tuple(z.shape)}")
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        if mode not in ("mean", "sample"):
            raise ValueError(f"mode must be 'mean' or 'sample', got {mode!r}")

    def rollout(self, first_state: Tensor, z: Tensor, steps: int, *, mode: RolloutMode = "mean") -> Tensor:
        """Generate s_2:steps+1 from s_1 = first_state [N, D] under z [N, L], with the per-layer cache.

        mode "mean" feeds back each predicted mean; "sample" a reparameterised sample (see
        :meth:`DiagGaussianMixture.sample`). Differentiable in the parameters, first_state and z.
        Returns the trajectory including the first state, [N, steps + 1, D].
        """
        self._check_rollout(first_state, z, steps, mode)
        cache, state, states = self.init_cache(z), first_state, [first_state]
        for _ in range(steps):
            params, cache = self.step(state, cache)
            state = self._draw(params, mode)
            states.append(state)
        return torch.stack(states, dim=-2)

    def rollout_naive(self, first_state: Tensor, z: Tensor, steps: int, *, mode: RolloutMode = "mean") -> Tensor:
        """Same as :meth:`rollout` but re-runs the full stack over the whole prefix at every step (O(T^2));
        kept as the reference for tests and benchmarks."""
        self._check_rollout(first_state, z, steps, mode)
        states = first_state.unsqueeze(-2)
        for _ in range(steps):
            loc, scale, logits = self._teacher_forced(states, z.unsqueeze(-2))
            state = self._draw((loc[:, -1], scale[:, -1], logits[:, -1]), mode)
            states = torch.cat([states, state.unsqueeze(-2)], dim=-2)
        return states
