"""DeepMimic's stable PD controller, computed exactly as pybullet's ``STABLE_PD_CONTROL`` computes it.

Per physics step, from the current pose q and velocity v (generalised, the root's six dofs included), with
per-dof gains Kp, Kd (zero on the root) and PD targets q*:

    e   = q* (-) (q (+) h v)                       error of the pose predicted one step ahead (angle-axis
                                                   in the child frame for ball joints, difference for hinges)
    acc = (M + h Kd)^-1 (Kp e - Kd v - C)          the whole body's acceleration under that PD, ignoring
                                                   contacts (M: mass matrix, C: gravity and Coriolis)
    tau = clip(Kp e - Kd (v + h acc), -TorqueLim, TorqueLim)

(DeepMimic's ``cImpPDController``, after Tan et al. 2011.) tau is then applied as an ordinary joint torque
through the model's motors (one per actuated dof), whose ``ctrlrange`` is DeepMimic's ``TorqueLim``, so MuJoCo
does the clip.

One detail matters for parity: pybullet's controller builds M and C from DeepMimic's own rigid-body model,
whose capsule inertia (a cylinder plus two half spheres) differs from the inertia Bullet simulates with (the
capsule's bounding box). The controller therefore runs on a copy of the MuJoCo model whose capsule bodies
carry DeepMimic's capsule inertia. With it, one physics update away from the floor matches pybullet to 2e-4
(``tests/test_stable_pd.py``); without it the torques differ by far more (measured: docs/code-notes.md#stable_pd).

The rigid-body quantities come from MuJoCo's own (sparse) routines: ``M + h Kd`` is the controller model's
mass matrix with ``h Kd`` as joint armature. What does not depend on inertia (the kinematics and the com-based
velocities) is copied from the simulation, which has just computed it for the same state. :meth:`StablePD.advance`
runs whole control steps (every physics step's PD, ``mj_step2`` and ``mj_step1``) in one numba kernel that calls
MuJoCo's C functions directly (:mod:`mjhumanoid.mujoco_c`): through the Python bindings the same work cost more
(measured: docs/code-notes.md#stable_pd).
"""

from __future__ import annotations

import copy
import math

import mujoco
import numba
import numpy as np
from numba.experimental import structref

from mjhumanoid import mujoco_c as mjc
from mjhumanoid.compiled_record import compiled_record
from mjhumanoid.layout import Layout

__all__ = ["StablePD", "ControllerRecord", "advance_kernel", "deepmimic_capsule_inertia"]


def deepmimic_capsule_inertia(mass: float, radius: float, length: float) -> tuple[float, float]:
    """Moments (across, along the axis) of a solid capsule: cylinder of ``length`` plus two half spheres.

    DeepMimic's ``cRBDUtil::BuildMomentInertiaCapsule``; the half spheres' moment about the capsule's centre
    uses DeepMimic's own parallel-axis terms.
    """
    r, h = radius, length
    cyl_volume = math.pi * r * r * h
    cap_volume = math.pi * 2.0 / 3.0 * r**3
    density = mass / (cyl_volume + 2.0 * cap_volume)
    cyl_mass, cap_mass = cyl_volume * density, cap_volume * density
    across = cyl_mass * (0.25 * r * r + h * h / 12.0) + 2.0 * cap_mass * (0.4 * r * r + 0.375 * r * h + 0.5 * h * h)
    along = (0.5 * cyl_mass + 0.8 * cap_mass) * r * r
    return across, along


@numba.njit(cache=True, fastmath=False)
def _pd_error_torque(qpos, qvel, ball_qadr, ball_dadr, hinge_qadr, hinge_dadr, target_quat, target_angle,
                     kp, kd, bias, h, kp_err, rhs):  # pragma: no cover - compiled
    """kp_err = Kp e (per dof) and rhs = Kp e - Kd v - C."""
    kp_err[:] = 0.0
    for j in range(ball_qadr.shape[0]):
        a, d = ball_qadr[j], ball_dadr[j]
        qw, qx, qy, qz = qpos[a], qpos[a + 1], qpos[a + 2], qpos[a + 3]
        # q_inc = q * exp(h w): the pose one step ahead (w is the child-frame angular velocity).
        wx, wy, wz = h * qvel[d], h * qvel[d + 1], h * qvel[d + 2]
        angle = math.sqrt(wx * wx + wy * wy + wz * wz)
        c = math.cos(0.5 * angle)
        s = 0.5 - angle * angle / 48.0 if angle < 1e-6 else math.sin(0.5 * angle) / angle
        ew, ex, ey, ez = c, s * wx, s * wy, s * wz
        iw = qw * ew - qx * ex - qy * ey - qz * ez
        ix = qw * ex + qx * ew + qy * ez - qz * ey
        iy = qw * ey - qx * ez + qy * ew + qz * ex
        iz = qw * ez + qx * ey - qy * ex + qz * ew
        # rel = conj(q_inc) * q_target, on the w >= 0 hemisphere; e = its rotation vector.
        tw, tx, ty, tz = target_quat[j, 0], target_quat[j, 1], target_quat[j, 2], target_quat[j, 3]
        rw = iw * tw + ix * tx + iy * ty + iz * tz
        rx = iw * tx - ix * tw - iy * tz + iz * ty
        ry = iw * ty + ix * tz - iy * tw - iz * tx
        rz = iw * tz - ix * ty + iy * tx - iz * tw
        if rw < 0.0:
            rw, rx, ry, rz = -rw, -rx, -ry, -rz
        norm = math.sqrt(rx * rx + ry * ry + rz * rz)
        scale = 2.0 / rw if norm < 1e-12 else 2.0 * math.atan2(norm, rw) / norm
        kp_err[d] = kp[d] * scale * rx
        kp_err[d + 1] = kp[d + 1] * scale * ry
        kp_err[d + 2] = kp[d + 2] * scale * rz
    for j in range(hinge_qadr.shape[0]):
        a, d = hinge_qadr[j], hinge_dadr[j]
        kp_err[d] = kp[d] * (target_angle[j] - (qpos[a] + h * qvel[d]))
    for i in range(qvel.shape[0]):
        rhs[i] = kp_err[i] - kd[i] * qvel[i] - bias[i]


@numba.njit(cache=True, fastmath=False)
def _pd_torque(kp_err, kd, qvel, acc, h, motor_dof, ctrl):  # pragma: no cover - compiled
    """ctrl = Kp e - Kd (v + h acc) for each motor's dof."""
    for i in range(ctrl.shape[0]):
        d = motor_dof[i]
        ctrl[i] = kp_err[d] - kd[d] * (qvel[d] + h * acc[d])


#: mjData fields the controller takes from the simulation instead of recomputing them: the state, the kinematics
#: (mj_kinematics) and the com-based velocities (mj_comVel), none of which depends on the inertia.
_SHARED_FIELDS = ("qpos", "qvel", "xpos", "xquat", "xmat", "xipos", "ximat", "xanchor", "xaxis", "cvel", "cdof_dot")


class ControllerRecord(structref.StructRefProxy):
    """The simulation's DataViews (``sim``), the controller's model and data addresses, index tables, gains,
    targets and scratch, for :func:`advance_kernel`."""


_CONTROLLER_FIELDS = ("sim", "controller", "cdata", "shared", "ball_qadr", "ball_dadr", "hinge_qadr", "hinge_dadr",
                      "target_quat", "target_angle", "kp", "kd", "h", "motor_dof", "bias", "kp_err", "rhs", "acc")
compiled_record(ControllerRecord, _CONTROLLER_FIELDS)


@numba.njit(cache=True)
def _new_controller_record(*fields):  # pragma: no cover - compiled
    return ControllerRecord(*fields)


@numba.njit(cache=True)
def advance_kernel(nstep, pd):  # pragma: no cover - compiled
    """``nstep`` x (stable-PD torques into ctrl, mj_step2, mj_step1) on the simulation ``pd.sim``; see
    StablePD.advance. ``pd.shared``: rows (controller address, simulation address, count) of the fields copied
    every step. The record's fields are read once, before the loop: each read of an array field costs a
    reference count, a sizeable share of the PD error term's time (measured: docs/code-notes.md#stable_pd)."""
    sim, shared, controller, cdata, h = pd.sim, pd.shared, pd.controller, pd.cdata, pd.h
    model, data, qpos, qvel, ctrl = sim.model, sim.data, sim.qpos, sim.qvel, sim.ctrl
    ball_qadr, ball_dadr, hinge_qadr, hinge_dadr = pd.ball_qadr, pd.ball_dadr, pd.hinge_qadr, pd.hinge_dadr
    target_quat, target_angle, kp, kd, motor_dof = pd.target_quat, pd.target_angle, pd.kp, pd.kd, pd.motor_dof
    bias, kp_err, rhs, acc = pd.bias, pd.kp_err, pd.rhs, pd.acc
    for _ in range(nstep):
        for k in range(shared.shape[0]):
            mjc.mju_copy(shared[k, 0], shared[k, 1], shared[k, 2])
        mjc.mj_comPos(controller, cdata)
        mjc.mj_crb(controller, cdata)  # M + armature (= h Kd)
        mjc.mj_factorM(controller, cdata)
        mjc.mj_rne(controller, cdata, 0, bias.ctypes.data)  # C: gravity, Coriolis and centrifugal forces
        _pd_error_torque(qpos, qvel, ball_qadr, ball_dadr, hinge_qadr, hinge_dadr, target_quat, target_angle,
                         kp, kd, bias, h, kp_err, rhs)
        mjc.mj_solveM(controller, cdata, acc.ctypes.data, rhs.ctypes.data, 1)
        _pd_torque(kp_err, kd, qvel, acc, h, motor_dof, ctrl)
        mjc.mj_step2(model, data)
        mjc.mj_step1(model, data)


def _motor_dofs(model: mujoco.MjModel) -> np.ndarray:
    """The dof each motor drives: its joint's dof, plus the gear axis for ball joints."""
    joints = model.actuator_trnid[:, 0]
    dofs = model.jnt_dofadr[joints].copy()
    ball = model.jnt_type[joints] == int(mujoco.mjtJoint.mjJNT_BALL)
    dofs[ball] += np.argmax(np.abs(model.actuator_gear[ball, :3]), axis=1)
    return dofs


class StablePD:
    """Steps a simulation under DeepMimic's stable PD toward ``target_quat`` / ``target_angle``: each physics
    step's torques go to ``data.ctrl`` (see the module doc)."""

    def __init__(self, model: mujoco.MjModel, layout: Layout) -> None:
        self._model = model
        ball, hinge = layout.of_kind("ball"), layout.of_kind("hinge")
        self._ball_qadr = np.array([layout.qpos_adr[i] for i in ball], dtype=np.int64)
        self._ball_dadr = np.array([layout.dof_adr[i] for i in ball], dtype=np.int64)
        self._hinge_qadr = np.array([layout.qpos_adr[i] for i in hinge], dtype=np.int64)
        self._hinge_dadr = np.array([layout.dof_adr[i] for i in hinge], dtype=np.int64)
        self._kp = np.zeros(model.nv)
        self._kd = np.zeros(model.nv)
        for i in layout.actuated:
            dofs = layout.qvel_index(int(i))
            self._kp[dofs], self._kd[dofs] = layout.kp[i], layout.kd[i]
        self._motor_dof = _motor_dofs(model)
        if not np.array_equal(np.sort(self._motor_dof), np.arange(6, model.nv)):  # the free root's 6 are unactuated
            raise ValueError(f"expected one motor per actuated dof (dofs 6-{model.nv - 1}), got {self._motor_dof}")
        self._target_quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(ball), 1))
        self._target_angle = np.zeros(len(hinge))
        self._controller = self._controller_model(model)
        self._cdata = mujoco.MjData(self._controller)
        self._bias, self._kp_err, self._rhs, self._acc = (np.zeros(model.nv) for _ in range(4))  # scratch
        self._bound: tuple[mjc.DataViews, float, ControllerRecord] | None = None  # (sim, timestep, record)

    @property
    def target_quat(self) -> np.ndarray:
        """(ball joints, 4) target rotation of each ball joint (w, x, y, z); write into it in place."""
        return self._target_quat

    @property
    def target_angle(self) -> np.ndarray:
        """(hinge joints,) target angle of each hinge; write into it in place."""
        return self._target_angle

    def _controller_model(self, model: mujoco.MjModel) -> mujoco.MjModel:
        """A copy of the model with DeepMimic's capsule inertias, used only to compute M + h Kd and C."""
        controller = copy.deepcopy(model)
        for g in range(model.ngeom):
            if model.geom_type[g] == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
                b = model.geom_bodyid[g]
                radius, half_length = model.geom_size[g][:2]
                across, along = deepmimic_capsule_inertia(model.body_mass[b], radius, 2.0 * half_length)
                controller.body_inertia[b] = (across, across, along)  # the converter puts the axis on z
        return controller

    def _shared_fields(self, data: mujoco.MjData) -> np.ndarray:
        """(controller address, ``data`` address, count) of each of ``_SHARED_FIELDS``."""
        rows = []
        for name in _SHARED_FIELDS:
            src, dst = getattr(data, name), getattr(self._cdata, name)
            rows.append((dst.ctypes.data, src.ctypes.data, src.size))
        return np.array(rows, dtype=np.uint64)

    def _bind(self, sim: mjc.DataViews) -> None:
        """Build the compiled record for stepping ``sim``, with the armature at h Kd for the current timestep."""
        if sim.mj_model is not self._model:
            raise ValueError("the simulation's views are of another model than this controller's")
        h = float(self._model.opt.timestep)
        self._controller.dof_armature[:] = h * self._kd
        self._controller.opt.gravity[:] = self._model.opt.gravity
        record = _new_controller_record(
            sim, mjc.model_address(self._controller), mjc.data_address(self._cdata), self._shared_fields(sim.mj_data),
            self._ball_qadr, self._ball_dadr, self._hinge_qadr, self._hinge_dadr, self._target_quat,
            self._target_angle, self._kp, self._kd, h, self._motor_dof, self._bias, self._kp_err, self._rhs,
            self._acc)
        self._bound = (sim, h, record)

    def advance(self, sim: mjc.DataViews, nstep: int = 1) -> None:
        """Advance the simulation ``sim`` (:func:`~mjhumanoid.mujoco_c.data_views` of an ``mjData`` of the model
        given at construction) ``nstep`` physics steps under stable PD.

        Each step computes the torques from its own pose and velocity and writes them to ``ctrl``, then
        integrates (``mj_step2``) and computes the next step's positions, velocities and contacts (``mj_step1``),
        so the data must come in forwarded and leaves forwarded. One compiled call, no Python per step.
        """
        advance_kernel(int(nstep), self.record_for(sim))

    def record_for(self, sim: mjc.DataViews) -> ControllerRecord:
        """The compiled record that :func:`advance_kernel` steps ``sim`` with (rebuilt for another simulation or
        a changed timestep)."""
        bound = self._bound
        if bound is None or bound[0] is not sim or bound[1] != self._model.opt.timestep:
            self._bind(sim)
            bound = self._bound
        return bound[2]
