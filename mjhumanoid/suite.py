"""The humanoid3d imitation tasks as a dm_control suite: ``suite.load(domain_name, task_name, ...)``.

One domain, ``"humanoid3d"`` (DeepMimic's character), one task per clip of ``pybullet_data``. The same
conventions as ``dm_control.suite``: ``ALL_TASKS`` and the tags are tuples of ``(domain, task)`` pairs, an unknown
name is a ``ValueError``, and ``visualize_reward`` colours the character by its reward.

>>> from mjhumanoid import suite
>>> env = suite.load("humanoid3d", "backflip", task_kwargs={"random": 0})
>>> ("humanoid3d", "backflip") in suite.BENCHMARKING
True
"""

from __future__ import annotations

from mjhumanoid import tasks
from mjhumanoid.environment import ImitationEnvironment
from mjhumanoid.experts.zoo import SKILLS, finetuned_skills

__all__ = ["DOMAIN", "ALL_TASKS", "BENCHMARKING", "EXTRA", "TASKS_BY_DOMAIN", "load"]

DOMAIN = "humanoid3d"
#: Every (domain, task) pair, in ``mjhumanoid.ALL_TASKS`` order.
ALL_TASKS: tuple[tuple[str, str], ...] = tuple((DOMAIN, name) for name in tasks.ALL_TASKS)
#: The tasks with a shipped expert policy (DeepMimic's pre-trained ones and those fine-tuned here).
BENCHMARKING: tuple[tuple[str, str], ...] = tuple(
    (DOMAIN, name) for name in tasks.ALL_TASKS if name in {*SKILLS, *finetuned_skills()})
#: The other tasks: clips only the tracking expert plays so far.
EXTRA: tuple[tuple[str, str], ...] = tuple(pair for pair in ALL_TASKS if pair not in BENCHMARKING)
TASKS_BY_DOMAIN: dict[str, tuple[str, ...]] = {DOMAIN: tasks.ALL_TASKS}


def load(domain_name: str, task_name: str, task_kwargs: dict | None = None, environment_kwargs: dict | None = None,
         visualize_reward: bool = False) -> ImitationEnvironment:
    """A dm_control Environment, as ``dm_control.suite.load`` gives one (see :func:`mjhumanoid.load` for the
    ``task_kwargs`` and ``environment_kwargs`` it takes)."""
    if domain_name != DOMAIN:
        raise ValueError(f"unknown domain {domain_name!r}; mjhumanoid has one: {DOMAIN!r}")
    env = tasks.load(task_name, task_kwargs, environment_kwargs)
    env.task.visualize_reward = visualize_reward
    return env
