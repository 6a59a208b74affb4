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

import mujoco
import numpy as np
from dm_control.rl import control
from dm_control.suite import base
from dm_control.utils import containers
from dm_env import specs

from mjhumanoid.compiled_record import PicklesWithoutRecords
from mjhumanoid.control_step import StepRecord, assist_kernel, control_step_kernel, new_step_record
from mjhumanoid.environment import ImitationEnvironment
from mjhumanoid.motion import Clip, available_clips, clip_path, is_motion_path
from mjhumanoid.physics import ACTION_SIZE, DEFAULT_FALL_CONTACT_BODIES, STATE_SIZE, Physics
from mjhumanoid.reward import ImitationReward
from mjhumanoid.root_assist import (
    STEP_SUBSTEPS,
    TOTAL_FORCE,
    TOTAL_STEPS,
    TOTAL_TORQUE,
    RootAssist,
    new_assist_record,
)

__all__ = ["SUITE", "ALL_TASKS", "load", "Imitation", "CONTROL_TIMESTEP", "DEFAULT_TIME_LIMIT", "clip_pose_action"]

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


def clip_pose_action(physics: Physics, clip: Clip, clip_time: float, lookahead: float = CONTROL_TIMESTEP
                     ) -> np.ndarray:
    """The 36-D action whose PD targets are ``clip``'s pose at ``clip_time + lookahead``: an action taken at clip
    time ``t`` is held for one control step, so it asks for the pose the clip reaches when that step ends
    (open-loop clip tracking; :meth:`Imitation.clip_pose_action` reads the time from a running task)."""
    return physics.pd_targets_as_action(clip.qpos(float(clip_time) + lookahead))


class Imitation(PicklesWithoutRecords, base.Task):
    """Track one clip; ``clip`` answers ``qpos(t)``, ``qvel(t)``, ``cycle_time`` and ``phase(t)``.

    ``root_assist`` (a :class:`~mjhumanoid.root_assist.RootAssist`, ``True`` for its default gains; default off)
    adds a labelled, non-physical wrench on the root (:mod:`mjhumanoid.root_assist`), scaled by
    ``root_assist_scale``; :meth:`mean_assist` gives its mean magnitudes this episode. ``extra_observations``
    adds ``"clip_time"`` (1,), the
    clip time of the observation in s, and ``"root_assist"`` (6,), the mean wrench over the last control step
    (zeros when off), so that policies and datasets outside the process can read them. ``start_time`` starts
    every episode at that clip time (overriding RSI).
    """

    _records = ("_step",)
    _step: tuple[mujoco.MjData, mujoco.MjOption, float, StepRecord] | None = None  # see step_record

    def __init__(self, clip_name: str, physics: Physics, random=None, rsi: bool = True,
                 fall_contact_bodies: tuple[int, ...] | None = None,
                 root_assist: RootAssist | dict | bool | None = None, extra_observations: bool = False,
                 start_time: float | None = None) -> None:
        super().__init__(random=random)
        if start_time is not None and not (np.isfinite(start_time) and start_time >= 0):
            raise ValueError(f"start_time must be a finite, non-negative clip time in s, got {start_time}")
        self.fixed_start_time = start_time
        self.root_assist = RootAssist.coerce(root_assist)
        self.extra_observations = extra_observations
        # The assist's arrays, shared with the compiled control step's AssistRecord (see step_record).
        self._assist_on = np.array([self.root_assist is not None])
        self._assist_gains = np.array(self.root_assist.gains if self.root_assist else (0.0,) * 4, dtype=float)
        self._assist_scale = np.ones(1)
        self._assist_step_wrench = np.zeros(6)  # the last control step's mean wrench
        self._assist_totals = np.zeros(4)  # indexed by mjhumanoid.root_assist.TOTAL_FORCE, ...
        self.clip = Clip.load(clip_name, physics.layout)
        physics.root_wrench = None if self.root_assist is None else self._assist_wrench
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

    def clip_pose_action(self, physics: Physics, time: float | None = None) -> np.ndarray:
        """:func:`clip_pose_action` of this task's clip at clip ``time`` (default: the current clip time): the
        clip's pose one control step ahead, as an action."""
        return clip_pose_action(physics, self.clip, self.clip_time(physics) if time is None else time)

    def initialize_episode(self, physics: Physics) -> None:
        """Start on the clip: at ``start_time`` if given, else at a uniformly random time under RSI, else at 0."""
        if self.fixed_start_time is not None:
            self.start_time = float(self.fixed_start_time)
        else:
            self.start_time = float(self.random.uniform(0.0, self.clip.cycle_time)) if self.rsi else 0.0
        self.diverged = False
        self.fallen = False
        self._assist_step_wrench[:] = 0.0
        self._assist_totals[:] = 0.0
        qpos, qvel = self.clip.reference(self.start_time)
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = qvel
        physics.set_pd_targets(physics.pd_targets_as_action(qpos))

    @property
    def root_assist_scale(self) -> float:
        """The factor on the root assist's wrench (1: the gains as given; 0: none), for this and later steps."""
        return float(self._assist_scale[0])

    @root_assist_scale.setter
    def root_assist_scale(self, scale: float) -> None:
        if self.root_assist is None:
            raise ValueError("this task has no root assist to scale; make it with root_assist=True")
        if not (np.isfinite(scale) and scale >= 0):
            raise ValueError(f"root_assist_scale must be finite and non-negative, got {scale}")
        self._assist_scale[0] = scale

    def _assist_wrench(self, physics: Physics) -> np.ndarray:
        """The root-assist wrench for the coming physics step (``Physics.root_wrench``, dm_control's own step):
        the compiled control step's :func:`~mjhumanoid.control_step.assist_kernel`, which also writes it."""
        assist_kernel(self.step_record(physics), self.start_time)
        return physics.data.xfrc_applied[physics.layout.body_id[0]].copy()

    def fuses_physics_hooks(self, physics: Physics) -> bool:
        """Whether ``control_step`` stands for the physics' hooks too: the physics' root-wrench hook is this
        task's assist, which the control step runs compiled, or there is neither."""
        own = self._assist_wrench if self.root_assist is not None else None
        return physics.root_wrench == own

    def before_step(self, action: np.ndarray, physics: Physics) -> None:
        physics.set_pd_targets(action)
        self._assist_step_wrench[:] = 0.0
        self._assist_totals[STEP_SUBSTEPS] = 0.0

    def mean_assist(self) -> tuple[float, float]:
        """Mean root-assist force (N) and torque (N m) magnitude per physics step this episode (0 when off)."""
        totals = self._assist_totals
        steps = max(totals[TOTAL_STEPS], 1.0)
        return float(totals[TOTAL_FORCE] / steps), float(totals[TOTAL_TORQUE] / steps)

    def after_step(self, physics: Physics) -> None:
        if self._assist_totals[STEP_SUBSTEPS]:  # the mean root-assist wrench over the control step
            self._assist_step_wrench /= self._assist_totals[STEP_SUBSTEPS]
        self.diverged = self.diverged or physics.diverged()
        self.fallen = self.fallen or physics.fall_contact()

    def control_step(self, action: np.ndarray, physics: Physics,
                     nstep: int) -> tuple[float, collections.OrderedDict, float | None]:
        """dm_control's ``before_step``, ``physics.step(nstep)``, ``after_step`` and the results of
        ``get_reward``, ``get_observation`` and ``get_termination``, as one compiled call
        (:func:`mjhumanoid.control_step.control_step_kernel`), bit for bit (``tests/test_tasks.py``), the root
        assist included. Only where :meth:`fuses_physics_hooks`."""
        action = physics.as_action(action)
        state = np.empty(STATE_SIZE)
        valid, diverged, fallen, reward = control_step_kernel(action, nstep, self.step_record(physics),
                                                              self.start_time, state)
        if not valid:
            raise ValueError(f"action holds non-finite values: {action}")
        self.fallen = self.fallen or fallen
        if diverged or self.diverged:
            self.diverged = True
            reward, state = 0.0, np.zeros(STATE_SIZE)
        return reward, self._observation(state, self.start_time + physics.data.ptr.time), \
            self.get_termination(physics)

    def step_record(self, physics: Physics) -> StepRecord:
        """The StepRecord the control step of ``physics`` reads, rebuilt for a new mjData or timestep (checked
        through the model's option struct: cheaper than dm_control's properties)."""
        step, data = self._step, physics.data.ptr
        if step is None or step[0] is not data or step[1].timestep != step[2]:
            reward, opt = self._reward, physics.model.ptr.opt
            assist = new_assist_record(self._assist_on, self._assist_gains, self._assist_scale,
                                       int(physics.layout.body_id[0]), float(opt.timestep), data.xfrc_applied,
                                       self._assist_step_wrench, self._assist_totals)
            record = new_step_record(physics.kernel_record, physics.act_record, self.clip.kernel_record,
                                     reward.reference_views, reward.kernel_record, np.empty(physics.model.nq),
                                     np.empty(physics.model.nv), assist)
            self._step = step = (data, opt, opt.timestep, record)
        return step[3]

    @classmethod
    def fuses_its_hooks(cls) -> bool:
        """Whether ``control_step`` stands for this class's hooks: false for a subclass that overrides any of
        them, for which ImitationEnvironment then steps as dm_control does."""
        hooks = ("before_step", "after_step", "get_reward", "get_observation", "get_termination")
        return all(getattr(cls, name) is getattr(Imitation, name) for name in hooks)

    def action_spec(self, physics: Physics) -> specs.BoundedArray:
        return specs.BoundedArray((ACTION_SIZE,), np.float64, ACTION_MIN, ACTION_MAX, name="pd_targets")

    def observation_spec(self, physics: Physics) -> collections.OrderedDict:
        obs = collections.OrderedDict(state=specs.Array((STATE_SIZE,), np.float64, name="state"))
        if self.extra_observations:
            obs["clip_time"] = specs.Array((1,), np.float64, name="clip_time")
            obs["root_assist"] = specs.Array((6,), np.float64, name="root_assist")
        return obs

    def get_observation(self, physics: Physics) -> collections.OrderedDict:
        t = self.clip_time(physics)
        state = np.zeros(STATE_SIZE) if self.diverged else physics.deepmimic_state(t / self.clip.cycle_time % 1.0)
        return self._observation(state, t)

    def _observation(self, state: np.ndarray, t: float) -> collections.OrderedDict:
        obs = collections.OrderedDict((("state", state),))  # faster than state=state (docs/code-notes.md#tasks)
        if self.extra_observations:
            obs["clip_time"] = np.array([t])
            obs["root_assist"] = self._assist_step_wrench.copy()
        return obs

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
          root_assist: RootAssist | dict | bool | None = None, extra_observations: bool = False,
          start_time: float | None = None, environment_kwargs: dict | None = None) -> ImitationEnvironment:
    physics = Physics.from_scene(timestep=physics_timestep)
    task = Imitation(clip_name, physics, random=random, rsi=rsi, fall_contact_bodies=fall_contact_bodies,
                     root_assist=root_assist, extra_observations=extra_observations, start_time=start_time)
    kwargs = dict(environment_kwargs or {})
    kwargs.setdefault("time_limit", time_limit)
    kwargs.setdefault("control_timestep", CONTROL_TIMESTEP)
    return ImitationEnvironment(physics, task, **kwargs)


for _name in available_clips():
    _factory = functools.partial(_make, _name)
    _factory.__name__ = _name
    SUITE.add("imitation")(_factory)

ALL_TASKS: tuple[str, ...] = tuple(SUITE.keys())


def load(task_name: str, task_kwargs: dict | None = None, environment_kwargs: dict | None = None
         ) -> control.Environment:
    """A dm_control Environment imitating one clip: a suite task (``ALL_TASKS``, pybullet_data's clips) or a path
    to a DeepMimic-format motion file (a clip of your own, or one retimed; its fall contacts are DeepMimic's for a
    clip of the file's stem, else the default).

    ``task_kwargs``: ``random`` (seed or RandomState), ``rsi`` (reference state initialisation, default on),
    ``physics_timestep`` (seconds, default 1/240), ``fall_contact_bodies`` (DeepMimic link ids; default: the
    clip's DeepMimic arguments file, else every link but the ankles), ``root_assist`` (``True``, a dict of
    :class:`~mjhumanoid.root_assist.RootAssist` gains, or a RootAssist; default off), ``extra_observations``
    (add ``"clip_time"`` and ``"root_assist"`` to the observation; default off), ``start_time`` (clip time in s
    to start every episode at, overriding RSI; default none). ``environment_kwargs``: ``time_limit``
    (seconds, default 20) and anything else ``control.Environment`` takes.
    """
    if task_name in SUITE:
        return SUITE[task_name](**(task_kwargs or {}), environment_kwargs=environment_kwargs)
    if not is_motion_path(task_name):
        raise ValueError(f"unknown task {task_name!r}; available: {', '.join(ALL_TASKS)}, or a motion file's path")
    return _make(str(clip_path(task_name)), **(task_kwargs or {}), environment_kwargs=environment_kwargs)
