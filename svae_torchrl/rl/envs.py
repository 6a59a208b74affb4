"""TorchRL environments over mjhumanoid and the expert policies that produce demonstrations.

``make_batched_env(skill, num_envs, seed=...)`` is a native ``EnvBase`` with ``batch_size=[num_envs]`` over
:class:`mjhumanoid.vector.VectorImitation`: all its humanoids step in one compiled call, and the float32 entries
and step counts come out of the env itself (no transforms). ``make_env(skill, seed=...)`` is the single env: it
wraps ``mjhumanoid.load`` in torchrl's ``DMControlWrapper`` with float32 entries (``DoubleToFloat``) and a
``StepCounter``. Both give the same entries, and each of the batched env's rows the single env's values, bit for
bit (``tests/test_envs.py``).

Every episode is seeded from ``(seed, skill, episode id)`` alone, so an episode can be re-collected on its own
(after an interruption, by another worker or in another row of a batch) and come out the same: the env plays the
episode ids of its ``episode_ids`` schedule in order (a batched env hands the next id to whichever row resets,
rows in order), writes the current one as ``"episode_id"`` and, past the schedule, plays surplus episodes with id
-1.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, DoubleToFloat, EnvBase, StepCounter, TransformedEnv
from torchrl.envs.libs.dm_control import DMControlWrapper

import mjhumanoid
from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts import DeepMimicPolicy, TrackingExpert
from mjhumanoid.experts.acting import EXPERTS, expert_actor
from mjhumanoid.physics import ACTION_SIZE, STATE_SIZE
from mjhumanoid.rollout import RowByRow
from mjhumanoid.tasks import ACTION_MAX, ACTION_MIN
from mjhumanoid.vector import VectorImitation
from svae_torchrl import keys

__all__ = ["EXPERTS", "NOISE_SCALES", "ActionNoise", "BatchedImitationEnv", "EpisodeSeededDMControl", "RowByRow",
           "action_noise_scale", "check_start_band", "episode_seed", "expert_policy", "make_batched_env", "make_env",
           "make_worker_env", "skill_names"]

DEFAULT_TIME_LIMIT = 10.0  # seconds per demonstration episode (DeepMimic's evaluation horizon)
SURPLUS_EPISODE = -1  # id of episodes played past the schedule (collected by a worker, then discarded)


def skill_names() -> tuple[str, ...]:
    """The catalogue's skills in its order; a skill's index here is its ``skill_id``."""
    return tuple(load_catalogue())


def episode_seed(seed: int, skill: str, episode: int) -> int:
    """The seed of one episode: a function of the run seed, the skill and the episode id only."""
    entropy = [int(seed), zlib.crc32(skill.encode()), int(episode) % 2**32]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


class _EpisodeSchedule:
    """The episode ids successive resets play: ``episode_ids`` in order, then surplus (-1); or 0, 1, 2, ..."""

    def __init__(self, episode_ids: Sequence[int] | None) -> None:
        self._ids = list(episode_ids) if episode_ids is not None else None
        self._next = 0

    def take(self) -> int:
        k, self._next = self._next, self._next + 1
        if self._ids is None:
            return k
        return self._ids[k] if k < len(self._ids) else SURPLUS_EPISODE


#: Seed stream of a start band's draws, apart from the task's own RSI draw from the same episode seed.
_START_BAND_STREAM = 11


def check_start_band(band: Sequence[float] | None) -> tuple[float, float, float] | None:
    """``band`` as (LO, HI, SHARE) with 0 <= LO < HI <= 1 (clip phases) and 0 < SHARE <= 1, None for none (an
    empty sequence too); anything else is a ValueError."""
    if band is None or len(band) == 0:
        return None
    if len(band) != 3:
        raise ValueError(f"start_band is (LO, HI, SHARE), got {tuple(band)}")
    low, high, share = (float(x) for x in band)
    if not (0 <= low < high <= 1 and 0 < share <= 1):
        raise ValueError(f"start_band needs 0 <= LO < HI <= 1 (clip phases) and 0 < SHARE <= 1, got "
                         f"{tuple(band)}")
    return low, high, share


def _clip_of(skill: str, time_limit: float) -> str:
    catalogue = load_catalogue()
    if skill not in catalogue:
        raise KeyError(f"unknown skill {skill!r}; the catalogue has: {', '.join(catalogue)}")
    if not time_limit > 0:
        raise ValueError(f"time_limit must be positive, got {time_limit}")
    return catalogue[skill].clip


class EpisodeSeededDMControl(DMControlWrapper):
    """``DMControlWrapper`` that reseeds the task at every reset from the next id of an episode schedule."""

    def __init__(self, env, *, skill: str, seed: int, episode_ids: Sequence[int] | None, **kwargs) -> None:
        self._skill, self._seed = skill, int(seed)
        self._schedule = _EpisodeSchedule(episode_ids)
        self._episode = SURPLUS_EPISODE
        super().__init__(env, **kwargs)

    def _make_specs(self, env) -> None:
        super()._make_specs(env)
        self.observation_spec[keys.EPISODE_ID] = Unbounded(shape=(*self.batch_size, 1), dtype=torch.int64,
                                                           device=self.device)

    def read_obs(self, observations: dict) -> dict:
        """Observations under their dm_control names (torchrl's reader would rename ``"state"``)."""
        return {key: self.observation_spec[key].encode(val, ignore_device=True) for key, val in observations.items()}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._episode = self._schedule.take()
        self._env.task._random = np.random.RandomState(episode_seed(self._seed, self._skill, self._episode))
        out = super()._reset(tensordict, **kwargs)
        out[keys.EPISODE_ID] = torch.tensor([self._episode], device=self.device)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._step(tensordict)
        out[keys.EPISODE_ID] = torch.tensor([self._episode], device=self.device)
        return out


class BatchedImitationEnv(EnvBase):
    """``num_envs`` humanoids imitating ``skill``'s clip as one TorchRL env of ``batch_size=[num_envs]`` (see
    :func:`make_batched_env`). Rows reset where ``"_reset"`` says (all on a plain ``reset()``), each row's next
    episode taken from the schedule; the step runs every row, one compiled call. A step's
    ``"root_assist_scale"`` (``keys.ROOT_ASSIST_SCALE``, where given: its first row's) scales every row's root
    assist from that step on. ``start_band`` (LO, HI, SHARE): that share of the episodes starts at a clip phase
    drawn uniformly from [LO, HI], the rest where RSI puts them, each episode's draw seeded by its own seed:
    training on hard starts more often than RSI would."""

    def __init__(self, skill: str, num_envs: int, *, seed: int, rsi: bool = True,
                 time_limit: float = DEFAULT_TIME_LIMIT, root_assist: bool | dict = False,
                 episode_ids: Sequence[int] | None = None, end_with_clip: bool = False, min_reward: float = 0.0,
                 start_band: tuple[float, float, float] | None = None, device: str | torch.device = "cpu") -> None:
        clip = _clip_of(skill, time_limit)
        self._start_band = check_start_band(start_band)
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self._skill, self._seed = skill, int(seed)
        self._schedule = _EpisodeSchedule(episode_ids)
        self._episode = np.full(num_envs, SURPLUS_EPISODE, dtype=np.int64)
        self._vec = VectorImitation(clip, num_envs, seeds=[0] * num_envs, time_limit=time_limit,
                                    task_kwargs={"rsi": rsi, "root_assist": root_assist}, end_with_clip=end_with_clip,
                                    min_reward=min_reward)
        n, f32 = (num_envs,), torch.float32
        self.observation_spec = Composite(
            {keys.STATE: Unbounded((*n, STATE_SIZE), dtype=f32), keys.CLIP_TIME: Unbounded((*n, 1), dtype=f32),
             keys.ROOT_ASSIST: Unbounded((*n, 6), dtype=f32), keys.EPISODE_ID: Unbounded((*n, 1), dtype=torch.int64),
             keys.STEP_COUNT: Unbounded((*n, 1), dtype=torch.int64)}, shape=n, device=self.device)
        self.action_spec = Bounded(torch.as_tensor(ACTION_MIN, dtype=f32).expand(*n, ACTION_SIZE),
                                   torch.as_tensor(ACTION_MAX, dtype=f32).expand(*n, ACTION_SIZE),
                                   shape=(*n, ACTION_SIZE), dtype=f32, device=self.device)
        self.reward_spec = Unbounded((*n, 1), dtype=f32, device=self.device)
        self.done_spec = Composite({name: Categorical(2, (*n, 1), dtype=torch.bool)
                                    for name in ("done", "terminated", "truncated")}, shape=n, device=self.device)

    @property
    def vector_env(self) -> VectorImitation:
        """The numpy vector env underneath (its arrays are the rows' current values, float64)."""
        return self._vec

    def _observation(self) -> dict[str, torch.Tensor]:
        vec = self._vec
        return {keys.STATE: torch.from_numpy(vec.state).to(torch.float32),
                keys.CLIP_TIME: torch.from_numpy(vec.clip_time).to(torch.float32).unsqueeze(-1),
                keys.ROOT_ASSIST: torch.from_numpy(vec.root_assist).to(torch.float32),
                keys.EPISODE_ID: torch.from_numpy(self._episode.copy()).unsqueeze(-1),
                keys.STEP_COUNT: torch.from_numpy(vec.step_count.copy()).unsqueeze(-1)}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        rows = np.arange(self.batch_size[0]) if mask is None else np.flatnonzero(mask.reshape(-1).cpu().numpy())
        seeds = np.zeros(self.batch_size[0], dtype=np.int64)
        for i in rows:
            self._episode[i] = self._schedule.take()
            seeds[i] = episode_seed(self._seed, self._skill, int(self._episode[i]))
        selected = np.zeros(self.batch_size[0], dtype=bool)
        selected[rows] = True
        self._vec.reset(selected, seeds, None if self._start_band is None else self._band_starts(rows, seeds))
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool)
        return TensorDict({**self._observation(), "done": false, "terminated": false.clone(),
                           "truncated": false.clone()}, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        vec = self._vec
        scale = tensordict.get(keys.ROOT_ASSIST_SCALE, None)
        if scale is not None and float(scale.reshape(-1)[0]) != vec.envs[0].task.root_assist_scale:
            vec.set_root_assist_scale(float(scale.reshape(-1)[0]))
        vec.step(tensordict.get(keys.ACTION).detach().cpu().numpy().astype(np.float64))
        terminated = torch.from_numpy(vec.terminated.copy()).unsqueeze(-1)
        truncated = torch.from_numpy(vec.truncated.copy()).unsqueeze(-1)
        reward = torch.from_numpy(vec.reward).to(torch.float32).unsqueeze(-1)
        return TensorDict({**self._observation(), "reward": reward, "done": terminated | truncated,
                           "terminated": terminated, "truncated": truncated},
                          batch_size=self.batch_size, device=self.device)

    def _band_starts(self, rows: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        """Each resetting row's start: a clip time in the start band for the band's share of them (by a stream
        of the episode's seed apart from the task's), NaN (RSI) for the rest."""
        low, high, share = self._start_band
        cycle = self._vec.envs[0].task.clip.cycle_time
        starts = np.full(self.batch_size[0], np.nan)
        for i in rows:
            rng = np.random.default_rng([int(seeds[i]), _START_BAND_STREAM])
            if rng.random() < share:
                starts[i] = rng.uniform(low, high) * cycle
        return starts

    def _set_seed(self, seed: int | None) -> None:
        """Episodes are seeded by (seed, skill, episode id); a new seed applies from the next reset on."""
        if seed is not None:
            self._seed = int(seed)


def make_batched_env(skill: str, num_envs: int, *, seed: int, rsi: bool = True,
                     time_limit: float = DEFAULT_TIME_LIMIT, root_assist: bool | dict = False,
                     episode_ids: Sequence[int] | None = None, end_with_clip: bool = False,
                     min_reward: float = 0.0, start_band: tuple[float, float, float] | None = None,
                     device: str | torch.device = "cpu") -> BatchedImitationEnv:
    """``num_envs`` humanoids imitating ``skill``'s clip as one TorchRL env, ``batch_size=[num_envs]``, with
    :func:`make_env`'s entries per row and the same arguments. ``episode_ids`` is the schedule all rows share: a
    row that resets plays the next id (rows in order), so each episode is the single env's whatever ``num_envs``.
    The root assist runs compiled with the step, scaled by the actions' ``"root_assist_scale"`` where they carry
    one (:class:`BatchedImitationEnv`). ``end_with_clip``
    truncates episodes of a non-looping clip at its end, ``min_reward`` > 0 ends them at a step rewarded less
    (:class:`~mjhumanoid.vector.VectorImitation`), ``start_band`` starts a share of them in a phase band
    (:class:`BatchedImitationEnv`)."""
    return BatchedImitationEnv(skill, num_envs, seed=seed, rsi=rsi, time_limit=time_limit, root_assist=root_assist,
                               episode_ids=episode_ids, end_with_clip=end_with_clip, min_reward=min_reward,
                               start_band=start_band, device=device)


def make_env(skill: str, *, seed: int, rsi: bool = True, time_limit: float = DEFAULT_TIME_LIMIT,
             root_assist: bool | dict = False, episode_ids: Sequence[int] | None = None,
             device: str | torch.device = "cpu") -> TransformedEnv:
    """A TorchRL env imitating ``skill``'s clip (a skill of ``motions/catalogue.json``).

    Entries: ``"state"`` [197] float32, ``"clip_time"`` [1], ``"root_assist"`` [6] (force N, torque N m held over
    the last step; zeros when off), ``"episode_id"`` [1], ``"step_count"`` [1]; action [36] float32 PD targets.
    ``episode_ids``: the ids the successive episodes play (default 0, 1, 2, ...), each seeded by
    :func:`episode_seed`. ``root_assist``: ``True`` or a dict of :class:`mjhumanoid.root_assist.RootAssist` gains.
    """
    dm_env = mjhumanoid.load(_clip_of(skill, time_limit),
                             task_kwargs={"rsi": rsi, "root_assist": root_assist, "extra_observations": True},
                             environment_kwargs={"time_limit": time_limit})
    base = EpisodeSeededDMControl(dm_env, skill=skill, seed=seed, episode_ids=episode_ids, device=device)
    return TransformedEnv(base, Compose(DoubleToFloat(), StepCounter()))


def make_worker_env(skill: str, *, num_envs: int | None = None, **kwargs) -> EnvBase:
    """:func:`make_env` (or :func:`make_batched_env` given ``num_envs``) for a collector worker process: one torch
    thread, so that N workers share N cores instead of oversubscribing them (the experts are small; the
    simulation is single-threaded anyway)."""
    torch.set_num_threads(1)
    return make_env(skill, **kwargs) if num_envs is None else make_batched_env(skill, num_envs, **kwargs)


#: How the action noise's std is set per action entry: "action", ``noise_std`` in action units for every entry;
#: "a_norm", ``noise_std`` times each entry's std in DeepMimic's action normaliser (a_norm.std, shared by every
#: shipped humanoid3d policy), DeepMimic's exploration noise at ``noise_std`` = EXPLORATION_NOISE (0.05).
NOISE_SCALES = ("action", "a_norm")


def action_noise_scale(scale: str) -> torch.Tensor:
    """The per-entry multiplier [36] of the action noise's std for one of :data:`NOISE_SCALES`."""
    if scale == "action":
        return torch.ones(ACTION_SIZE)
    if scale == "a_norm":
        return DeepMimicPolicy.from_skill("walk").action_std.clone()
    raise ValueError(f"unknown noise scale {scale!r}; choose one of {', '.join(NOISE_SCALES)}")


class ActionNoise(nn.Module):
    """Adds N(0, (std * scale)^2) to the action (``scale``: per entry, default 1), drawn from a generator seeded
    by (seed, episode id, step): reproducible per episode whichever process or order plays it."""

    def __init__(self, std: float, seed: int, scale: torch.Tensor | None = None) -> None:
        super().__init__()
        if not std >= 0:
            raise ValueError(f"action noise std must be non-negative, got {std}")
        self.std, self.seed = float(std), int(seed)
        self.register_buffer("scale", torch.ones(ACTION_SIZE) if scale is None else scale.detach().clone())

    def forward(self, action: torch.Tensor, episode: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        if self.std == 0:
            return action
        noise = torch.empty_like(action)
        for i, (e, s) in enumerate(zip(episode.reshape(-1).tolist(), step.reshape(-1).tolist(), strict=True)):
            gen = torch.Generator().manual_seed(episode_seed(self.seed, "noise", e) * 100003 + s)
            noise.view(-1, action.shape[-1])[i] = torch.randn(action.shape[-1], generator=gen)
        return action + self.std * self.scale * noise


def expert_policy(expert: str, skill: str, *, noise_std: float = 0.0, seed: int = 0, row_by_row: bool = False,
                  keep_expert_action: bool = False, noise_scale: str = "action") -> TensorDictModule:
    """The TorchRL policy of an expert (one of :data:`EXPERTS`) for a skill, with optional Gaussian action noise
    (:class:`ActionNoise`, its std per entry ``noise_std`` times :func:`action_noise_scale` of ``noise_scale``) in
    ``"action"``, the action the env executes; ``keep_expert_action`` also writes the expert's clean action to
    ``"expert_action"`` (so a dataset can store it while the env executes the noisy one);
    ``row_by_row`` runs a network expert on each row of a batch alone (:class:`RowByRow`: for datasets).

    ``"tracking"``: :class:`~mjhumanoid.experts.TrackingExpert` on the skill's clip (any skill).
    ``"deepmimic"``: DeepMimic's pre-trained actor (walk, jump, spinkick, backflip), its mean action.
    ``"deepmimic_finetuned"``: that actor after PPO fine-tuning in mjhumanoid, where one is shipped
    (:func:`mjhumanoid.experts.finetuned_skills`).
    """
    catalogue = load_catalogue()
    if skill not in catalogue:
        raise KeyError(f"unknown skill {skill!r}; the catalogue has: {', '.join(catalogue)}")
    if expert == "tracking":
        policy = TrackingExpert(catalogue[skill].clip).as_tensordict_module(keys.CLIP_TIME, keys.ACTION)
    else:
        policy = _network(expert_actor(expert, skill), row_by_row)
    modules = [policy]
    if keep_expert_action:
        modules.append(TensorDictModule(torch.clone, in_keys=[keys.ACTION], out_keys=[keys.EXPERT_ACTION]))
    if noise_std != 0:
        modules.append(TensorDictModule(ActionNoise(noise_std, seed, action_noise_scale(noise_scale)),
                                        in_keys=[keys.ACTION, keys.EPISODE_ID, keys.STEP_COUNT],
                                        out_keys=[keys.ACTION]))
    return policy if len(modules) == 1 else TensorDictSequential(*modules)


def _network(policy: DeepMimicPolicy, row_by_row: bool) -> TensorDictModule:
    if row_by_row:
        return TensorDictModule(RowByRow(policy), in_keys=[keys.STATE], out_keys=[keys.ACTION])
    return policy.as_tensordict_module(keys.STATE, keys.ACTION)
