"""The imitation task's control step, compiled: the one stepping path of the dm_control env and the vector env.

A control step is DeepMimic's action as PD targets, ``nstep`` stable-PD physics steps (each after the root
assist's wrench, where the task has it on: :mod:`mjhumanoid.root_assist`), then the step's outcome: the fall and
divergence checks, the clip's reference at the new time, the imitation reward and DeepMimic's state.
:func:`control_step_kernel` runs all of it for one humanoid in one compiled call;
:func:`batch_control_step_kernel` runs it for N humanoids, each its own mjData, in one call.
:class:`~mjhumanoid.environment.ImitationEnvironment` (through ``Imitation.control_step``) calls the first,
:class:`~mjhumanoid.vector.VectorImitation` the second, so both step through the same code, bit for bit.

The kernels they compose live with the quantities they compute: PD targets and physics
(:func:`mjhumanoid.physics.act_kernel`, over :func:`mjhumanoid.stable_pd.advance_kernel`), state, fall and
divergence checks (:mod:`mjhumanoid.physics`), the clip's reference (:func:`mjhumanoid.motion.reference_at`), the
reward (:func:`mjhumanoid.reward.reward_terms_kernel`). :mod:`mjhumanoid.kernel_cache` clears numba's cache when
any module of the package that compiles a kernel changes.
"""

from __future__ import annotations

import math

import numba
from numba.experimental import structref

from mjhumanoid.compiled_record import compiled_record
from mjhumanoid.motion import reference_at
from mjhumanoid.physics import (
    act_kernel,
    deepmimic_state_kernel,
    diverged_kernel,
    fall_contact_kernel,
    set_targets_kernel,
)
from mjhumanoid.reward import reward_terms_kernel
from mjhumanoid.root_assist import STEP_SUBSTEPS, root_assist_kernel
from mjhumanoid.stable_pd import advance_kernel

__all__ = ["StepRecord", "new_step_record", "control_step_kernel", "batch_control_step_kernel", "outcome_kernel",
           "assist_kernel"]


class StepRecord(structref.StructRefProxy):
    """What a control step reads: the PhysicsRecord, the action's record (``Physics.act_record``), the clip's
    tables, the reward's reference views and record, scratch for the clip's reference pose and velocity, and the
    root assist's AssistRecord."""


compiled_record(StepRecord, ("physics", "act", "clip", "ref", "reward", "ref_qpos", "ref_qvel", "assist"))


@numba.njit(cache=True)
def new_step_record(*fields):  # pragma: no cover - compiled
    return StepRecord(*fields)


@numba.njit(cache=True)
def outcome_kernel(rec, start_time, state):  # pragma: no cover - compiled
    """(diverged, fallen, reward) of the current physics state at clip time ``start_time`` + the simulation
    time, DeepMimic's state into ``state`` (zeros once diverged, and the reward 0)."""
    physics = rec.physics
    t = start_time + physics.sim.time[0]
    fallen = fall_contact_kernel(physics)
    if diverged_kernel(physics):
        state[:] = 0.0
        return True, fallen, 0.0
    reference_at(rec.clip, t, rec.ref_qpos, rec.ref_qvel)
    reward = reward_terms_kernel(physics.sim, rec.ref, rec.reward, rec.ref_qpos, rec.ref_qvel)[0]
    deepmimic_state_kernel(t / rec.clip.cycle_time % 1.0, physics, state)
    return False, fallen, reward


@numba.njit(cache=True)
def assist_kernel(rec, start_time):  # pragma: no cover - compiled
    """The root assist's wrench for the coming physics step, toward the clip's root one physics step ahead of
    clip time ``start_time`` + the simulation time, into the mjData's ``xfrc_applied``."""
    sim = rec.physics.sim
    reference_at(rec.clip, (start_time + sim.time[0]) + rec.assist.timestep, rec.ref_qpos, rec.ref_qvel)
    root_assist_kernel(rec.assist, sim.qpos, sim.qvel, rec.ref_qpos, rec.ref_qvel)


@numba.njit(cache=True)
def _assisted_act_kernel(action, nstep, rec, start_time):  # pragma: no cover - compiled
    """:func:`mjhumanoid.physics.act_kernel` with the root assist before every physics step; the control step's
    mean wrench left in ``rec.assist.step_wrench``."""
    act, assist = rec.act, rec.assist
    if not set_targets_kernel(action, act):
        return False
    step_wrench = assist.step_wrench
    step_wrench[:] = 0.0
    assist.totals[STEP_SUBSTEPS] = 0.0
    for _ in range(nstep):
        assist_kernel(rec, start_time)
        advance_kernel(1, act.pd)
    if nstep > 0:
        for k in range(6):
            step_wrench[k] /= assist.totals[STEP_SUBSTEPS]
    return True


@numba.njit(cache=True)
def control_step_kernel(action, nstep, rec, start_time, state):  # pragma: no cover - compiled
    """One control step: (action valid, diverged, fallen, reward); an action that is not finite does nothing."""
    if rec.assist.on[0]:
        acted = _assisted_act_kernel(action, nstep, rec, start_time)
    else:
        acted = act_kernel(action, nstep, rec.act)
    if not acted:
        return False, False, False, 0.0
    diverged, fallen, reward = outcome_kernel(rec, start_time, state)
    return True, diverged, fallen, reward


@numba.njit(cache=True)
def batch_control_step_kernel(actions, nstep, records, start_time, state, clip_time, reward, diverged, fallen,
                              root_assist):  # pragma: no cover - compiled
    """:func:`control_step_kernel` for every row: ``actions`` (N, 36), ``records`` a typed list of N StepRecords,
    ``start_time`` (N,) each episode's clip start; writes ``state`` (N, 197), ``clip_time``, ``reward``,
    ``diverged`` and ``fallen`` (N,), and ``root_assist`` (N, 6), the control step's mean assist wrench (rows of
    envs without the assist untouched). Returns -1, or the first row whose action is not finite (nothing
    stepped)."""
    for i in range(actions.shape[0]):
        for x in actions[i]:
            if not math.isfinite(x):
                return i
    for i in range(actions.shape[0]):
        rec = records[i]
        _, diverged[i], fallen[i], reward[i] = control_step_kernel(actions[i], nstep, rec, start_time[i], state[i])
        clip_time[i] = start_time[i] + rec.physics.sim.time[0]
        if rec.assist.on[0]:
            root_assist[i] = rec.assist.step_wrench
    return -1

