"""dm_control's ``control.Environment`` with each control step in one compiled call instead of seven.

dm_control's ``step`` calls the task's ``before_step``, the physics' ``step``, then the task's ``after_step``,
``get_reward``, ``get_observation`` and ``get_termination`` one by one. For the imitation task these are the PD
targets, the stable-PD physics, the fall and divergence checks, the clip's reference, the reward and DeepMimic's
state: compiled kernels with Python in between, and every call from Python has its own overhead (measured:
docs/code-notes.md#environment). :class:`ImitationEnvironment` hands the whole step to ``Imitation.control_step``, the
compiled control step of :mod:`mjhumanoid.control_step` that the vector env runs too, and is otherwise
dm_control's environment: same reset, specs, time limit and TimeSteps, bit for bit (``tests/test_tasks.py``).
The task's root assist runs inside that call too. With a root-wrench hook of the caller's own on the physics
(Python before every physics step), or for a task subclass that overrides any of the hooks, it steps as
dm_control does.
"""

from __future__ import annotations

import dm_env
import numpy as np
from dm_control.rl import control

from mjhumanoid.reward_colour import colour_by_reward

__all__ = ["ImitationEnvironment"]


class ImitationEnvironment(control.Environment):
    """A ``control.Environment`` for a task with ``control_step(action, physics, nstep) -> (reward, observation,
    termination)`` (``before_step``, ``physics.step(nstep)``, ``after_step``, then the results of ``get_reward``,
    ``get_observation`` and ``get_termination``), ``fuses_its_hooks()`` (whether that stands for the task's
    hooks) and ``fuses_physics_hooks(physics)`` (and for the physics'). Relies on ``control.Environment``'s
    private step counters, as of dm-control 1.0.52."""

    def __init__(self, physics, task, **kwargs) -> None:
        super().__init__(physics, task, **kwargs)
        self._fused = task.fuses_its_hooks()

    def reset(self) -> dm_env.TimeStep:
        """``control.Environment.reset``; with the task's ``visualize_reward`` on, the character's own colours."""
        time_step = super().reset()
        if self._task.visualize_reward:
            colour_by_reward(self._physics, 0.0)
        return time_step

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        """``control.Environment.step``, with the task's hooks and the physics made one ``control_step``."""
        if not (self._fused and self._task.fuses_physics_hooks(self._physics)):
            time_step = super().step(action)
            if self._task.visualize_reward and time_step.reward is not None:
                colour_by_reward(self._physics, time_step.reward)
            return time_step
        if self._reset_next_step:
            return self.reset()
        reward, observation, termination = self._task.control_step(action, self._physics, self._n_sub_steps)
        if self._task.visualize_reward:
            colour_by_reward(self._physics, reward)
        if self._flat_observation:
            observation = control.flatten_observation(observation)
        self._step_count += 1
        discount = 1.0 if self._step_count >= self._step_limit else termination
        if discount is not None:
            self._reset_next_step = True
            return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, observation)
        return dm_env.TimeStep(dm_env.StepType.MID, reward, 1.0, observation)
