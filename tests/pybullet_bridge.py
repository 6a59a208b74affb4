"""Convert a pybullet DeepMimic physical state (y-up, xyzw) to MuJoCo qpos/qvel (z-up, wxyz), for tests."""

from __future__ import annotations

import numpy as np

from mjhumanoid import quaternion as quat
from mjhumanoid.frames import quat_to_mujoco, vec_to_mujoco
from mjhumanoid.layout import Layout


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def mujoco_state(ps: dict[str, np.ndarray], layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """(qpos, qvel) of the physical state ``PybulletDeepMimic.physical_state()`` returns."""
    qpos = np.zeros(layout.pose_size)
    qvel = np.zeros(layout.nv)
    qpos[0:3] = vec_to_mujoco(ps["base_pos"])
    root = quat_to_mujoco(xyzw_to_wxyz(ps["base_orn"]))
    qpos[3:7] = root
    qvel[0:3] = vec_to_mujoco(ps["base_lin_vel"])
    qvel[3:6] = quat.rotate(quat.conj(root), vec_to_mujoco(ps["base_ang_vel"]))
    p = v = 0
    for i in layout.actuated:
        if layout.kinds[i] == "ball":
            qpos[layout.qpos_index(int(i))] = quat_to_mujoco(xyzw_to_wxyz(ps["joint_pos"][p : p + 4]))
            qvel[layout.qvel_index(int(i))] = vec_to_mujoco(ps["joint_vel"][v : v + 3])
            p, v = p + 4, v + 3
        else:
            qpos[layout.qpos_adr[i]] = ps["joint_pos"][p]
            qvel[layout.dof_adr[i]] = ps["joint_vel"][v]
            p, v = p + 1, v + 1
    return qpos, qvel
