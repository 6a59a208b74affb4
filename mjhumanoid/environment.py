"""dm_control's ``control.Environment`` with the task's per-step work after the physics done in one compiled call.

dm_control's ``step`` calls the task's ``after_step``, ``get_reward``, ``get_observation`` and
``get_termination`` one by one; for the imitation task they are the fall and divergence checks, the clip's
reference, the reward and DeepMimic's state, five compiled kernels with Python in between, which cost about a
tenth of a control step. :class:`ImitationEnvironment` asks the task for all four at once
(``Imitation.step_outcome``) and is otherwise dm_control's environment: same reset, specs, time limit and
TimeSteps, bit for bit (``tests/test_tasks.py``).
"""

from __future__ import annotations

import dm_env
from dm_control.rl import control

__all__ = ["ImitationEnvironment"]


class ImitationEnvironment(control.Environment):
    """A ``control.Environment`` whose task has ``step_outcome(physics) -> (reward, observation, termination)``,
    the results of ``after_step`` then ``get_reward``, ``get_observation`` and ``get_termination``."""

    def step(self, action) -> dm_env.TimeStep:
        """``control.Environment.step``, with the task's four calls after the physics made as one."""
        if self._reset_next_step:
            return self.reset()
        self._task.before_step(action, self._physics)
        self._physics.step(self._n_sub_steps)
        reward, observation, termination = self._task.step_outcome(self._physics)
        if self._flat_observation:
            observation = control.flatten_observation(observation)
        self._step_count += 1
        discount = 1.0 if self._step_count >= self._step_limit else termination
        if discount is not None:
            self._reset_next_step = True
            return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, observation)
        return dm_env.TimeStep(dm_env.StepType.MID, reward, 1.0, observation)
