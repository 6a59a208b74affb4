"""Experts by name: as dm_control policies, ``policy(time_step) -> action``, for the viewer, videos and scripts;
and as batched policies for :func:`mjhumanoid.rollout.rollout` (evaluation).

``"deepmimic"``: DeepMimic's pre-trained actor of the task's skill (mean action); ``"deepmimic_finetuned"``: that
actor fine-tuned in mjhumanoid, where one is shipped; ``"tracking"``: the clip's pose one control step ahead
(:class:`TrackingExpert`; open loop, it soon falls without the root assist: docs/code-notes.md#acting).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import dm_env
import numpy as np
import torch
from torch import Tensor

from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts.deepmimic_policy import DeepMimicPolicy
from mjhumanoid.experts.tracking import TrackingExpert
from mjhumanoid.experts.zoo import SKILLS, finetuned_skills, load_finetuned
from mjhumanoid.rollout import RowByRow

__all__ = ["EXPERTS", "BatchedExpert", "batched_expert", "dm_control_policy", "expert_actor", "expert_weights_sha256"]

#: Expert names, the tracker first: it plays every clip. Append only: datasets store indices into it ("expert_id").
EXPERTS = ("tracking", "deepmimic", "deepmimic_finetuned")


def expert_actor(expert: str, skill: str, weights: str | os.PathLike[str] | None = None) -> DeepMimicPolicy:
    """The actor network of a network expert (``"deepmimic"`` or ``"deepmimic_finetuned"``) for ``skill``;
    ``weights``: a fine-tuned state dict other than the shipped one (a candidate, before it ships)."""
    if weights is not None:
        if expert != "deepmimic_finetuned":
            raise ValueError(f"weights go with the deepmimic_finetuned expert, not {expert!r}")
        return load_finetuned(skill, path=weights)
    if expert == "deepmimic":
        if skill not in SKILLS:
            raise ValueError(f"no DeepMimic policy for {skill!r}; there are: {', '.join(SKILLS)} "
                             "(use --expert tracking for any clip)")
        return DeepMimicPolicy.from_skill(skill)
    if expert == "deepmimic_finetuned":
        if skill not in finetuned_skills():
            raise ValueError(f"no fine-tuned policy for {skill!r}; there are: {', '.join(finetuned_skills())}")
        return load_finetuned(skill)
    raise ValueError(f"unknown expert {expert!r}; choose one of {', '.join(EXPERTS)}")


def expert_weights_sha256(expert: str, skill: str, weights: str | os.PathLike[str] | None = None) -> str | None:
    """:meth:`DeepMimicPolicy.weights_sha256` of a network expert's actor for ``skill``; None for the tracker,
    which has no weights (its clip is the dataset card's record)."""
    return None if expert == "tracking" else expert_actor(expert, skill, weights).weights_sha256()


def dm_control_policy(expert: str, env) -> Callable[[dm_env.TimeStep], np.ndarray]:
    """``expert``'s policy for an mjhumanoid environment ``env``: the tracker follows the env's own clip file, a
    network expert is the one of the skill the clip is named after."""
    if expert == "tracking":
        tracker = TrackingExpert(str(env.task.clip.path))
        return lambda time_step: tracker.action(env.task.clip_time(env.physics))
    actor = expert_actor(expert, env.task.clip.name)

    @torch.no_grad()
    def act(time_step: dm_env.TimeStep) -> np.ndarray:
        state = torch.as_tensor(time_step.observation["state"], dtype=torch.float32)
        return actor(state).numpy().astype(np.float64)

    return act


@dataclass(frozen=True)
class BatchedExpert:
    """An expert as :func:`mjhumanoid.rollout.rollout` runs it: ``policy`` reads the entries named in ``reads``."""

    policy: Callable[..., Tensor]
    reads: tuple[str, ...]


def batched_expert(expert: str, skill: str, weights: str | os.PathLike[str] | None = None) -> BatchedExpert:
    """``expert``'s batched policy for ``skill``'s clip (a catalogue skill's, else the clip of that name); each row
    acts as :func:`dm_control_policy` would on its own, bit for bit (networks run row by row,
    :class:`~mjhumanoid.rollout.RowByRow`; the tracker reads the float64 clip time and returns float64 targets)."""
    if expert == "tracking":
        catalogue = load_catalogue()
        tracker = TrackingExpert(catalogue[skill].clip if skill in catalogue else skill)

        def track(clip_time: Tensor) -> Tensor:
            return torch.from_numpy(np.stack([tracker.action(t) for t in clip_time.reshape(-1).tolist()]))

        return BatchedExpert(track, ("clip_time",))
    return BatchedExpert(RowByRow(expert_actor(expert, skill, weights)), ("state",))
