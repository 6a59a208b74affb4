"""The trajectory encoder q(z | s_1:T): BiLSTM, attention pooling, diagonal-Gaussian heads (paper, Figure 1)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from svae_torchrl.cvae.modules._checks import check_input
from svae_torchrl.cvae.modules.vmap_mode import in_ensemble_call
from svae_torchrl.cvae.normalizer import StateNormalizer


@dataclass(frozen=True)
class EncoderConfig:
    """Sizes of a :class:`TrajectoryEncoder`; the defaults train at a useful rate on a 2-core CPU."""

    hidden_size: int = 128  # LSTM units per direction
    num_layers: int = 1  # stacked BiLSTM layers
    attention_size: int = 64  # width of the additive-attention scorer
    min_log_std: float = -7.0  # clamp of the log-std head: scale in [exp(-7), exp(2)]
    max_log_std: float = 2.0


class TrajectoryEncoder(nn.Module):
    """Maps a sequence x_1:T to a diagonal Gaussian over a latent: N(loc, diag(scale^2)).

    A BiLSTM reads the sequence, additive attention pools its outputs into one vector (so every step can
    contribute, not only the ends), and two linear heads give the mean and the log-std. Used as the CVAE
    encoder q(z | s_1:T) and, over (state, action) sequences, as the variational network Q_alpha(V | tau~).

    Args:
        input_dim: features per step (the concatenated width when several sequences are given).
        latent_dim: dimension of the latent.
        config: layer sizes.
        normalizer: applied to the first sequence, the states (None: the identity); shared with the other networks.
    """

    def __init__(self, input_dim: int, latent_dim: int, config: EncoderConfig = EncoderConfig(),
                 normalizer: StateNormalizer | None = None) -> None:
        super().__init__()
        if input_dim < 1 or latent_dim < 1:
            raise ValueError(f"input_dim and latent_dim must be positive, got {input_dim}, {latent_dim}")
        if normalizer is not None and normalizer.dim > input_dim:
            raise ValueError(f"a normaliser of {normalizer.dim} states is wider than the input ({input_dim})")
        self.normalizer = normalizer
        self.input_dim, self.latent_dim, self.config = input_dim, latent_dim, config
        self.lstm = nn.LSTM(
            input_dim, config.hidden_size, num_layers=config.num_layers, batch_first=True, bidirectional=True
        )
        width = 2 * config.hidden_size
        self.attention = nn.Sequential(nn.Linear(width, config.attention_size), nn.Tanh(),
                                       nn.Linear(config.attention_size, 1))
        self.loc_head = nn.Linear(width, latent_dim)
        self.log_std_head = nn.Linear(width, latent_dim)

    def encode(self, *sequences: Tensor) -> tuple[Tensor, Tensor]:
        """(loc, scale) of the posterior, each [..., latent_dim], from sequences [..., T, d_k] (concatenated)."""
        if self.normalizer is not None:
            check_input(sequences[0], "encoder state input", last_dim=self.normalizer.dim, min_ndim=2)
            sequences = (self.normalizer(sequences[0]), *sequences[1:])
        x = sequences[0] if len(sequences) == 1 else torch.cat(sequences, dim=-1)
        check_input(x, "encoder input", last_dim=self.input_dim, min_ndim=2)
        batch, (steps, width) = x.shape[:-2], x.shape[-2:]
        x = x.reshape(-1, steps, width)
        hidden = unrolled_lstm(self.lstm, x) if in_ensemble_call() else self.lstm(x)[0]  # [N, T, 2H]
        weights = self.attention(hidden).softmax(dim=-2)  # [N, T, 1], sums to 1 over time
        pooled = (weights * hidden).sum(dim=-2)
        log_std = self.log_std_head(pooled).clamp(self.config.min_log_std, self.config.max_log_std)
        loc, scale = self.loc_head(pooled), log_std.exp()
        return loc.reshape(*batch, -1), scale.reshape(*batch, -1)

    def forward(self, *sequences: Tensor) -> tuple[Tensor, Tensor]:
        """Like :meth:`encode`, repeated over time ([..., T, latent_dim], an expanded view), so the posterior can
        sit in a [..., T] TensorDict."""
        loc, scale = self.encode(*sequences)
        shape = (*sequences[0].shape[:-1], self.latent_dim)
        return loc.unsqueeze(-2).expand(shape), scale.unsqueeze(-2).expand(shape)


def unrolled_lstm(lstm: nn.LSTM, x: Tensor) -> Tensor:
    """``lstm(x)[0]`` for a batch-first, bidirectional ``lstm`` from zero states, written as one matrix product
    per step (PyTorch's fused LSTM has no ``vmap`` rule): x [N, T, in] -> [N, T, 2H]."""
    for layer in range(lstm.num_layers):
        outputs = []
        for suffix in (f"_l{layer}", f"_l{layer}_reverse"):
            w_ih, w_hh = getattr(lstm, "weight_ih" + suffix), getattr(lstm, "weight_hh" + suffix)
            bias = getattr(lstm, "bias_ih" + suffix) + getattr(lstm, "bias_hh" + suffix)
            inputs = x @ w_ih.transpose(-1, -2) + bias  # every step's input projection at once
            h = c = x.new_zeros(x.shape[0], lstm.hidden_size)
            steps = range(x.shape[1]) if suffix.endswith(str(layer)) else reversed(range(x.shape[1]))
            hs = [None] * x.shape[1]
            for t in steps:
                i, f, g, o = (inputs[:, t] + h @ w_hh.transpose(-1, -2)).chunk(4, dim=-1)
                c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
                h = torch.sigmoid(o) * torch.tanh(c)
                hs[t] = h
            outputs.append(torch.stack(hs, dim=1))
        x = torch.cat(outputs, dim=-1)
    return x
