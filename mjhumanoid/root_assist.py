"""The labelled root assist: a non-physical PD wrench on the root body toward the clip's root pose, compiled.

:class:`RootAssist` holds the gains. :func:`root_assist_kernel` computes the wrench for the coming physics step
from the root's error to the clip's root pose one physics step ahead, writes it to ``data.xfrc_applied`` (world
frame, at the root's centre of mass) and keeps its statistics, all in an :class:`AssistRecord`. The control
step (:mod:`mjhumanoid.control_step`) calls it before every physics step, for one humanoid or N; dm_control's
own step calls it through the physics' ``root_wrench`` hook (``Imitation``), so both run the same code.

The record's ``scale`` multiplies the wrench: 1 is the gains as given, 0 no wrench (settable per env, e.g. for
an assist curriculum; the one PPO had was retired, docs/experiments/2026-12-17-assist-curriculum.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numba.experimental import structref

from mjhumanoid.compiled_record import compiled_record

__all__ = ["RootAssist", "AssistRecord", "new_assist_record", "root_assist_kernel", "TOTAL_FORCE", "TOTAL_TORQUE",
           "TOTAL_STEPS", "STEP_SUBSTEPS"]

#: Entries of an AssistRecord's ``totals``: force and torque magnitudes summed over the episode's physics steps,
#: their count, and the physics steps of the current control step (``step_wrench`` sums its wrenches).
TOTAL_FORCE, TOTAL_TORQUE, TOTAL_STEPS, STEP_SUBSTEPS = range(4)


@dataclass(frozen=True)
class RootAssist:
    """The assist's gains: off unless asked for.

    Recomputed before every physics step; held over a whole 1/30 s control step instead, it drives the light
    root (6 kg, 0.02 kg m^2) unstable. The defaults are the gains that keep the clips up under
    :class:`~mjhumanoid.experts.tracking.TrackingExpert` (``tools/track_clips.py``; measured:
    docs/code-notes.md#root_assist).
    """

    kp_pos: float = 3000.0  # N/m, root position error
    kd_pos: float = 300.0  # N s/m, root linear velocity error
    kp_rot: float = 600.0  # N m/rad, root orientation error (rotation vector)
    kd_rot: float = 2.0  # N m s/rad, root angular velocity error (20 is explicitly unstable on the light root)

    def __post_init__(self) -> None:
        gains = self.gains
        if not all(np.isfinite(g) and g >= 0 for g in gains):
            raise ValueError(f"root assist gains must be finite and non-negative, got {gains}")

    @property
    def gains(self) -> tuple[float, float, float, float]:
        """(kp_pos, kd_pos, kp_rot, kd_rot), the order :func:`root_assist_kernel` reads them in."""
        return self.kp_pos, self.kd_pos, self.kp_rot, self.kd_rot

    @classmethod
    def coerce(cls, value: RootAssist | dict | bool | None) -> RootAssist | None:
        """``True`` or a dict of gains -> a RootAssist; ``False`` / ``None`` -> no assistance."""
        if value is None or value is False:
            return None
        if value is True:
            return cls()
        if isinstance(value, dict):
            return cls(**value)
        if isinstance(value, cls):
            return value
        raise TypeError(f"root_assist must be a bool, a dict of gains or a RootAssist, got {type(value).__name__}")


class AssistRecord(structref.StructRefProxy):
    """What :func:`root_assist_kernel` reads and writes: ``on`` (1,) bool, ``gains`` (4,), ``scale`` (1,), the
    root's body id, the physics timestep, ``xfrc`` (the mjData's ``xfrc_applied``), ``step_wrench`` (6,) and
    ``totals`` (4,; see :data:`TOTAL_FORCE`). The arrays are shared with the task that owns them."""


compiled_record(AssistRecord, ("on", "gains", "scale", "root", "timestep", "xfrc", "step_wrench", "totals"))


@numba.njit(cache=True)
def new_assist_record(*fields):  # pragma: no cover - compiled
    return AssistRecord(*fields)


@numba.njit(cache=True)
def _rotate(w, x, y, z, v0, v1, v2):  # pragma: no cover - compiled
    """v rotated by the unit quaternion (w, x, y, z): v + w t + u x t with t = 2 u x v."""
    t0, t1, t2 = 2.0 * (y * v2 - z * v1), 2.0 * (z * v0 - x * v2), 2.0 * (x * v1 - y * v0)
    return v0 + w * t0 + (y * t2 - z * t1), v1 + w * t1 + (z * t0 - x * t2), v2 + w * t2 + (x * t1 - y * t0)


@numba.njit(cache=True)
def root_assist_kernel(assist, qpos, qvel, qpos_ref, qvel_ref):  # pragma: no cover - compiled
    """The wrench pulling the root (``qpos[:7]``, ``qvel[:6]``, free joint) toward ``qpos_ref`` / ``qvel_ref``,
    times ``assist.scale``, into the root's row of ``assist.xfrc``, added to the record's statistics."""
    kp_pos, kd_pos, kp_rot, kd_rot = assist.gains[0], assist.gains[1], assist.gains[2], assist.gains[3]
    scale, xfrc, step_wrench, totals = assist.scale[0], assist.xfrc, assist.step_wrench, assist.totals
    wrench = np.empty(6)
    for k in range(3):
        wrench[k] = kp_pos * (qpos_ref[k] - qpos[k]) + kd_pos * (qvel_ref[k] - qvel[k])
    # Orientation error q_ref * conj(q), taken the short way round, as a rotation vector.
    aw, ax, ay, az = qpos_ref[3], qpos_ref[4], qpos_ref[5], qpos_ref[6]
    bw, bx, by, bz = qpos[3], -qpos[4], -qpos[5], -qpos[6]
    ew = aw * bw - ax * bx - ay * by - az * bz
    ex = aw * bx + ax * bw + ay * bz - az * by
    ey = aw * by - ax * bz + ay * bw + az * bx
    ez = aw * bz + ax * by - ay * bx + az * bw
    if ew < 0.0:
        ew, ex, ey, ez = -ew, -ex, -ey, -ez
    s = math.sqrt(ex * ex + ey * ey + ez * ez)
    k_rot = 2.0 if s < 1e-12 else 2.0 * math.atan2(s, ew) / s
    # Free-joint angular velocities are in the body frame: both into the world frame.
    omega = _rotate(qpos[3], qpos[4], qpos[5], qpos[6], qvel[3], qvel[4], qvel[5])
    omega_ref = _rotate(qpos_ref[3], qpos_ref[4], qpos_ref[5], qpos_ref[6], qvel_ref[3], qvel_ref[4], qvel_ref[5])
    error = (ex * k_rot, ey * k_rot, ez * k_rot)
    for k in range(3):
        wrench[3 + k] = kp_rot * error[k] + kd_rot * (omega_ref[k] - omega[k])
    root = assist.root
    for k in range(6):
        wrench[k] *= scale
        xfrc[root, k] = wrench[k]
        step_wrench[k] += wrench[k]
    totals[TOTAL_FORCE] += math.sqrt(wrench[0] ** 2 + wrench[1] ** 2 + wrench[2] ** 2)
    totals[TOTAL_TORQUE] += math.sqrt(wrench[3] ** 2 + wrench[4] ** 2 + wrench[5] ** 2)
    totals[TOTAL_STEPS] += 1.0
    totals[STEP_SUBSTEPS] += 1.0
