"""The one boundary between DeepMimic's y-up world and MuJoCo's z-up world.

DeepMimic (and pybullet's port of it) is y-up with the character facing +x; mjhumanoid is z-up. The map is a
rotation of +90 degrees about x: ``(x, y, z)_deepmimic -> (x, -z, y)_mujoco``. Body frames are converted by the
same rotation, so local joint rotations are conjugated by it, which for a quaternion ``(w, x, y, z)`` is
``(w, x, -z, y)``. Every array may carry leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

__all__ = ["vec_to_mujoco", "vec_to_deepmimic", "quat_to_mujoco", "quat_to_deepmimic"]

def vec_to_mujoco(v: np.ndarray) -> np.ndarray:
    """DeepMimic vector(s) ``[..., 3]`` (y-up) to MuJoCo (z-up)."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 0], -v[..., 2], v[..., 1]], axis=-1)


def vec_to_deepmimic(v: np.ndarray) -> np.ndarray:
    """MuJoCo vector(s) ``[..., 3]`` (z-up) to DeepMimic (y-up)."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 0], v[..., 2], -v[..., 1]], axis=-1)


def quat_to_mujoco(q: np.ndarray) -> np.ndarray:
    """DeepMimic quaternion(s) ``[..., 4]`` w,x,y,z (y-up frames) to MuJoCo w,x,y,z (z-up frames)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., :1], vec_to_mujoco(q[..., 1:])], axis=-1)


def quat_to_deepmimic(q: np.ndarray) -> np.ndarray:
    """MuJoCo quaternion(s) ``[..., 4]`` w,x,y,z (z-up frames) to DeepMimic w,x,y,z (y-up frames)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., :1], vec_to_deepmimic(q[..., 1:])], axis=-1)
