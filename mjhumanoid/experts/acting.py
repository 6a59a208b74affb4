"""Experts as dm_control policies, ``policy(time_step) -> action``, by name: for the viewer, videos and scripts.

``"deepmimic"``: DeepMimic's pre-trained actor of the task's skill (mean action); ``"deepmimic_finetuned"``: that
actor fine-tuned in mjhumanoid, where one is shipped; ``"tracking"``: the clip's pose one control step ahead
(:class:`TrackingExpert`; falls within about two seconds without the root assist).
"""

from __future__ import annotations

from collections.abc import Callable

import dm_env
import numpy as np
import torch

from mjhumanoid.experts.deepmimic_policy import SKILLS, DeepMimicPolicy, finetuned_skills
from mjhumanoid.experts.tracking import TrackingExpert

__all__ = ["EXPERTS", "dm_control_policy"]

#: Expert names, the tracker first: it plays every clip.
EXPERTS = ("tracking", "deepmimic", "deepmimic_finetuned")


def dm_control_policy(expert: str, env) -> Callable[[dm_env.TimeStep], np.ndarray]:
    """``expert``'s policy for an mjhumanoid environment ``env`` (its task's clip names the skill)."""
    skill = env.task.clip.name
    if expert == "tracking":
        tracker = TrackingExpert(skill)
        return lambda time_step: tracker.action(env.task.clip_time(env.physics))
    if expert == "deepmimic":
        if skill not in SKILLS:
            raise ValueError(f"no DeepMimic policy for {skill!r}; there are: {', '.join(SKILLS)} "
                             "(use --expert tracking for any clip)")
        actor = DeepMimicPolicy.from_skill(skill)
    elif expert == "deepmimic_finetuned":
        if skill not in finetuned_skills():
            raise ValueError(f"no fine-tuned policy for {skill!r}; there are: {', '.join(finetuned_skills())}")
        actor = DeepMimicPolicy.from_finetuned(skill)
    else:
        raise ValueError(f"unknown expert {expert!r}; choose one of {', '.join(EXPERTS)}")

    @torch.no_grad()
    def act(time_step: dm_env.TimeStep) -> np.ndarray:
        state = torch.as_tensor(time_step.observation["state"], dtype=torch.float32)
        return actor(state).numpy().astype(np.float64)

    return act
