"""DeepMimic's 197-D state back to MuJoCo qpos: the inverse of ``Physics.deepmimic_state``, for rendering.

The state holds every link's orientation in the root's heading frame (yaw removed, y-up) and the root's height,
but neither the heading nor the horizontal root position. Joint rotations are recovered from relative link
orientations (``parent^-1 * child``), hinge angles by projecting that rotation onto the hinge axis; the root
gets its height from the state and its heading and xy from the caller. For a sequence, heading and xy can
instead be integrated from the velocities the state carries (``StatePose.trajectory``). Quaternions are
normalised first, so generated (non-unit) states are accepted.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from mjhumanoid import quaternion as quat
from mjhumanoid.frames import quat_to_mujoco, vec_to_mujoco
from mjhumanoid.layout import Layout
from mjhumanoid.physics import STATE_SIZE

__all__ = ["StatePose"]

_POSE = slice(2, 107)  # 15 links x (com relative to the root (3), orientation w, x, y, z (4))
_VEL = slice(107, STATE_SIZE)  # 15 links x (linear (3), angular (3) velocity)
_MIN_QUAT_NORM = 1e-8  # below this a quaternion carries no orientation at all


def _yaw_quat(heading: np.ndarray) -> np.ndarray:
    """Rotation(s) by ``heading`` radians about the world z axis."""
    half = 0.5 * np.asarray(heading, dtype=np.float64)
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


def _twist_angle_z(q: np.ndarray) -> np.ndarray:
    """Angle of the rotation about z closest to ``q`` (the twist of a swing-twist decomposition)."""
    return 2.0 * np.arctan2(q[..., 3], q[..., 0])


class StatePose:
    """Maps DeepMimic states to MuJoCo qpos for one compiled humanoid3d model."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.layout = Layout.from_model(model)
        L = self.layout
        link_of_body = {int(b): i for i, b in enumerate(L.body_id)}
        self._joints = [int(i) for i in L.actuated]
        self._parent = np.array([link_of_body[int(model.body_parentid[L.body_id[i]])] for i in self._joints])
        self._body_quat = np.array([model.body_quat[L.body_id[i]] for i in self._joints])
        self._hinge_axis = {
            i: np.array(model.jnt_axis[model.dof_jntid[L.dof_adr[i]]]) for i in self._joints if L.kinds[i] == "hinge"
        }

    def _check(self, states: np.ndarray) -> np.ndarray:
        states = np.asarray(states, dtype=np.float64)
        if states.ndim not in (1, 2) or states.shape[-1] != STATE_SIZE:
            raise ValueError(f"states must have shape ({STATE_SIZE},) or (T, {STATE_SIZE}), got {states.shape}")
        if not np.all(np.isfinite(states)):
            raise ValueError("states hold non-finite values")
        return states

    def _link_quats(self, states: np.ndarray) -> np.ndarray:
        """(..., 15, 4) unit link orientations in the heading frame, MuJoCo's z-up axes."""
        q = states[..., _POSE].reshape(states.shape[:-1] + (15, 7))[..., 3:7]
        norm = np.linalg.norm(q, axis=-1, keepdims=True)
        if np.any(norm < _MIN_QUAT_NORM):
            raise ValueError("a link orientation in the state is a zero quaternion")
        return quat_to_mujoco(q / norm)

    def qpos(
        self, states: np.ndarray, *, heading: float | np.ndarray = 0.0, xy: Sequence[float] | np.ndarray = (0.0, 0.0)
    ) -> np.ndarray:
        """qpos ``(nq,)`` or ``(T, nq)`` of state(s) ``(197,)`` or ``(T, 197)``.

        ``heading`` (radians about z) and ``xy`` (root position, metres) are what the state leaves out; they
        may be per frame (``(T,)`` and ``(T, 2)``) or one value for every frame.
        """
        states = self._check(states)
        lead = states.shape[:-1]
        heading = np.broadcast_to(np.asarray(heading, dtype=np.float64), lead)
        xy = np.broadcast_to(np.asarray(xy, dtype=np.float64), lead + (2,))
        if not (np.all(np.isfinite(heading)) and np.all(np.isfinite(xy))):
            raise ValueError("heading and xy must be finite")
        links = self._link_quats(states)
        L = self.layout
        out = np.empty(lead + (self.model.nq,))
        out[..., 0:2] = xy
        out[..., 2] = states[..., 1]
        root = quat.mul(_yaw_quat(heading), links[..., 0, :])
        out[..., 3:7] = root / np.linalg.norm(root, axis=-1, keepdims=True)
        # Relative rotation of each joint: (parent * body_quat)^-1 * child; the heading cancels out.
        parent = quat.mul(links[..., self._parent, :], self._body_quat)
        rel = quat.mul(quat.conj(parent), links[..., self._joints, :])
        rel = np.where(rel[..., :1] < 0.0, -rel, rel)
        rel /= np.linalg.norm(rel, axis=-1, keepdims=True)
        for k, i in enumerate(self._joints):
            adr = L.qpos_adr[i]
            if L.kinds[i] == "ball":
                out[..., adr : adr + 4] = rel[..., k, :]
            else:
                r = rel[..., k, :]
                out[..., adr] = 2.0 * np.arctan2(r[..., 1:] @ self._hinge_axis[i], r[..., 0])
        return out

    def trajectory(
        self,
        states: np.ndarray,
        dt: float,
        *,
        heading: float = 0.0,
        xy: Sequence[float] | np.ndarray = (0.0, 0.0),
    ) -> np.ndarray:
        """qpos ``(T, nq)`` of a state sequence sampled every ``dt`` s, with heading and xy integrated.

        Starting from ``heading`` and ``xy`` at the first frame, the heading follows the root's angular
        velocity and the root's centre of mass moves with its linear velocity (both averaged over each step,
        trapezoidal rule); the root position is that centre of mass minus the root-to-com offset in the state.
        The heading update takes the yaw part of ``root_t * exp(w dt) * root_t+1^-1`` (``w`` in the root's
        frame) rather than integrating a yaw rate, which stays defined when the root points straight up or the
        heading flips by pi (a backflip). Open-loop integration
        drifts (measured: docs/code-notes.md#state_pose).
        """
        states = self._check(states)
        if states.ndim != 2:
            raise ValueError(f"trajectory needs a (T, {STATE_SIZE}) sequence, got {states.shape}")
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        T = len(states)
        links = self._link_quats(states)
        vel = states[:, _VEL].reshape(T, 15, 6)
        com_lin = vec_to_mujoco(vel[:, 0, 0:3])  # root link com velocity, heading frame
        ang = vec_to_mujoco(vel[:, 0, 3:6])
        com_offset = vec_to_mujoco(states[:, _POSE].reshape(T, 15, 7)[:, 0, 0:3])

        # The root's angular velocity in its own frame does not depend on the heading; half a step with each
        # end's velocity (exact for velocities constant over each half, as a clip's finite differences are).
        body_ang = quat.rotate(quat.conj(links[:, 0]), ang)
        angle = 0.5 * dt * np.linalg.norm(body_ang, axis=-1)
        half_step = quat.from_axis_angle(body_ang, angle)
        step = quat.mul(half_step[:-1], half_step[1:])
        headings = np.empty(T)
        headings[0] = heading
        for t in range(T - 1):
            predicted = quat.mul(quat.mul(_yaw_quat(headings[t]), links[t, 0]), step[t])
            target = _twist_angle_z(quat.mul(predicted, quat.conj(links[t + 1, 0])))
            headings[t + 1] = headings[t] + np.angle(np.exp(1j * (target - headings[t])))  # unwrapped

        yaws = _yaw_quat(headings)
        com_world_vel = quat.rotate(yaws, com_lin)[:, 0:2]
        offset_world = quat.rotate(yaws, com_offset)[:, 0:2]
        com_xy = np.empty((T, 2))
        com_xy[0] = np.asarray(xy, dtype=np.float64) + offset_world[0]
        com_xy[1:] = com_xy[0] + np.cumsum(0.5 * dt * (com_world_vel[:-1] + com_world_vel[1:]), axis=0)
        return self.qpos(states, heading=headings, xy=com_xy - offset_world)
