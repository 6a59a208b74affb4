"""Expert policies: DeepMimic's pre-trained humanoid3d actors (TF checkpoints read without TF), a clip tracker,
residual policies and the fine-tuned weights shipped in :mod:`~mjhumanoid.experts.zoo`.

Names load on first use (PEP 562), so that ``mjhumanoid.experts.zoo``'s torch-free listing does not import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Each public name and the submodule that defines it.
_SOURCES = {
    "EXPLORATION_NOISE": "deepmimic_policy",
    "DeepMimicPolicy": "deepmimic_policy",
    "DeepMimicCritic": "deepmimic_critic",
    "ResidualPolicy": "residual_policy",
    "TrackingExpert": "tracking",
    "SKILLS": "deepmimic_files",
    "skill_checkpoint": "deepmimic_files",
    "FINETUNED_DIR": "zoo",
    "finetuned_skills": "zoo",
    "load_finetuned": "zoo",
    "CheckpointFormatError": "tf_checkpoint",
    "CheckpointReader": "tf_checkpoint",
    "TensorInfo": "tf_checkpoint",
    "crc32c": "tf_checkpoint",
    "masked_crc32c": "tf_checkpoint",
    "read_checkpoint": "tf_checkpoint",
}

__all__ = sorted(_SOURCES)


def __getattr__(name: str) -> Any:
    if name not in _SOURCES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_SOURCES[name]}"), name)


def __dir__() -> list[str]:
    return sorted({*globals(), *_SOURCES})
