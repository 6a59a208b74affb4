"""N humanoids imitating one clip, stepped together: one compiled call per control step for all of them.

:class:`VectorImitation` holds N imitation envs (``mjhumanoid.load``), each with its own physics, and steps them
all with :func:`mjhumanoid.control_step.batch_control_step_kernel`: PD targets, stable-PD physics, fall and
divergence checks, reward and DeepMimic's state for every env in one call from Python. Resets go through each
env's own ``reset`` (a reset per episode; the steps are the hot path). Env ``i``'s trajectory is the dm_control
env's, bit for bit, for the same seed and actions (``tests/test_vector.py``): the same kernels step it.

Per env, ``step`` leaves ``state`` (N, 197), ``reward``, ``discount``, ``terminated`` (a fall or divergence;
``discount`` 0), ``truncated`` (the time limit, which takes precedence as in dm_control; ``discount`` 1),
``clip_time`` and ``step_count`` in the env's arrays (float64 and bool; written in place, so copy what you keep).
``reset(mask, seeds)`` restarts the selected envs, each from its own seed (RSI draws from it), and
``step(actions, auto_reset=True)`` restarts the envs whose episode ended, keeping their last state in
``final_state``. The root assist, where the task has it, runs in the same call (:mod:`mjhumanoid.root_assist`;
``root_assist`` holds each env's mean wrench over the last step, :meth:`set_root_assist_scale` scales it).
``end_with_clip`` also truncates an episode of a clip that does not loop (kick) once the clip time reaches the
clip's end: past it the reference holds the last frame while the state's phase restarts at 0, so a
phase-reading policy would be asked for two motions at one phase. ``min_reward`` > 0 also ends an episode, as
a fall does (``terminated``, ``discount`` 0), at a step whose imitation reward is below it: early termination
on tracking failure, for training a clip without fall contacts (roll), whose failed attempts would otherwise
fill the rest of the episode; 0 (the default) is DeepMimic's env.

>>> from mjhumanoid.vector import VectorImitation
>>> envs = VectorImitation("walk", 4, seeds=[0, 1, 2, 3])
>>> envs.state.shape
(4, 197)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba.typed import List

from mjhumanoid.control_step import batch_control_step_kernel
from mjhumanoid.motion import Clip
from mjhumanoid.physics import ACTION_SIZE, STATE_SIZE
from mjhumanoid.tasks import DEFAULT_TIME_LIMIT, load

__all__ = ["VectorImitation", "horizon_seconds"]


def horizon_seconds(clip: Clip, start_time: float, seconds: float) -> float:
    """How long a run from ``start_time`` lasts if it stays up: ``seconds``, or for a clip that does not loop the
    time left until its end if that is shorter."""
    if clip.loop == "wrap":
        return float(seconds)
    left = clip.cycle_time - float(start_time)
    if not left > 0:
        raise ValueError(f"start time {start_time} s is at or past the end of {clip.name!r}, which does not loop "
                         f"({clip.cycle_time:.4f} s long); start earlier")
    return min(float(seconds), left)


class VectorImitation:
    """``num_envs`` envs of ``mjhumanoid.load(clip, task_kwargs=..., environment_kwargs={"time_limit": ...})``,
    stepped together and reset one by one; ``seeds`` (one per env) starts their first episodes."""

    def __init__(self, clip: str, num_envs: int, *, seeds: Sequence[int], time_limit: float = DEFAULT_TIME_LIMIT,
                 task_kwargs: dict | None = None, end_with_clip: bool = False, min_reward: float = 0.0) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if not 0.0 <= min_reward < 1.0:
            raise ValueError(f"min_reward must be in [0, 1) (the imitation reward's range), got {min_reward}")
        if len(seeds) != num_envs:
            raise ValueError(f"need one seed per env: {num_envs} envs, {len(seeds)} seeds")
        if "random" in (task_kwargs or {}):
            raise ValueError("task_kwargs['random'] is set per episode by reset(seeds=...); leave it out")
        kwargs = {**(task_kwargs or {}), "extra_observations": True}
        self.envs = [load(clip, task_kwargs=kwargs, environment_kwargs={"time_limit": time_limit})
                     for _ in range(num_envs)]
        first = self.envs[0]
        self.num_envs = num_envs
        self._nstep = first._n_sub_steps
        self._step_limit = first._step_limit  # dm_control's: time_limit / control_timestep (float, inf if none)
        self._time_limit, self._end_with_clip, self._min_reward = float(time_limit), end_with_clip, float(min_reward)
        self._limits = np.full(num_envs, self._step_limit)  # per episode: shorter where it ends with the clip
        self.state = np.zeros((num_envs, STATE_SIZE))
        self.final_state = np.zeros((num_envs, STATE_SIZE))
        self.root_assist = np.zeros((num_envs, 6))
        self.reward, self.discount, self.clip_time, self.start_time = (np.zeros(num_envs) for _ in range(4))
        self.terminated, self.truncated, self.diverged, self.fallen = (np.zeros(num_envs, bool) for _ in range(4))
        self.step_count = np.zeros(num_envs, np.int64)
        self.reset(seeds=seeds)
        self._records = List([env.task.step_record(env.physics) for env in self.envs])

    def set_root_assist_scale(self, scale: float) -> None:
        """Scale every env's root-assist wrench by ``scale`` (1: its gains as given; 0: none) from the next step
        on; for envs made with ``task_kwargs={"root_assist": ...}``."""
        for env in self.envs:
            env.task.root_assist_scale = scale

    @property
    def done(self) -> np.ndarray:
        """(N,) bool: the last step ended the env's episode."""
        return self.terminated | self.truncated

    def reset(self, mask: np.ndarray | None = None, seeds: Sequence[int] | None = None,
              start_times: Sequence[float] | None = None) -> None:
        """Restart the envs selected by ``mask`` (N bools; default all), each env ``i`` from ``seeds[i]`` if given
        (one entry per env, read for the selected ones), else continuing its random stream; ``start_times[i]``
        (clip time in s, one entry per env; NaN: where RSI would) starts env ``i``'s episode there instead of where
        RSI would, as the task's ``start_time`` does (for this episode only)."""
        for i in range(self.num_envs) if mask is None else np.flatnonzero(mask):
            env = self.envs[i]
            if seeds is not None:
                env.task._random = np.random.RandomState(int(seeds[i]))
            if start_times is None or np.isnan(start_times[i]):
                observation = env.reset().observation
            else:
                observation = self._reset_at(env, float(start_times[i]))
            self.state[i] = observation["state"]
            self.clip_time[i] = observation["clip_time"][0]
            self.root_assist[i] = 0.0
            self.start_time[i] = env.task.start_time
            self._limits[i] = self._episode_limit(env)
            self.step_count[i] = 0
            self.reward[i], self.discount[i] = 0.0, 1.0
            self.terminated[i] = self.truncated[i] = False

    def _episode_limit(self, env) -> float:
        """The step count that ends ``env``'s new episode: the time limit's, or with ``end_with_clip`` the one of
        :func:`horizon_seconds` (as dm_control's, ``horizon / control_timestep``)."""
        if not self._end_with_clip:
            return self._step_limit
        return horizon_seconds(env.task.clip, env.task.start_time, self._time_limit) / env.control_timestep()

    @staticmethod
    def _reset_at(env, start_time: float) -> dict:
        """``env.reset()`` with the task's fixed start time set to ``start_time`` for this episode."""
        if not (np.isfinite(start_time) and start_time >= 0):
            raise ValueError(f"start times must be finite, non-negative clip times in s, got {start_time}")
        task, fixed = env.task, env.task.fixed_start_time
        task.fixed_start_time = start_time
        try:
            return env.reset().observation
        finally:
            task.fixed_start_time = fixed

    def step(self, actions: np.ndarray, *, auto_reset: bool = False, seeds: Sequence[int] | None = None) -> None:
        """One control step of every env with ``actions`` (N, 36); with ``auto_reset``, the envs whose episode
        ended restart (from ``seeds`` as in :meth:`reset`), their last state kept in ``final_state``."""
        actions = np.ascontiguousarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, ACTION_SIZE):
            raise ValueError(f"actions must have shape ({self.num_envs}, {ACTION_SIZE}), got {actions.shape}")
        bad = batch_control_step_kernel(actions, self._nstep, self._records, self.start_time, self.state,
                                        self.clip_time, self.reward, self.diverged, self.fallen, self.root_assist)
        if bad >= 0:
            raise ValueError(f"env {bad}'s action holds non-finite values: {actions[bad]}")
        self.step_count += 1
        self.truncated[:] = self.step_count >= self._limits
        ended = self.diverged | self.fallen
        if self._min_reward > 0.0:
            ended |= self.reward < self._min_reward
        self.terminated[:] = ended & ~self.truncated
        self.discount[:] = np.where(self.terminated, 0.0, 1.0)
        done = self.done
        if auto_reset and done.any():
            outcome = [a.copy() for a in (self.reward, self.discount, self.terminated, self.truncated)]
            self.final_state[done] = self.state[done]
            self.reset(done, seeds)
            self.reward[:], self.discount[:], self.terminated[:], self.truncated[:] = outcome
