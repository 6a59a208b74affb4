"""Imitation tasks in the dm_control suite style: one task per humanoid3d clip that pybullet_data ships.

Observation ``"state"``: DeepMimic's 197-D state (float64). Action: DeepMimic's 36-D PD targets. Reward:
DeepMimic's imitation reward. Control at 30 Hz over stable PD at 240 Hz. An episode ends on a fall contact
(the floor touching any link but the ankles), on physics divergence (flagged in ``task.diverged``), or at the
time limit.
"""

from __future__ import annotations

import collections
import functools

import numpy as np
from dm_control.rl import control
from dm_control.suite import base
from dm_control.utils import containers
from dm_env import specs

from mjhumanoid.motion import Clip, available_clips
from mjhumanoid.physics import ACTION_SIZE, STATE_SIZE, Physics
from mjhumanoid.reward import ImitationReward

__all__ = ["SUITE", "ALL_TASKS", "load", "Imitation", "CONTROL_TIMESTEP", "DEFAULT_TIME_LIMIT"]

CONTROL_TIMESTEP = 1 / 30  # seconds per action, DeepMimic's UpdateRate
DEFAULT_TIME_LIMIT = 20.0  # seconds, as pybullet's DeepMimic env
#: DeepMimic's action bounds (cCtCtrlUtil::BuildBoundsPDSpherical/Revolute, as pybullet lists them).
ACTION_MIN = np.array([
    -4.8, -1, -1, -1, -4.0, -1, -1, -1, -7.78, -1, -1, -1, -7.85, -6.28, -1, -1, -1, -12.56, -1, -1, -1,
    -4.71, -7.78, -1, -1, -1, -7.85, -6.28, -1, -1, -1, -8.46, -1, -1, -1, -4.71,
])
ACTION_MAX = np.array([
    4.8, 1, 1, 1, 4.0, 1, 1, 1, 8.78, 1, 1, 1, 4.71, 6.28, 1, 1, 1, 12.56, 1, 1, 1, 7.85, 8.78, 1, 1, 1,
    4.71, 6.28, 1, 1, 1, 10.1, 1, 1, 1, 7.85,
])

SUITE = containers.TaggedTasks()


class Imitation(base.Task):
    """Track one clip; ``clip`` answers ``qpos(t)``, ``qvel(t)``, ``cycle_time`` and ``phase(t)``."""

    def __init__(self, clip_name: str, physics: Physics, random=None, rsi: bool = True) -> None:
        super().__init__(random=random)
        self.clip = Clip.load(clip_name, physics.layout)
        self.rsi = rsi
        self.start_time = 0.0
        self.diverged = False
        self.fallen = False
        self._reward = ImitationReward(physics)

    def clip_time(self, physics: Physics) -> float:
        """Time in the clip that the current physics time corresponds to."""
        return self.start_time + float(physics.data.time)

    def initialize_episode(self, physics: Physics) -> None:
        """Start on the clip: at a uniformly random time under RSI, else at its first frame."""
        self.start_time = float(self.random.uniform(0.0, self.clip.cycle_time)) if self.rsi else 0.0
        self.diverged = False
        self.fallen = False
        qpos = self.clip.qpos(self.start_time)
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = self.clip.qvel(self.start_time)
        physics.set_pd_targets(physics.pd_targets_as_action(qpos))

    def before_step(self, action, physics: Physics) -> None:
        physics.set_pd_targets(action)

    def after_step(self, physics: Physics) -> None:
        self.diverged = self.diverged or physics.diverged()
        self.fallen = self.fallen or physics.fall_contact()

    def action_spec(self, physics: Physics) -> specs.BoundedArray:
        return specs.BoundedArray((ACTION_SIZE,), np.float64, ACTION_MIN, ACTION_MAX, name="pd_targets")

    def observation_spec(self, physics: Physics) -> collections.OrderedDict:
        return collections.OrderedDict(state=specs.Array((STATE_SIZE,), np.float64, name="state"))

    def get_observation(self, physics: Physics) -> collections.OrderedDict:
        if self.diverged:
            return collections.OrderedDict(state=np.zeros(STATE_SIZE))
        t = self.clip_time(physics)
        return collections.OrderedDict(state=physics.deepmimic_state(self.clip.phase(t)))

    def get_reward(self, physics: Physics) -> float:
        if self.diverged:
            return 0.0
        t = self.clip_time(physics)
        return self._reward(physics, self.clip.qpos(t), self.clip.qvel(t))

    def get_termination(self, physics: Physics) -> float | None:
        return 0.0 if (self.fallen or self.diverged) else None


def _make(clip_name: str, time_limit: float = DEFAULT_TIME_LIMIT, random=None, rsi: bool = True,
          physics_timestep: float | None = None, environment_kwargs: dict | None = None) -> control.Environment:
    physics = Physics.from_scene(timestep=physics_timestep)
    task = Imitation(clip_name, physics, random=random, rsi=rsi)
    kwargs = dict(environment_kwargs or {})
    kwargs.setdefault("time_limit", time_limit)
    kwargs.setdefault("control_timestep", CONTROL_TIMESTEP)
    return control.Environment(physics, task, **kwargs)


for _name in available_clips():
    _factory = functools.partial(_make, _name)
    _factory.__name__ = _name
    SUITE.add("imitation")(_factory)

ALL_TASKS: tuple[str, ...] = tuple(SUITE.keys())


def load(task_name: str, task_kwargs: dict | None = None, environment_kwargs: dict | None = None
         ) -> control.Environment:
    """A dm_control Environment imitating one clip.

    ``task_kwargs``: ``random`` (seed or RandomState), ``rsi`` (reference state initialisation, default on),
    ``physics_timestep`` (seconds, default 1/240). ``environment_kwargs``: ``time_limit`` (seconds, default 20)
    and anything else ``control.Environment`` takes.
    """
    if task_name not in SUITE:
        raise KeyError(f"unknown task {task_name!r}; available: {', '.join(ALL_TASKS)}")
    return SUITE[task_name](**(task_kwargs or {}), environment_kwargs=environment_kwargs)
