"""TensorDictModule wrappers: the CVAE's networks reading and writing the keys of :mod:`svae_torchrl.keys`.

All of them run on window batches [..., T] (any leading batch dims: [B, T] or [B, M, T]); ``config=None`` means
the module's default config. ``normalizer``: the :class:`StateNormalizer` the network applies to the states it
reads (pass one instance to all networks; None: the identity); inputs and outputs stay in raw state units.
"""

from __future__ import annotations

from tensordict.nn import TensorDictModule

from svae_torchrl import keys
from svae_torchrl.cvae.modules.encoder import EncoderConfig, TrajectoryEncoder
from svae_torchrl.cvae.modules.policy import GaussianPolicy, PolicyConfig
from svae_torchrl.cvae.modules.state_layout import StateLayout
from svae_torchrl.cvae.modules.wavenet import ConditionalWaveNet, WaveNetConfig
from svae_torchrl.cvae.normalizer import StateNormalizer


def make_encoder_network(state_dim: int, latent_dim: int, config: EncoderConfig | None = None, *,
                         normalizer: StateNormalizer | None = None) -> TensorDictModule:
    """q(z | s_1:T): reads "state" [..., T, D]; writes "z_loc", "z_scale" [..., T, L] (one posterior per window,
    repeated over T)."""
    return TensorDictModule(TrajectoryEncoder(state_dim, latent_dim, config or EncoderConfig(), normalizer),
                            in_keys=[keys.STATE], out_keys=[keys.Z_LOC, keys.Z_SCALE])


def make_state_decoder_network(state_dim: int, latent_dim: int,
                               config: WaveNetConfig | None = None, *,
                               normalizer: StateNormalizer | None = None,
                               delta_normalizer: StateNormalizer | None = None,
                               layout: StateLayout | None = None) -> TensorDictModule:
    """P(s_t+1 | s_1:t, z): reads "state" [..., T, D] and "z" [..., T, L]; writes "next_state_loc",
    "next_state_scale" [..., T, K, D] and "next_state_logits" [..., T, K]. Its ``.module`` is the
    :class:`ConditionalWaveNet`, whose ``rollout`` generates with the cache; ``delta_normalizer`` and
    ``layout`` as there (deltas in their own std; valid generated states)."""
    wavenet = ConditionalWaveNet(state_dim, latent_dim, config or WaveNetConfig(), normalizer,
                                 delta_normalizer=delta_normalizer, layout=layout)
    return TensorDictModule(wavenet, in_keys=[keys.STATE, keys.Z],
                            out_keys=[keys.NEXT_STATE_LOC, keys.NEXT_STATE_SCALE, keys.NEXT_STATE_LOGITS])


def make_policy_network(state_dim: int, latent_dim: int, action_dim: int,
                        config: PolicyConfig | None = None, *,
                        normalizer: StateNormalizer | None = None) -> TensorDictModule:
    """pi(a_t | s_t, z): reads "state" and "z"; writes "action_loc", "action_scale" [..., T, A]."""
    return TensorDictModule(GaussianPolicy(state_dim, latent_dim, action_dim, config or PolicyConfig(), normalizer),
                            in_keys=[keys.STATE, keys.Z], out_keys=[keys.ACTION_LOC, keys.ACTION_SCALE])


def make_variational_network(state_dim: int, latent_dim: int, action_dim: int,
                             config: EncoderConfig | None = None, *,
                             normalizer: StateNormalizer | None = None) -> TensorDictModule:
    """Q_alpha(V | tau~) of eq. 6: a BiLSTM-attention encoder over (state, action) sequences; reads "state" and
    "action" [..., T, .]; writes "q_v_loc", "q_v_scale" [..., T, L] (one Gaussian per trajectory, repeated)."""
    encoder = TrajectoryEncoder(state_dim + action_dim, latent_dim, config or EncoderConfig(), normalizer)
    return TensorDictModule(encoder, in_keys=[keys.STATE, keys.ACTION], out_keys=[keys.Q_V_LOC, keys.Q_V_SCALE])
