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
    "to_rotvec",
    "from_axis_angle",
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
