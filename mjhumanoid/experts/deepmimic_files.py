"""Where DeepMimic's pre-trained humanoid3d policies lie: TensorFlow checkpoints inside the installed pybullet_data.

Torch-free, so that listing the skills costs no torch import (:mod:`mjhumanoid.suite` reads :data:`SKILLS`).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["SKILLS", "skill_checkpoint"]

#: The skills pybullet_data ships a DeepMimic humanoid3d policy (actor and critic) for.
SKILLS = ("walk", "jump", "spinkick", "backflip", "walk_COMenabled")


def skill_checkpoint(skill: str) -> str:
    """Checkpoint prefix of a skill's policy inside the installed ``pybullet_data``."""
    if skill not in SKILLS:
        raise ValueError(f"unknown DeepMimic skill {skill!r}; valid skills: {', '.join(SKILLS)}")
    import pybullet_data

    return os.fspath(Path(pybullet_data.getDataPath(), "data", "policies", "humanoid3d", f"humanoid3d_{skill}.ckpt"))
