"""Pre-trained expert policies: DeepMimic's humanoid3d actors, read from TensorFlow checkpoints without TF."""

from mjhumanoid.experts.deepmimic_policy import (
    EXPLORATION_NOISE,
    SKILLS,
    DeepMimicPolicy,
    skill_checkpoint,
)
from mjhumanoid.experts.tf_checkpoint import (
    CheckpointFormatError,
    CheckpointReader,
    TensorInfo,
    crc32c,
    masked_crc32c,
    read_checkpoint,
)

__all__ = [
    "EXPLORATION_NOISE",
    "SKILLS",
    "CheckpointFormatError",
    "CheckpointReader",
    "DeepMimicPolicy",
    "TensorInfo",
    "crc32c",
    "masked_crc32c",
    "read_checkpoint",
    "skill_checkpoint",
]
