"""The state decoder P(s_t+1 | s_1:t, z): a conditional WaveNet with cached incremental generation.

Causal dilated convolutions with gated tanh * sigmoid units, residual and skip connections (van den Oord et
al., 2016), and the latent z as global conditioning. The output is a mixture of K diagonal Gaussians over
s_t+1 (K = 1: one Gaussian).

Every convolution is written channel-last: a kernel-k, dilation-d causal convolution is a linear map of the k
taps x[t - (k-1) d], ..., x[t - d], x[t]. The full (teacher-forced) pass gathers those taps for all t at once.
The one-step update (fast-wavenet style, Paine et al., 2016) pushes each new input's taps into the partial
pre-activations of the times ahead (:class:`WaveNetCache`), with the same weights rearranged once per rollout
(state normaliser and biases folded in) so that a step is a few small ``addmm`` calls per layer: the two
paths agree to rounding, and generation costs O(1) per step instead of re-running the stack over the prefix.
States are raw on both sides; the network normalises its inputs and maps its outputs back. Predicted deltas
s_t+1 - s_t are in units of their own std over the data (a second normaliser, fitted to the deltas), and every
generated state is projected onto valid states (:class:`~svae_torchrl.cvae.modules.state_layout.StateLayout`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from svae_torchrl.cvae.modules._checks import check_input
from svae_torchrl.cvae.modules.distributions import DiagGaussianMixture
from svae_torchrl.cvae.modules.noise import standard_normal
from svae_torchrl.cvae.modules.state_layout import StateLayout
from svae_torchrl.cvae.normalizer import StateNormalizer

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
    unread_inputs: tuple[int, ...] = ()  # state entries the network does not read (still predicted and advanced)
    min_log_std: float = -7.0  # clamp of the log-std head
    max_log_std: float = 2.0


class _LayerStep(NamedTuple):
    """One layer's weights rearranged for one-step products x_t [N, C] @ weight.

    The layer's residual input is carried without the residual biases of the layers below (one ``addmm`` per
    layer instead of two); their product with the taps is folded into ``offsets``.
    """

    dilation: int
    current: Tensor  # [C, 2C]: the tap of x_t itself
    future: tuple[Tensor, ...]  # [C, 2C] each: x_t's tap in the pre-activations of t + d, t + 2d, ...
    offsets: tuple[Tensor, ...]  # [2C] each: bases (see WaveNetCache) less z's projection
    residual: Tensor  # [C, C]


class _StepWeights(NamedTuple):
    """Everything of a cache that depends on the parameters only (not on z)."""

    input_weight: Tensor  # [D, C], the state normaliser folded in
    input_bias: Tensor  # [C]
    layers: tuple[_LayerStep, ...]
    condition_weight: Tensor  # [L, n_layers * 2C]: every layer's projection of z, stacked
    skip_weight: Tensor  # [n_layers * C, S]: every layer's skip projection, stacked
    skip_bias: Tensor  # [S]
    mean_head: tuple[Tensor, Tensor, Tensor] | None  # K = 1: see ConditionalWaveNet._mean_head


@dataclass
class WaveNetCache:
    """State of an incremental rollout, updated in place by :meth:`ConditionalWaveNet.step`.

    Instead of queues of past inputs, each layer keeps the partial pre-activations of the times ahead: when
    x_t is computed, its dilated taps at t + d, ..., t + (k-1) d are added at once (one ``addmm`` each), so a
    step costs k + 1 small matrix products per layer and no copies. Taps before the first state are the zero
    causal padding of :meth:`ConditionalWaveNet.forward`: a time that m earlier inputs reach starts from
    ``bases[layer][m]`` (bias, z's projection, and the folded residual biases of those m taps and the current one).

    time: states fed so far.
    weights: the rearranged weights (:class:`_StepWeights`).
    bases: per layer, k pre-activation starts, [N, 2C] each.
    pending: per layer, {time: its pre-activation so far}, [N, 2C] each.
    """

    time: int
    weights: _StepWeights
    bases: tuple[tuple[Tensor, ...], ...]
    pending: tuple[dict[int, Tensor], ...]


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


class ConditionalWaveNet(nn.Module):
    """P(s_t+1 | s_1:t, z) as a mixture of K diagonal Gaussians, in raw state units.

    Args:
        state_dim: dimension of a state.
        latent_dim: dimension of the conditioning latent z.
        config: layer sizes and output options.
        normalizer: the network reads normalised states and predicts in normalised units, mapped back to raw
            units on output (None: the identity); shared with the other networks.
        delta_normalizer: (mean, std) of the deltas s_t+1 - s_t over the data (predict_delta only): the head
            predicts (delta - mean) / std, so every entry's target is O(1) however little it moves per step
            (None: deltas in units of the state std, as before deltas had their own).
        layout: keeps generated states valid (unit quaternions, phase wrapped; :class:`StateLayout`) and wraps
            phase deltas (None: states are unconstrained).
    """

    def __init__(self, state_dim: int, latent_dim: int, config: WaveNetConfig = WaveNetConfig(),
                 normalizer: StateNormalizer | None = None, *, delta_normalizer: StateNormalizer | None = None,
                 layout: StateLayout | None = None) -> None:
        super().__init__()
        if state_dim < 1 or latent_dim < 1:
            raise ValueError(f"state_dim and latent_dim must be positive, got {state_dim}, {latent_dim}")
        if config.kernel_size < 2 or not config.dilations or min(config.dilations) < 1 or config.num_stacks < 1:
            raise ValueError(f"need kernel_size >= 2, positive dilations and num_stacks >= 1, got {config}")
        if config.num_mixtures < 1:
            raise ValueError(f"num_mixtures must be >= 1, got {config.num_mixtures}")
        for name, module in (("normaliser", normalizer), ("delta normaliser", delta_normalizer), ("layout", layout)):
            if module is not None and module.dim != state_dim:
                raise ValueError(f"the {name} is for {module.dim}-D states, not {state_dim}-D")
        if delta_normalizer is not None and not config.predict_delta:
            raise ValueError("a delta normaliser needs WaveNetConfig(predict_delta=True)")
        self.state_dim, self.latent_dim, self.config, self.normalizer = state_dim, latent_dim, config, normalizer
        self.delta_normalizer, self.layout = delta_normalizer, layout
        if not all(0 <= i < state_dim for i in config.unread_inputs):
            raise ValueError(f"unread_inputs {config.unread_inputs} must index {state_dim}-D states")
        channels, skip = config.residual_channels, config.skip_channels
        self.input = nn.Linear(state_dim, channels)
        read = torch.ones(state_dim)
        read[list(config.unread_inputs)] = 0.0
        self.register_buffer("read_mask", read, persistent=False)  # from the config, so not in checkpoints
        self.layers = nn.ModuleList(
            _GatedResidualLayer(channels, skip, latent_dim, config.kernel_size, dilation)
            for _ in range(config.num_stacks)
            for dilation in config.dilations
        )
        outputs = config.num_mixtures * (2 * state_dim + 1)  # per component: a logit, D means, D log-stds
        self.head = nn.Sequential(nn.ReLU(), nn.Linear(skip, skip), nn.ReLU(), nn.Linear(skip, outputs))
        self._memo: tuple[tuple, _StepWeights] | None = None  # see _step_weights

    @property
    def receptive_field(self) -> int:
        """How many states (the current one included) a prediction can see."""
        return 1 + sum(layer.history for layer in self.layers)

    def _input_weight(self) -> Tensor:
        """The input projection's weight with the columns of ``unread_inputs`` zeroed: those entries reach the
        network as their normalised mean."""
        return self.input.weight * self.read_mask if self.config.unread_inputs else self.input.weight

    def _state_affine(self) -> tuple[Tensor, Tensor]:
        """(mean, std) of the normaliser; (0, 1) without one."""
        if self.normalizer is None:
            weight = self.input.weight
            return weight.new_zeros(self.state_dim), weight.new_ones(self.state_dim)
        return self.normalizer.loc, self.normalizer.scale

    def _output_affine(self) -> tuple[Tensor, Tensor]:
        """(shift, unit) of the head's output: a predicted mean m means s_t + shift + unit * m (predict_delta)
        or shift + unit * m. Deltas: the delta normaliser's (mean, std) of s_t+1 - s_t, else (0, the state
        std); states: the state normaliser's (mean, std)."""
        if self.config.predict_delta and self.delta_normalizer is not None:
            return self.delta_normalizer.loc, self.delta_normalizer.scale
        mean, std = self._state_affine()
        return (torch.zeros_like(mean) if self.config.predict_delta else mean), std

    def _mixture_params(self, skip_sum: Tensor, state: Tensor) -> MixtureParams:
        """Head output for skip sums [..., S] at raw states [..., D] -> (loc, scale, logits), raw units."""
        k, d = self.config.num_mixtures, self.state_dim
        out = self.head(skip_sum)
        logits = out[..., :k]
        loc, log_std = out[..., k:].unflatten(-1, (2, k, d)).unbind(-3)
        shift, unit = self._output_affine()
        loc = shift + unit * loc
        scale = unit * log_std.clamp(self.config.min_log_std, self.config.max_log_std).exp()
        if self.config.predict_delta:
            loc = loc + state.unsqueeze(-2)
        return loc, scale, logits

    def step_nll(self, params: MixtureParams, state: Tensor, next_state: Tensor) -> Tensor:
        """-log P(s_t+1 | s_1:t, z) per step, averaged over the D state entries, [...], in the units the head
        predicts in: deltas s_t+1 - s_t (phase wrapped, see :class:`StateLayout`) less their mean, over their
        std (predict_delta), or normalised states. A per-dimension mean, so its size does not grow with D.

        Args:
            params: the decoder's output for s_t (loc, scale [..., K, D], logits [..., K]).
            state, next_state: s_t and s_t+1, raw, [..., D].
        """
        loc, scale, logits = params
        shift, unit = self._output_affine()
        if self.config.predict_delta:
            delta = next_state - state if self.layout is None else self.layout.difference(next_state, state)
            target, loc = (delta - shift) / unit, (loc - state.unsqueeze(-2) - shift) / unit
        else:
            target, loc = (next_state - shift) / unit, (loc - shift) / unit
        return -DiagGaussianMixture(loc, scale / unit, logits).log_prob(target) / self.state_dim

    def state_error(self, state: Tensor, reference: Tensor) -> Tensor:
        """(state - reference) / the state std per entry, [..., D]: the phase difference wrapped (layout)."""
        delta = state - reference if self.layout is None else self.layout.difference(state, reference)
        return delta / self._state_affine()[1]

    def valid(self, state: Tensor) -> Tensor:
        """state [..., D] projected onto valid states by the layout (unit quaternions, phase in [0, 1));
        unchanged without a layout."""
        return state if self.layout is None else self.layout.project(state)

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
        state = state.reshape(-1, steps, self.state_dim)
        x = F.linear(state if self.normalizer is None else self.normalizer(state), self._input_weight(),
                     self.input.bias)
        z = z.reshape(x.shape[0], -1, self.latent_dim)
        skip_sum = 0.0
        for layer in self.layers:
            x, skip = layer(x, layer.condition(z))
            skip_sum = skip_sum + skip
        loc, scale, logits = self._mixture_params(skip_sum, state)
        return (loc.reshape(*batch, *loc.shape[1:]), scale.reshape(*batch, *scale.shape[1:]),
                logits.reshape(*batch, *logits.shape[1:]))

    def init_cache(self, z: Tensor) -> WaveNetCache:
        """An empty cache (nothing fed yet) for latents z [N, L]: z's projections and the rearranged weights."""
        check_input(z, "z", last_dim=self.latent_dim, min_ndim=2)
        if z.ndim != 2:
            raise ValueError(f"init_cache takes z of shape [N, {self.latent_dim}], got {tuple(z.shape)}")
        weights = self._step_weights()
        conditions = (z @ weights.condition_weight).split(2 * self.config.residual_channels, dim=-1)
        bases = tuple(tuple(offset + condition for offset in step.offsets)
                      for condition, step in zip(conditions, weights.layers, strict=True))
        return WaveNetCache(time=0, weights=weights, bases=bases, pending=tuple({} for _ in self.layers))

    def _step_weights(self) -> _StepWeights:
        """The weights of :class:`WaveNetCache`, rearranged. With gradients off they are memoised until a
        parameter or buffer is replaced or updated in place (as optimisers and ``load_state_dict`` do)."""
        key = tuple((id(t), t._version) for t in (*self.parameters(), *self.buffers()))
        if not torch.is_grad_enabled() and self._memo is not None and self._memo[0] == key:
            return self._memo[1]
        channels, taps = self.config.residual_channels, self.config.kernel_size
        mean, std = self._state_affine()
        input_weight = self._input_weight() / std  # the normaliser folded in: W ((s - mean) / std) + b
        layers, residual_bias = [], self.input.bias.new_zeros(channels)  # the residual biases below, summed
        for layer in self.layers:
            blocks = layer.dilated.weight.split(channels, dim=1)  # taps oldest first: x_t-(k-1)d, ..., x_t
            current, future = blocks[-1].t(), tuple(blocks[taps - 1 - m].t() for m in range(1, taps))
            offsets = [layer.dilated.bias + residual_bias @ current]
            for weight in future:
                offsets.append(offsets[-1] + residual_bias @ weight)
            layers.append(_LayerStep(layer.dilation, current.contiguous(), tuple(w.contiguous() for w in future),
                                     tuple(offsets), layer.residual_and_skip.weight[:channels].t().contiguous()))
            residual_bias = residual_bias + layer.residual_and_skip.bias[:channels]
        weights = _StepWeights(
            input_weight=input_weight.t().contiguous(),
            input_bias=self.input.bias - input_weight @ mean,
            layers=tuple(layers),
            condition_weight=torch.cat([layer.condition.weight for layer in self.layers]).t().contiguous(),
            skip_weight=torch.cat([layer.residual_and_skip.weight[channels:] for layer in self.layers], 1).t()
            .contiguous(),
            skip_bias=sum(layer.residual_and_skip.bias[channels:] for layer in self.layers),
            mean_head=self._mean_head() if self.config.num_mixtures == 1 else None,
        )
        self._memo = None if torch.is_grad_enabled() else (key, weights)
        return weights

    def _advance(self, state: Tensor, cache: WaveNetCache) -> Tensor:
        """Feed raw s_t [N, D] through every layer: the skip sum of time t, [N, S]; updates the cache."""
        t, channels, weights = cache.time, self.config.residual_channels, cache.weights
        x = torch.addmm(weights.input_bias, state, weights.input_weight)  # less the residual biases below
        activations, last = [], len(weights.layers) - 1
        for i, (layer, bases, pending) in enumerate(zip(weights.layers, cache.bases, cache.pending, strict=True)):
            pre = torch.addmm(pending.pop(t, bases[0]), x, layer.current)
            for m, weight in enumerate(layer.future, start=1):
                ahead = t + m * layer.dilation
                pending[ahead] = torch.addmm(pending.get(ahead, bases[m]), x, weight)
            pre[:, :channels].tanh_()
            activations.append(F.glu(pre, dim=-1))  # tanh(filter) * sigmoid(gate)
            if i < last:  # the last layer's residual output is never read
                x = torch.addmm(x, activations[-1], layer.residual)
        cache.time = t + 1
        return torch.addmm(weights.skip_bias, torch.cat(activations, dim=-1), weights.skip_weight)

    def step(self, state: Tensor, cache: WaveNetCache) -> tuple[MixtureParams, WaveNetCache]:
        """Feed s_t [N, D]; returns the parameters of P(s_t+1 | s_1:t, z) ([N, K, D], [N, K, D], [N, K]) and
        the cache, updated in place for time t + 1. Differentiable in the parameters, the states and z."""
        return self._mixture_params(self._advance(state, cache), state), cache

    def _mean_head(self) -> tuple[Tensor, Tensor, Tensor]:
        """The head's weights for the mean of a single Gaussian only, in raw units: (W1, b1, W_loc), with the
        hidden layer given one more unit that is always 1 and carries the output bias (one ``addmm`` less)."""
        d = self.state_dim
        shift, unit = self._output_affine()
        hidden, out = self.head[1], self.head[3]
        loc_bias = unit * out.bias[1: 1 + d] + shift
        hidden_weight = torch.cat([hidden.weight.t(), hidden.weight.new_zeros(hidden.in_features, 1)], dim=1)
        loc_weight = torch.cat([(unit[:, None] * out.weight[1: 1 + d]).t(), loc_bias[None]])
        return hidden_weight, torch.cat([hidden.bias, hidden.bias.new_ones(1)]), loc_weight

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

    def rollout(self, first_state: Tensor, z: Tensor, steps: int, *, mode: RolloutMode = "mean",
                noise_std: float = 0.0) -> Tensor:
        """Generate s_2:steps+1 from s_1 = first_state [N, D] under z [N, L], with the per-layer cache.

        mode "mean" feeds back each predicted mean; "sample" a reparameterised sample (see
        :meth:`DiagGaussianMixture.sample`). Every generated state is made valid (:meth:`valid`) before it is
        returned and fed back. ``noise_std`` > 0 (training): what is fed back is the generated state plus
        Gaussian noise of that many state stds (the state normaliser's; made valid again), so the decoder
        learns to steer back from states off the demonstrations; the returned states are the predictions.
        Differentiable in the parameters, first_state and z. Returns [N, steps + 1, D], s_1 included.

        This is the one rollout of the package: training's free-running loss, tau~ and evaluation use it.
        """
        self._check_rollout(first_state, z, steps, mode)
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        cache, fed, states = self.init_cache(z), first_state, [first_state]
        fast = mode == "mean" and cache.weights.mean_head is not None  # only the mean is needed: no scale, logits
        if fast:
            hidden_weight, hidden_bias, loc_weight = cache.weights.mean_head
        noise_scale = noise_std * self._state_affine()[1]
        for _ in range(steps):
            if fast:
                hidden = F.relu(torch.addmm(hidden_bias, F.relu(self._advance(fed, cache)), hidden_weight))
                state = torch.addmm(fed, hidden, loc_weight) if self.config.predict_delta else hidden @ loc_weight
            else:
                params, cache = self.step(fed, cache)
                state = self._draw(params, mode)
            state = self.valid(state)
            states.append(state)
            fed = self.valid(state + noise_scale * standard_normal(state.shape, state)) if noise_std else state
        return torch.stack(states, dim=-2)

    def rollout_naive(self, first_state: Tensor, z: Tensor, steps: int, *, mode: RolloutMode = "mean") -> Tensor:
        """Same as :meth:`rollout` (without noise) but re-runs the full stack over the whole prefix at every
        step (O(T^2)); kept as the reference for tests and benchmarks."""
        self._check_rollout(first_state, z, steps, mode)
        states = first_state.unsqueeze(-2)
        for _ in range(steps):
            loc, scale, logits = self._teacher_forced(states, z.unsqueeze(-2))
            state = self.valid(self._draw((loc[:, -1], scale[:, -1], logits[:, -1]), mode))
            states = torch.cat([states, state.unsqueeze(-2)], dim=-2)
        return states
