"""Expert policies: DeepMimic's pre-trained humanoid3d actors (TF checkpoints read without TF) and a clip tracker."""

from mjhumanoid.experts.deepmimic_critic import DeepMimicCritic
from mjhumanoid.experts.deepmimic_policy import (
    EXPLORATION_NOISE,
    FINETUNED_DIR,
    SKILLS,
    DeepMimicPolicy,
    finetuned_skills,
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
from mjhumanoid.experts.tracking import TrackingExpert

__all__ = [
    "EXPLORATION_NOISE",
    "SKILLS",
    "CheckpointFormatError",
    "CheckpointReader",
    "DeepMimicCritic",
    "DeepMimicPolicy",
    "FINETUNED_DIR",
    "TensorInfo",
    "TrackingExpert",
    "crc32c",
    "finetuned_skills",
    "masked_crc32c",
    "read_checkpoint",
    "skill_checkpoint",
]
