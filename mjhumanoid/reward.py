"""DeepMimic's imitation reward (``cSceneImitate::CalcRewardImitate``), as pybullet's ``getReward`` computes it.

r = 0.5/0.9 exp(-2 E_pose) + 0.05/0.9 exp(-0.1 E_vel) + 0.15/0.9 exp(-40 E_end) + 0.2/0.9 exp(-5 E_root), with
the errors between the simulated character and the clip's kinematic pose at the same time:

* E_pose: DiffWeight-weighted squared joint angle differences (root orientation included);
* E_vel: the same for joint velocities (root angular velocity in the world frame);
* E_end: mean squared distance of the end effectors' (ankles, wrists) centres of mass;
* E_root: |dp|^2 + 0.1 droot^2 + 0.01 |dv|^2 + 0.001 |dw|^2 for the root.

One deliberate difference: pybullet takes the root orientation error from ``getAxisAngleFromQuaternion`` of an
unsigned quaternion product, which reports 2*pi - theta when that product has w < 0; DeepMimic (and this module)
uses the rotation angle theta in [0, pi].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import mujoco
import numba
import numpy as np
from numba.experimental import structref

from mjhumanoid import mujoco_c as mjc
from mjhumanoid.compiled_record import PicklesWithoutRecords, compiled_record
from mjhumanoid.physics import Physics

__all__ = ["ImitationReward", "RewardTerms", "reward_terms_kernel"]

POSE_W, VEL_W, END_EFF_W, ROOT_W = 0.5, 0.05, 0.15, 0.2  # DeepMimic's published code, before normalising
POSE_SCALE, VEL_SCALE, END_EFF_SCALE, ROOT_SCALE = 2.0, 0.1, 40.0, 5.0


@dataclass(frozen=True)
class RewardTerms:
    """The reward and its parts, for logging."""

    reward: float
    pose: float
    velocity: float
    end_effector: float
    root: float


@numba.njit(cache=True)
def _rotation_angle(qa, a, qb, b):  # pragma: no cover - compiled
    """Rotation angle between unit quaternions qa[a:a+4] and qb[b:b+4]: 2 acos |<qa, qb>|, in [0, pi]."""
    dot = abs(qa[a] * qb[b] + qa[a + 1] * qb[b + 1] + qa[a + 2] * qb[b + 2] + qa[a + 3] * qb[b + 3])
    return 2.0 * math.acos(min(1.0, dot))


class _RewardRecord(structref.StructRefProxy):
    """Index tables and weights of the reward, for :func:`reward_terms_kernel`."""


_REWARD_FIELDS = ("root_body", "ends", "ball_qadr", "ball_dadr", "ball_w", "hinge_qadr", "hinge_dadr", "hinge_w",
                  "root_w")
compiled_record(_RewardRecord, _REWARD_FIELDS)


@numba.njit(cache=True)
def _new_reward_record(*fields):  # pragma: no cover - compiled
    return _RewardRecord(*fields)


@numba.njit(cache=True)
def reward_terms_kernel(sim, ref, weights, rq, rv):  # pragma: no cover - compiled
    """(reward, pose, velocity, end-effector, root terms) of the simulated state ``sim`` against the reference
    pose ``rq`` / velocity ``rv`` (``sim``, ``ref``: DataViews; ``weights``: a _RewardRecord).

    The reference pose is first put through MuJoCo's kinematics on the ``ref`` data."""
    q, v, xmat, xipos, xpos = sim.qpos, sim.qvel, sim.xmat, sim.xipos, sim.xpos
    rxmat, rxipos, rxpos = ref.xmat, ref.xipos, ref.xpos
    rb, ends, root_w = weights.root_body, weights.ends, weights.root_w
    ball_qadr, ball_dadr, ball_w = weights.ball_qadr, weights.ball_dadr, weights.ball_w
    hinge_qadr, hinge_dadr, hinge_w = weights.hinge_qadr, weights.hinge_dadr, weights.hinge_w
    ref.qpos[:] = rq
    mjc.mj_kinematics(ref.model, ref.data)
    root_rot_err = _rotation_angle(q, 3, rq, 3) ** 2
    # Free-joint angular velocity is body-frame in MuJoCo: rotate both to the world frame.
    root_ang_vel_err = 0.0
    for i in range(3):
        sim_w = xmat[rb, 3 * i] * v[3] + xmat[rb, 3 * i + 1] * v[4] + xmat[rb, 3 * i + 2] * v[5]
        ref_w = rxmat[rb, 3 * i] * rv[3] + rxmat[rb, 3 * i + 1] * rv[4] + rxmat[rb, 3 * i + 2] * rv[5]
        root_ang_vel_err += (sim_w - ref_w) ** 2
    pose_err = root_w * root_rot_err
    vel_err = root_w * root_ang_vel_err
    for j in range(ball_qadr.shape[0]):
        pose_err += ball_w[j] * _rotation_angle(q, ball_qadr[j], rq, ball_qadr[j]) ** 2
        d = ball_dadr[j]
        vel_err += ball_w[j] * ((v[d] - rv[d]) ** 2 + (v[d + 1] - rv[d + 1]) ** 2 + (v[d + 2] - rv[d + 2]) ** 2)
    for j in range(hinge_qadr.shape[0]):
        pose_err += hinge_w[j] * (q[hinge_qadr[j]] - rq[hinge_qadr[j]]) ** 2
        vel_err += hinge_w[j] * (v[hinge_dadr[j]] - rv[hinge_dadr[j]]) ** 2
    end_err = 0.0
    for b in ends:
        end_err += (xipos[b, 0] - rxipos[b, 0]) ** 2 + (xipos[b, 1] - rxipos[b, 1]) ** 2 \
            + (xipos[b, 2] - rxipos[b, 2]) ** 2
    end_err /= ends.shape[0]
    root_pos_err = (xpos[rb, 0] - rxpos[rb, 0]) ** 2 + (xpos[rb, 1] - rxpos[rb, 1]) ** 2 \
        + (xpos[rb, 2] - rxpos[rb, 2]) ** 2
    root_vel_err = (v[0] - rv[0]) ** 2 + (v[1] - rv[1]) ** 2 + (v[2] - rv[2]) ** 2
    root_err = root_pos_err + 0.1 * root_rot_err + 0.01 * root_vel_err + 0.001 * root_ang_vel_err

    total = POSE_W + VEL_W + END_EFF_W + ROOT_W
    pose_r = math.exp(-POSE_SCALE * pose_err)
    vel_r = math.exp(-VEL_SCALE * vel_err)
    end_r = math.exp(-END_EFF_SCALE * end_err)
    root_r = math.exp(-ROOT_SCALE * root_err)
    reward = (POSE_W * pose_r + VEL_W * vel_r + END_EFF_W * end_r + ROOT_W * root_r) / total
    return reward, pose_r, vel_r, end_r, root_r


class ImitationReward(PicklesWithoutRecords):
    """Compares a Physics with a clip's kinematic pose; keeps its own MjData for the reference character.

    ``reference_views`` (that MjData's DataViews) and ``kernel_record`` are what :func:`reward_terms_kernel`
    takes besides the simulation's views, for compiled callers."""

    _records = ("reference_views", "kernel_record")

    def __init__(self, physics: Physics) -> None:
        self._reference = mujoco.MjData(physics.model.ptr)  # the clip's pose goes through its kinematics
        L = physics.layout

        def indices(values) -> np.ndarray:
            return np.array(values, dtype=np.int64)

        ball, hinge = L.of_kind("ball"), L.of_kind("hinge")
        self._weights = (
            int(L.body_id[0]), indices(L.body_id[list(L.end_effectors)]), indices([L.qpos_adr[i] for i in ball]),
            indices([L.dof_adr[i] for i in ball]), np.asarray(L.diff_weight[ball], dtype=np.float64),
            indices([L.qpos_adr[i] for i in hinge]), indices([L.dof_adr[i] for i in hinge]),
            np.asarray(L.diff_weight[hinge], dtype=np.float64), float(L.diff_weight[0]))

    @cached_property
    def reference_views(self) -> mjc.DataViews:
        return mjc.data_views(self._reference.model, self._reference)

    @cached_property
    def kernel_record(self) -> _RewardRecord:
        return _new_reward_record(*self._weights)

    def terms(self, physics: Physics, ref_qpos: np.ndarray, ref_qvel: np.ndarray) -> RewardTerms:
        """Reward of the physics state against the reference pose ``ref_qpos`` / velocity ``ref_qvel``."""
        return RewardTerms(*self._kernel(physics, ref_qpos, ref_qvel))

    def __call__(self, physics: Physics, ref_qpos: np.ndarray, ref_qvel: np.ndarray) -> float:
        return self._kernel(physics, ref_qpos, ref_qvel)[0]

    def _kernel(self, physics: Physics, ref_qpos: np.ndarray, ref_qvel: np.ndarray) -> tuple[float, ...]:
        return reward_terms_kernel(physics.kernel_record.views, self.reference_views, self.kernel_record, ref_qpos,
                                   ref_qvel)
