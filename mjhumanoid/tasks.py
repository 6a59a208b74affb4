"""Imitation tasks in the dm_control suite style: one task per humanoid3d clip that pybullet_data ships.

Observation ``"state"``: DeepMimic's 197-D state (float64). Action: DeepMimic's 36-D PD targets. Reward:
DeepMimic's imitation reward. Control at 30 Hz over stable PD at 240 Hz. An episode ends on a fall contact
(the floor touching any link but the ankles), on physics divergence (flagged in ``task.diverged``), or at the
time limit.
"""

from __future__ import annotations

import collections
import functools
import re
from pathlib import Path

import numpy as np
from dm_control.rl import control
from dm_control.suite import base
from dm_control.utils import containers
from dm_env import specs

from mjhumanoid.motion import Clip, available_clips
from mjhumanoid.physics import ACTION_SIZE, DEFAULT_FALL_CONTACT_BODIES, STATE_SIZE, Physics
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

    def __init__(self, clip_name: str, physics: Physics, random=None, rsi: bool = True,
                 fall_contact_bodies: tuple[int, ...] | None = None) -> None:
        super().__init__(random=random)
        self.clip = Clip.load(clip_name, physics.layout)
        if fall_contact_bodies is None:
            fall_contact_bodies = deepmimic_fall_contact_bodies(self.clip.name)
        self.fall_contact_bodies = tuple(fall_contact_bodies)
        physics.set_fall_contact_bodies(self.fall_contact_bodies)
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
        return collections.OrderedDict(state=physics.deepmimic_state(t / self.clip.cycle_time % 1.0))

    def get_reward(self, physics: Physics) -> float:
        if self.diverged:
            return 0.0
        return self._reward(physics, *self.clip.reference(self.clip_time(physics)))

    def get_termination(self, physics: Physics) -> float | None:
        return 0.0 if (self.fallen or self.diverged) else None


def deepmimic_fall_contact_bodies(clip_name: str) -> tuple[int, ...]:
    """The fall-contact links DeepMimic's own arguments file sets for a clip (pybullet_data/args), else the
    default (every link but the ankles). Crawling and get-up clips allow more contacts, or all."""
    import pybullet_data

    args = Path(pybullet_data.getDataPath()) / "args" / f"run_humanoid3d_{clip_name}_args.txt"
    if not args.is_file():
        return DEFAULT_FALL_CONTACT_BODIES
    match = re.search(r"--fall_contact_bodies((?:\s+\d+)*)", args.read_text())
    return tuple(int(x) for x in match.group(1).split()) if match else ()


def _make(clip_name: str, time_limit: float = DEFAULT_TIME_LIMIT, random=None, rsi: bool = True,
          physics_timestep: float | None = None, fall_contact_bodies: tuple[int, ...] | None = None,
          environment_kwargs: dict | None = None) -> control.Environment:
    physics = Physics.from_scene(timestep=physics_timestep)
    task = Imitation(clip_name, physics, random=random, rsi=rsi, fall_contact_bodies=fall_contact_bodies)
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
    ``physics_timestep`` (seconds, default 1/240), ``fall_contact_bodies`` (DeepMimic link ids; default: the
    clip's DeepMimic arguments file, else every link but the ankles). ``environment_kwargs``: ``time_limit``
    (seconds, default 20) and anything else ``control.Environment`` takes.
    """
    if task_name not in SUITE:
        raise KeyError(f"unknown task {task_name!r}; available: {', '.join(ALL_TASKS)}")
    return SUITE[task_name](**(task_kwargs or {}), environment_kwargs=environment_kwargs)
