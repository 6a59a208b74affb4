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

import mujoco
import numpy as np

from mjhumanoid.physics import Physics

__all__ = ["ImitationReward", "RewardTerms"]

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


class ImitationReward:
    """Compares a Physics with a clip's kinematic pose; keeps its own MjData for the reference character."""

    def __init__(self, physics: Physics) -> None:
        self._model = physics.model.ptr
        self._ref = mujoco.MjData(self._model)
        L = physics.layout
        self._ball_v = np.concatenate([L.qvel_index(int(i)) for i in L.of_kind("ball")])
        self._ball_w = L.diff_weight[L.of_kind("ball")]
        self._hinge = np.array([L.qpos_adr[i] for i in L.of_kind("hinge")])
        self._hinge_v = np.array([L.dof_adr[i] for i in L.of_kind("hinge")])
        self._hinge_w = L.diff_weight[L.of_kind("hinge")]
        self._root_w = L.diff_weight[0]
        self._ends = L.body_id[list(L.end_effectors)]
        self._root_body = L.body_id[0]
        self._ball_qpos = np.stack([L.qpos_index(int(i)) for i in L.of_kind("ball")])

    def terms(self, physics: Physics, ref_qpos: np.ndarray, ref_qvel: np.ndarray) -> RewardTerms:
        """Reward of the physics state against the reference pose ``ref_qpos`` / velocity ``ref_qvel``."""
        q, v, data, ref = physics.data.qpos, physics.data.qvel, physics.data, self._ref
        ref.qpos[:] = ref_qpos
        mujoco.mj_kinematics(self._model, ref)
        rb = self._root_body

        # Rotation angle between two unit quaternions: 2 acos |<a, b>|, in [0, pi].
        root_rot_err = (2.0 * math.acos(min(1.0, abs(float(q[3:7] @ ref_qpos[3:7]))))) ** 2
        sim_w = data.xmat[rb].reshape(3, 3) @ v[3:6]  # free-joint angular velocity is body-frame in MuJoCo
        ref_w = ref.xmat[rb].reshape(3, 3) @ ref_qvel[3:6]
        root_ang_vel_err = float(np.sum((sim_w - ref_w) ** 2))

        dots = np.abs(np.einsum("ij,ij->i", q[self._ball_qpos], ref_qpos[self._ball_qpos]))
        ball_err = (2.0 * np.arccos(np.minimum(dots, 1.0))) ** 2
        hinge_err = (q[self._hinge] - ref_qpos[self._hinge]) ** 2
        pose_err = self._root_w * root_rot_err + self._ball_w @ ball_err + self._hinge_w @ hinge_err

        dv_ball = ((v[self._ball_v] - ref_qvel[self._ball_v]) ** 2).reshape(-1, 3).sum(axis=1)
        dv_hinge = (v[self._hinge_v] - ref_qvel[self._hinge_v]) ** 2
        vel_err = self._root_w * root_ang_vel_err + self._ball_w @ dv_ball + self._hinge_w @ dv_hinge

        ends = data.xipos[self._ends] - ref.xipos[self._ends]
        end_err = float(np.mean(np.sum(ends**2, axis=1)))

        root_pos_err = float(np.sum((data.xpos[rb] - ref.xpos[rb]) ** 2))
        root_vel_err = float(np.sum((v[0:3] - ref_qvel[0:3]) ** 2))
        root_err = root_pos_err + 0.1 * root_rot_err + 0.01 * root_vel_err + 0.001 * root_ang_vel_err

        total = POSE_W + VEL_W + END_EFF_W + ROOT_W
        pose_r = math.exp(-POSE_SCALE * pose_err)
        vel_r = math.exp(-VEL_SCALE * vel_err)
        end_r = math.exp(-END_EFF_SCALE * end_err)
        root_r = math.exp(-ROOT_SCALE * root_err)
        reward = (POSE_W * pose_r + VEL_W * vel_r + END_EFF_W * end_r + ROOT_W * root_r) / total
        return RewardTerms(reward, pose_r, vel_r, end_r, root_r)

    def __call__(self, physics: Physics, ref_qpos: np.ndarray, ref_qvel: np.ndarray) -> float:
        return self.terms(physics, ref_qpos, ref_qvel).reward
