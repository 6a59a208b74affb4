"""Vectorised quaternion algebra (w, x, y, z; leading batch dimensions allowed).

MuJoCo's own ``mju_*`` functions work on one quaternion per call; the state builder, the reward and the motion
reader need whole arrays at once, so these are NumPy versions.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "mul",
    "conj",
    "rotate",
    "cross",
    "normalize",
    "slerp",
    "to_rotvec",
    "from_axis_angle",
    "angle",
    "yaw_about",
]


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector(s) ``v [..., 3]`` by unit quaternion(s) ``q``."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (``np.cross`` without its per-call overhead)."""
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a2 * b3 - a3 * b2
    out[..., 1] = a3 * b1 - a1 * b3
    out[..., 2] = a1 * b2 - a2 * b1
    return out


def normalize(q: np.ndarray) -> np.ndarray:
    """Scale to unit length."""
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation from ``a`` (t=0) to ``b`` (t=1) along the shorter arc."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(small, t, np.sin(t * theta) / safe)
    return normalize(wa * a + wb * b)


def to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis times angle, angle in [0, pi]) of unit quaternion(s)."""
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0.0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    theta = 2.0 * np.arctan2(s, q[..., :1])
    scale = np.where(s < 1e-12, 2.0, theta / np.where(s < 1e-12, 1.0, s))
    return q[..., 1:] * scale


def from_axis_angle(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Quaternion(s) rotating by ``theta`` about ``axis`` (normalised here; a zero axis gives identity)."""
    axis = np.asarray(axis, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)[..., None]
    norm = np.linalg.norm(axis, axis=-1, keepdims=True)
    unit = np.where(norm > 1e-12, axis / np.where(norm > 1e-12, norm, 1.0), 0.0)
    half = 0.5 * theta
    w = np.where(norm > 1e-12, np.cos(half), 1.0)
    return np.concatenate([w, unit * np.sin(half)], axis=-1)


def angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, pi] of unit quaternion(s)."""
    q = np.asarray(q, dtype=np.float64)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def yaw_about(q: np.ndarray, up: int) -> np.ndarray:
    """Quaternion(s) of the heading rotation of ``q`` about world axis ``up`` (1 = y, 2 = z).

    The heading is the angle of the body's forward (+x) axis projected on the ground plane, as DeepMimic's
    ``BuildHeadingTrans`` computes it.
    """
    fwd = rotate(q, np.array([1.0, 0.0, 0.0]))
    if up == 1:
        heading = np.arctan2(-fwd[..., 2], fwd[..., 0])
    elif up == 2:
        heading = np.arctan2(fwd[..., 1], fwd[..., 0])
    else:
        raise ValueError(f"up axis must be 1 (y) or 2 (z), got {up}")
    axis = np.zeros(heading.shape + (3,))
    axis[..., up] = 1.0
    return from_axis_angle(axis, heading)
