"""dm_control Physics for humanoid3d: DeepMimic's 197-D state, stable-PD targets, fall contacts, divergence."""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cached_property
from pathlib import Path

import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco

from mjhumanoid import quaternion as quat
from mjhumanoid.frames import quat_to_deepmimic, quat_to_mujoco
from mjhumanoid.layout import Layout
from mjhumanoid.stable_pd import StablePD

__all__ = ["Physics", "SCENE_XML", "STATE_SIZE", "ACTION_SIZE"]

SCENE_XML = Path(__file__).resolve().parent / "assets" / "scene.xml"
STATE_SIZE = 197  # phase (1) + root height (1) + 15 links x (pos 3 + quat 4) + 15 links x (lin 3 + ang 3)
ACTION_SIZE = 36  # 8 spherical joints x angle-axis (4) + 4 revolute joints x angle (1)
#: MuJoCo warnings that mean the simulation has blown up.
#: DeepMimic's fall_contact_bodies for humanoid3d: every link but the ankles (5 and 11).
DEFAULT_FALL_CONTACT_BODIES = (0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 12, 13, 14)
_DIVERGENCE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                        mujoco.mjtWarning.mjWARN_BADQVEL)


class Physics(dm_mujoco.Physics):
    """humanoid3d physics with DeepMimic's conventions. Arrays are in DeepMimic joint order.

    ``root_wrench``, when set, is called before every physics step and its (6,) result (world force, torque)
    is applied to the root body: the hook for the optional, labelled root assist of :mod:`mjhumanoid.tasks`.
    """

    root_wrench: Callable[[Physics], np.ndarray] | None = None

    @classmethod
    def from_scene(cls, timestep: float | None = None) -> Physics:
        """Load ``assets/scene.xml``; ``timestep`` overrides the physics step (default 1/240 s)."""
        physics = cls.from_xml_path(str(SCENE_XML))
        if timestep is not None:
            if not timestep > 0:
                raise ValueError(f"timestep must be positive, got {timestep}")
            physics.model.opt.timestep = timestep
        return physics

    @cached_property
    def layout(self) -> Layout:
        return Layout.from_model(self.model.ptr)

    @cached_property
    def _index(self) -> dict[str, np.ndarray]:
        """Flat index arrays for vectorised reads and writes, built once."""
        L = self.layout
        ball, hinge = L.of_kind("ball"), L.of_kind("hinge")
        action = L.action
        floor = self.model.name2id("floor", "geom")
        fall = np.zeros(self.model.nbody, dtype=bool)
        fall[L.body_id[list(DEFAULT_FALL_CONTACT_BODIES)]] = True
        return {
            "ball_qpos": np.stack([L.qpos_index(i) for i in ball]),
            "hinge_qpos": np.array([L.qpos_adr[i] for i in hinge]),
            "ball_action": np.stack([action[int(i)] for i in ball]),
            "hinge_action": np.array([action[int(i)][0] for i in hinge]),
            "floor": np.array(floor),
            "fall_body": fall,
        }

    @cached_property
    def stable_pd(self) -> StablePD:
        """DeepMimic's stable-PD controller; its targets are set by :meth:`set_pd_targets`."""
        return StablePD(self.model.ptr, self.layout)

    # ---- DeepMimic action -> PD targets --------------------------------------------------------------------
    def set_pd_targets(self, action: np.ndarray) -> None:
        """Write DeepMimic's 36-D action (angle-axis per spherical joint, angle per revolute) as PD targets."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_SIZE,):
            raise ValueError(f"action must have shape ({ACTION_SIZE},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action holds non-finite values: {action}")
        ix = self._index
        aa = action[ix["ball_action"]]  # (8, 4): angle, axis x, y, z (DeepMimic frame)
        pd = self.stable_pd
        pd.target_quat[:] = quat_to_mujoco(quat.from_axis_angle(aa[:, 1:], aa[:, 0]))
        pd.target_angle[:] = action[ix["hinge_action"]]

    def pd_targets_as_action(self, qpos: np.ndarray) -> np.ndarray:
        """The 36-D action whose PD targets are the joint positions in a MuJoCo ``qpos`` (e.g. a clip pose)."""
        ix = self._index
        q = quat_to_deepmimic(qpos[ix["ball_qpos"]])
        q = np.where(q[:, :1] < 0, -q, q)
        rotvec = quat.to_rotvec(q)
        theta = np.linalg.norm(rotvec, axis=-1)
        axis = np.where(theta[:, None] > 1e-12, rotvec / np.maximum(theta, 1e-12)[:, None], [1.0, 0.0, 0.0])
        action = np.empty(ACTION_SIZE)
        action[ix["ball_action"]] = np.concatenate([theta[:, None], axis], axis=1)
        action[ix["hinge_action"]] = qpos[ix["hinge_qpos"]]
        return action

    # ---- named quantities, DeepMimic order, world frame (z-up) ------------------------------------------------
    def link_com(self) -> np.ndarray:
        """(15, 3) centre of mass of each link."""
        return self.data.xipos[self.layout.body_id].copy()

    def link_quat(self) -> np.ndarray:
        """(15, 4) orientation of each link frame (w, x, y, z)."""
        return self.data.xquat[self.layout.body_id].copy()

    def link_com_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """(15, 3) linear velocity of each link's centre of mass and (15, 3) angular velocity, world frame."""
        ids = self.layout.body_id
        cvel = self.data.cvel[ids]  # [angular, linear at the tree's subtree com], world orientation
        ref = self.data.subtree_com[self.model.body_rootid[ids]]
        ang = cvel[:, :3]
        lin = cvel[:, 3:] + np.cross(ang, self.data.xipos[ids] - ref)
        return lin, ang.copy()

    def root_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Root joint position and orientation."""
        b = self.layout.body_id[0]
        return self.data.xpos[b].copy(), self.data.xquat[b].copy()

    # ---- DeepMimic's 197-D state ----------------------------------------------------------------------------
    def deepmimic_state(self, phase: float) -> np.ndarray:
        """DeepMimic's state of the current physics state (as ``getState()`` in pybullet's port).

        Phase, root height, then per link the centre of mass relative to the root and the orientation
        (w >= 0), then per link linear and angular velocity; everything in the root's heading frame, y-up.
        This is the hot path of every control step, so it is written with matrices rather than quaternion calls.
        """
        ids = self.layout.body_id
        data = self.data
        root = ids[0]
        root_pos = data.xpos[root]
        xmat = data.xmat[root]
        heading = math.atan2(xmat[3], xmat[0])  # angle of the root's forward (+x) axis about z
        c, s = math.cos(heading), math.sin(heading)
        # Undo the heading (rotate by -heading about z), then change axes z-up -> y-up: (x, y, z) -> (x, z, -y).
        to_local = np.array([[c, s, 0.0], [0.0, 0.0, 1.0], [s, -c, 0.0]])
        com = data.xipos[ids]
        q = data.xquat[ids]
        ch, sh = math.cos(0.5 * heading), -math.sin(0.5 * heading)  # inverse heading quaternion (ch, 0, 0, sh)
        w = ch * q[:, 0] - sh * q[:, 3]
        x = ch * q[:, 1] - sh * q[:, 2]
        y = ch * q[:, 2] + sh * q[:, 1]
        z = ch * q[:, 3] + sh * q[:, 0]
        sign = np.where(w < 0.0, -1.0, 1.0)
        cvel = data.cvel[ids]
        ang = cvel[:, :3]
        lin = cvel[:, 3:] + quat.cross(ang, com - data.subtree_com[self.model.body_rootid[ids]])

        state = np.empty(STATE_SIZE)
        state[0] = phase
        state[1] = root_pos[2]
        pose = state[2:107].reshape(15, 7)
        pose[:, 0:3] = (com - root_pos) @ to_local.T
        pose[:, 3] = sign * w
        pose[:, 4] = sign * x
        pose[:, 5] = sign * z  # y-up quaternion vector part: (x, z, -y)
        pose[:, 6] = -sign * y
        vel = state[107:].reshape(15, 6)
        vel[:, 0:3] = lin @ to_local.T
        vel[:, 3:6] = ang @ to_local.T
        return state

    # ---- contacts and divergence ------------------------------------------------------------------------------
    def set_fall_contact_bodies(self, links: tuple[int, ...]) -> None:
        """DeepMimic link ids whose contact with the floor is a fall."""
        L = self.layout
        if any(not 0 <= i < len(L.names) for i in links):
            raise ValueError(f"fall contact bodies must be link ids in [0, {len(L.names)}), got {links}")
        mask = np.zeros(self.model.nbody, dtype=bool)
        mask[L.body_id[list(links)]] = True
        self._index["fall_body"] = mask

    def fall_contact(self) -> bool:
        """Whether the floor touches a fall-contact link (by default any link but the ankles)."""
        ncon = self.data.ncon
        if ncon == 0:
            return False
        geom = self.data.contact.geom[:ncon]
        floor = self._index["floor"]
        other = np.where(geom[:, 0] == floor, geom[:, 1], np.where(geom[:, 1] == floor, geom[:, 0], -1))
        other = other[other >= 0]
        return bool(self._index["fall_body"][self.model.geom_bodyid[other]].any())

    def diverged(self) -> bool:
        """Whether MuJoCo flagged an unstable simulation or the state holds non-finite numbers."""
        warnings = self.data.warning.number
        return bool(any(warnings[w] > 0 for w in _DIVERGENCE_WARNINGS)) or not (
            np.all(np.isfinite(self.data.qpos)) and np.all(np.isfinite(self.data.qvel))
        )

    def step(self, nstep: int = 1) -> None:
        """Advance ``nstep`` physics steps under stable PD, then refresh positions, velocities and contacts.

        Each step recomputes the PD torques from its own state, as pybullet does every update. Like dm_control's
        ``Physics.step``, the first step relies on the state being forwarded (every step ends with ``mj_step1``;
        resets and :meth:`set_clip_state` forward). Instability is not raised: MuJoCo resets the state and
        records a warning, which ``diverged`` reports.
        """
        m, d = self.model.ptr, self.data.ptr
        pd = self.stable_pd
        root = self.layout.body_id[0]
        for i in range(nstep):
            if i:
                mujoco.mj_step1(m, d)
            if self.root_wrench is not None:
                self.data.xfrc_applied[root] = self.root_wrench(self)
            pd.apply(d)
            mujoco.mj_step2(m, d)
        mujoco.mj_step1(m, d)

    def set_clip_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put the character in a pose and velocity (MuJoCo layout) and recompute derived quantities."""
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        mujoco.mj_forward(self.model.ptr, self.data.ptr)


