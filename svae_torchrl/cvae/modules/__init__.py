"""The CVAE's networks (paper, Figure 1) and their TensorDictModule wrappers."""

from svae_torchrl.cvae.modules.distributions import DiagGaussianMixture
from svae_torchrl.cvae.modules.encoder import EncoderConfig, TrajectoryEncoder
from svae_torchrl.cvae.modules.networks import (
    make_encoder_network,
    make_policy_network,
    make_state_decoder_network,
    make_variational_network,
)
from svae_torchrl.cvae.modules.policy import GaussianPolicy, PolicyConfig
from svae_torchrl.cvae.modules.state_layout import StateLayout
from svae_torchrl.cvae.modules.wavenet import ConditionalWaveNet, WaveNetCache, WaveNetConfig

__all__ = [
    "ConditionalWaveNet",
    "DiagGaussianMixture",
    "EncoderConfig",
    "GaussianPolicy",
    "PolicyConfig",
    "StateLayout",
    "TrajectoryEncoder",
    "WaveNetCache",
    "WaveNetConfig",
    "make_encoder_network",
    "make_policy_network",
    "make_state_decoder_network",
    "make_variational_network",
]
