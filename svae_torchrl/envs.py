"""TorchRL environments over mjhumanoid and the expert policies that produce demonstrations.

``make_env(skill, seed=...)`` wraps ``mjhumanoid.load`` in torchrl's ``DMControlWrapper`` with float32 entries
(``DoubleToFloat``) and a ``StepCounter``. Every episode is seeded from ``(seed, skill, episode id)`` alone, so an
episode can be re-collected on its own (after an interruption, or by another worker) and come out the same: the
env plays the episode ids of its ``episode_ids`` schedule in order, writes the current one as ``"episode_id"``
and, past the schedule, plays surplus episodes with id -1.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import Compose, DoubleToFloat, StepCounter, TransformedEnv
from torchrl.envs.libs.dm_control import DMControlWrapper

import mjhumanoid
from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts import SKILLS as DEEPMIMIC_SKILLS
from mjhumanoid.experts import DeepMimicPolicy, TrackingExpert, finetuned_skills
from svae_torchrl import keys

__all__ = ["EXPERTS", "ActionNoise", "EpisodeSeededDMControl", "episode_seed", "expert_policy", "make_env",
           "make_worker_env", "skill_names"]

DEFAULT_TIME_LIMIT = 10.0  # seconds per demonstration episode (DeepMimic's evaluation horizon)
#: Expert names; a dataset's "expert_id" indexes this tuple (append only: ids are stored in datasets).
EXPERTS = ("tracking", "deepmimic", "deepmimic_finetuned")
SURPLUS_EPISODE = -1  # id of episodes played past the schedule (collected by a worker, then discarded)


def skill_names() -> tuple[str, ...]:
    """The catalogue's skills in its order; a skill's index here is its ``skill_id``."""
    return tuple(load_catalogue())


def episode_seed(seed: int, skill: str, episode: int) -> int:
    """The seed of one episode: a function of the run seed, the skill and the episode id only."""
    entropy = [int(seed), zlib.crc32(skill.encode()), int(episode) % 2**32]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


class EpisodeSeededDMControl(DMControlWrapper):
    """``DMControlWrapper`` that reseeds the task at every reset from the next id of an episode schedule."""

    def __init__(self, env, *, skill: str, seed: int, episode_ids: Sequence[int] | None, **kwargs) -> None:
        self._skill, self._seed = skill, int(seed)
        self._schedule = list(episode_ids) if episode_ids is not None else None
        self._next = 0
        self._episode = SURPLUS_EPISODE
        super().__init__(env, **kwargs)

    def _make_specs(self, env) -> None:
        super()._make_specs(env)
        self.observation_spec[keys.EPISODE_ID] = Unbounded(shape=(*self.batch_size, 1), dtype=torch.int64,
                                                           device=self.device)

    def read_obs(self, observations: dict) -> dict:
        """Observations under their dm_control names (torchrl's reader would rename ``"state"``)."""
        return {key: self.observation_spec[key].encode(val, ignore_device=True) for key, val in observations.items()}

    def _next_episode(self) -> int:
        if self._schedule is None:
            return self._next
        return self._schedule[self._next] if self._next < len(self._schedule) else SURPLUS_EPISODE

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._episode = self._next_episode()
        self._next += 1
        self._env.task._random = np.random.RandomState(episode_seed(self._seed, self._skill, self._episode))
        out = super()._reset(tensordict, **kwargs)
        out[keys.EPISODE_ID] = torch.tensor([self._episode], device=self.device)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._step(tensordict)
        out[keys.EPISODE_ID] = torch.tensor([self._episode], device=self.device)
        return out


def make_env(skill: str, *, seed: int, rsi: bool = True, time_limit: float = DEFAULT_TIME_LIMIT,
             root_assist: bool | dict = False, episode_ids: Sequence[int] | None = None,
             device: str | torch.device = "cpu") -> TransformedEnv:
    """A TorchRL env imitating ``skill``'s clip (a skill of ``motions/catalogue.json``).

    Entries: ``"state"`` [197] float32, ``"clip_time"`` [1], ``"root_assist"`` [6] (force N, torque N m held over
    the last step; zeros when off), ``"episode_id"`` [1], ``"step_count"`` [1]; action [36] float32 PD targets.
    ``episode_ids``: the ids the successive episodes play (default 0, 1, 2, ...), each seeded by
    :func:`episode_seed`. ``root_assist``: ``True`` or a dict of :class:`mjhumanoid.tasks.RootAssist` gains.
    """
    catalogue = load_catalogue()
    if skill not in catalogue:
        raise KeyError(f"unknown skill {skill!r}; the catalogue has: {', '.join(catalogue)}")
    if not time_limit > 0:
        raise ValueError(f"time_limit must be positive, got {time_limit}")
    dm_env = mjhumanoid.load(catalogue[skill].clip,
                             task_kwargs={"rsi": rsi, "root_assist": root_assist, "extra_observations": True},
                             environment_kwargs={"time_limit": time_limit})
    base = EpisodeSeededDMControl(dm_env, skill=skill, seed=seed, episode_ids=episode_ids, device=device)
    return TransformedEnv(base, Compose(DoubleToFloat(), StepCounter()))


def make_worker_env(skill: str, **kwargs) -> TransformedEnv:
    """:func:`make_env` for a collector worker process: one torch thread, so that N workers share N cores
    instead of oversubscribing them (the experts are small; the simulation is single-threaded anyway)."""
    torch.set_num_threads(1)
    return make_env(skill, **kwargs)


class ActionNoise(nn.Module):
    """Adds N(0, std^2) to the action, drawn from a generator seeded by (seed, episode id, step): reproducible
    per episode whichever process or order plays it."""

    def __init__(self, std: float, seed: int) -> None:
        super().__init__()
        if not std >= 0:
            raise ValueError(f"action noise std must be non-negative, got {std}")
        self.std, self.seed = float(std), int(seed)

    def forward(self, action: torch.Tensor, episode: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        if self.std == 0:
            return action
        noise = torch.empty_like(action)
        for i, (e, s) in enumerate(zip(episode.reshape(-1).tolist(), step.reshape(-1).tolist(), strict=True)):
            gen = torch.Generator().manual_seed(episode_seed(self.seed, "noise", e) * 100003 + s)
            noise.view(-1, action.shape[-1])[i] = torch.randn(action.shape[-1], generator=gen)
        return action + self.std * noise


def expert_policy(expert: str, skill: str, *, noise_std: float = 0.0, seed: int = 0) -> TensorDictModule:
    """The TorchRL policy of an expert (one of :data:`EXPERTS`) for a skill, with optional Gaussian action noise.

    ``"tracking"``: :class:`~mjhumanoid.experts.TrackingExpert` on the skill's clip (any skill).
    ``"deepmimic"``: DeepMimic's pre-trained actor (walk, jump, spinkick, backflip), its mean action.
    ``"deepmimic_finetuned"``: that actor after PPO fine-tuning in mjhumanoid, where one is shipped
    (:func:`mjhumanoid.experts.finetuned_skills`: walk).
    """
    catalogue = load_catalogue()
    if skill not in catalogue:
        raise KeyError(f"unknown skill {skill!r}; the catalogue has: {', '.join(catalogue)}")
    if expert == "tracking":
        policy = TrackingExpert(catalogue[skill].clip).as_tensordict_module(keys.CLIP_TIME, keys.ACTION)
    elif expert == "deepmimic":
        if skill not in DEEPMIMIC_SKILLS:
            raise ValueError(f"no DeepMimic policy for skill {skill!r}; there are: {', '.join(DEEPMIMIC_SKILLS)}")
        policy = DeepMimicPolicy.from_skill(skill).as_tensordict_module(keys.STATE, keys.ACTION)
    elif expert == "deepmimic_finetuned":
        if skill not in finetuned_skills():
            raise ValueError(f"no fine-tuned policy for skill {skill!r}; there are: {', '.join(finetuned_skills())}")
        policy = DeepMimicPolicy.from_finetuned(skill).as_tensordict_module(keys.STATE, keys.ACTION)
    else:
        raise ValueError(f"unknown expert {expert!r}; choose one of {', '.join(EXPERTS)}")
    if noise_std == 0:
        return policy
    noise = TensorDictModule(ActionNoise(noise_std, seed), in_keys=[keys.ACTION, keys.EPISODE_ID, keys.STEP_COUNT],
                             out_keys=[keys.ACTION])
    return TensorDictSequential(policy, noise)
