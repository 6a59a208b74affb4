"""DeepMimic motion clips: frames -> MuJoCo ``qpos(t)``, ``qvel(t)``, cycle time and phase at any time t.

A DeepMimic motion file is JSON ``{"Loop": "wrap" | "none", "Frames": [[duration, root pos (3), root quat
wxyz (4), then per joint a quaternion (4) or an angle (1)], ...]}``. Between frames, positions and angles are
interpolated linearly and quaternions by slerp; velocities are the finite difference over the frame interval,
as DeepMimic and pybullet compute them. A "wrap" clip repeats with its root displaced by the cycle offset (the
horizontal root displacement from the first to the last frame, as DeepMimic's ``CalcCycleRootDelta``; pybullet
also adds the vertical displacement, which makes its reference drift up or down cycle after cycle).
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
from functools import cached_property
from pathlib import Path

import numba
import numpy as np
from numba.experimental import structref

from mjhumanoid import quaternion as quat
from mjhumanoid.compiled_record import PicklesWithoutRecords, compiled_record
from mjhumanoid.frames import quat_to_deepmimic, quat_to_mujoco, vec_to_deepmimic, vec_to_mujoco
from mjhumanoid.layout import Layout

__all__ = ["Clip", "MotionFormatError", "clip_path", "is_motion_path", "available_clips", "read_json", "reference_at"]

LOOP_MODES = ("wrap", "none")


#: Plausible bounds of a clip's entries: frame durations (s), and root positions (m), quaternion entries and joint
#: angles (rad), beyond which derived velocities and observations stop being finite or meaningful.
MIN_FRAME_DURATION, MAX_FRAME_DURATION, MAX_POSE_ENTRY = 1e-4, 60.0, 1e4
#: Ceilings of a JSON file read here (motion files, the catalogue): its size and how deeply it nests.
MAX_JSON_BYTES, MAX_JSON_DEPTH = 1 << 28, 64
_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


class MotionFormatError(ValueError):
    """A motion file that is not a valid DeepMimic clip; the message names the file and the frame."""


def _motions_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "data" / "motions"


def available_clips() -> tuple[str, ...]:
    """Names of the humanoid3d clips the installed pybullet_data ships (e.g. ``"walk"``, ``"backflip"``)."""
    return tuple(sorted(p.stem.removeprefix("humanoid3d_") for p in _motions_dir().glob("humanoid3d_*.txt")))


def is_motion_path(name_or_path: str | os.PathLike) -> bool:
    """Whether this names a motion file rather than a pybullet_data clip: it has a suffix or a path separator,
    or it is a file."""
    p = Path(name_or_path)
    return bool(p.suffix) or os.sep in str(name_or_path) or p.is_file()


def _what_is(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def clip_path(name_or_path: str | os.PathLike) -> Path:
    """A clip name from pybullet_data (``"walk"``) or a path to any DeepMimic-format file."""
    p = Path(name_or_path)
    if is_motion_path(name_or_path):
        try:
            mode = p.stat().st_mode
        except FileNotFoundError:
            raise FileNotFoundError(f"motion file {p} does not exist") from None
        except OSError as err:
            raise MotionFormatError(f"motion file {p} cannot be read ({err.strerror})") from None
        if not stat.S_ISREG(mode):
            raise MotionFormatError(f"motion file {p} is {_what_is(mode)}, not a regular file")
        return p
    candidate = _motions_dir() / f"humanoid3d_{name_or_path}.txt"
    if not candidate.is_file():
        raise KeyError(f"no clip named {name_or_path!r}; pybullet_data ships: {', '.join(available_clips())}")
    return candidate


def _loads(text: str, where: Path, max_depth: int) -> object:
    """JSON ``text`` nested at most ``max_depth`` deep, integers read as floats (never an OverflowError)."""
    brackets = np.frombuffer(_JSON_STRING.sub("", text).encode(), dtype=np.uint8)
    steps = (brackets == ord("[")).astype(np.int64) + (brackets == ord("{")) - (brackets == ord("]")) \
        - (brackets == ord("}"))
    depth = int(np.cumsum(steps).max()) if steps.size else 0
    if depth > max_depth:
        raise MotionFormatError(f"{where}: JSON nested {depth} deep, beyond the {max_depth} a valid file needs")
    try:
        return json.loads(text, parse_int=float)
    except (ValueError, RecursionError) as err:  # JSONDecodeError is a ValueError
        raise MotionFormatError(f"{where}: not valid JSON ({err})") from None


def read_json(path: str | os.PathLike, *, max_depth: int = MAX_JSON_DEPTH) -> object:
    """The JSON value of the regular file ``path``, opened non-blocking (a FIFO is refused, not waited on), at
    most :data:`MAX_JSON_BYTES` long and ``max_depth`` deep; integers are read as floats. Every failure is a
    :class:`MotionFormatError` naming the file (``FileNotFoundError`` when it is missing)."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} does not exist") from None
    except OSError as err:
        raise MotionFormatError(f"{path} cannot be read ({err.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(f.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise MotionFormatError(f"{path} is {_what_is(info.st_mode)}, not a regular file")
        if info.st_size > MAX_JSON_BYTES:
            raise MotionFormatError(f"{path} is {info.st_size} bytes, beyond the {MAX_JSON_BYTES} of a JSON file")
        os.set_blocking(f.fileno(), True)
        raw = f.read(min(info.st_size + 1, MAX_JSON_BYTES + 1))
    try:
        text = raw.decode()
    except UnicodeDecodeError as err:
        raise MotionFormatError(f"{path}: not valid JSON ({err})") from None
    return _loads(text, path, max_depth)


def _finite(v: int | float) -> bool:
    try:
        return math.isfinite(v)
    except OverflowError:  # an int beyond a float's range
        return False


class Clip(PicklesWithoutRecords):
    """One DeepMimic motion clip, answering in MuJoCo's coordinates and qpos/qvel layout.

    Frames are converted to MuJoCo's frame and order once, at load; a query interpolates two rows.
    ``kernel_record`` holds the tables for compiled callers of :func:`reference_at`.
    """

    _records = ("kernel_record",)

    def __init__(self, name: str, path: Path, loop: str, frames: np.ndarray, layout: Layout) -> None:
        self.name, self.path, self.loop, self.layout = name, path, loop, layout
        self.frames = frames  # (F, 1 + pose_size) as in the file, quaternions normalised
        self.durations = frames[:, 0].copy()
        self.num_frames = len(frames)
        self.cycle_time = float(self.durations[:-1].sum())
        self._starts = np.concatenate([[0.0], np.cumsum(self.durations[:-1])])
        offset = frames[-1, 1:4] - frames[0, 1:4]
        offset[1] = 0.0
        self.cycle_offset = offset  # horizontal root displacement per cycle, DeepMimic's y-up frame
        self._offset_mj = vec_to_mujoco(offset)

        ball = layout.of_kind("ball")
        self._quat_cols = np.stack([np.arange(3, 7)] + [layout.qpos_index(int(i)) for i in ball])
        self._qpos = self._to_qpos(frames[:, 1:])  # (F, nq)
        self._qvel_segments = self._segment_velocities(frames[:, 1:])  # (F-1, nv), root angular in world frame
        self._slerp = self._slerp_tables()

    @cached_property
    def kernel_record(self) -> _ClipRecord:
        """The clip's tables for compiled callers of :func:`reference_at` (cycle time and loop mode copied: a
        Clip's frames are fixed at load)."""
        return _new_clip_record(self._qpos, self._offset_mj, self._quat_cols, *self._slerp, self._qvel_segments,
                                self._starts, self.durations, self.cycle_time, self.loop == "wrap")

    @classmethod
    def load(cls, name_or_path: str | os.PathLike, layout: Layout) -> Clip:
        path = clip_path(name_or_path)
        data = read_json(path)
        frames = _validate(data, path, layout)
        return cls(path.stem.removeprefix("humanoid3d_"), path, data["Loop"], frames, layout)

    def __repr__(self) -> str:
        return f"Clip({self.name!r}, frames={self.num_frames}, cycle_time={self.cycle_time:.4f}, loop={self.loop!r})"

    def _to_qpos(self, pose: np.ndarray) -> np.ndarray:
        L = self.layout
        out = np.empty(pose.shape[:-1] + (L.pose_size,))
        out[..., 0:3] = vec_to_mujoco(pose[..., 0:3])
        out[..., 3:7] = quat_to_mujoco(pose[..., 3:7])
        for i, dm in L.dm_pose.items():
            mj = L.qpos_index(i)
            out[..., mj] = quat_to_mujoco(pose[..., dm]) if L.kinds[i] == "ball" else pose[..., dm]
        return out

    def _slerp_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per segment and quaternion: start, shorter-arc end and arc angle, so a query is two sines."""
        a = self._qpos[:-1][:, self._quat_cols]
        b = self._qpos[1:][:, self._quat_cols]
        dot = np.sum(a * b, axis=-1, keepdims=True)
        b = np.where(dot < 0.0, -b, b)
        theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))[..., 0]
        return a, b, theta

    def _segment_velocities(self, pose: np.ndarray) -> np.ndarray:
        """Finite-difference velocity over each frame interval, as DeepMimic and pybullet compute it."""
        L = self.layout
        a, b = pose[:-1], pose[1:]
        dt = self.durations[:-1, None]
        out = np.empty((len(a), L.nv))
        out[:, 0:3] = vec_to_mujoco((b[:, 0:3] - a[:, 0:3]) / dt)
        out[:, 3:6] = vec_to_mujoco(quat.to_rotvec(quat.mul(b[:, 3:7], quat.conj(a[:, 3:7]))) / dt)
        for i, dm in L.dm_pose.items():
            mj = L.qvel_index(i)
            if L.kinds[i] == "ball":
                out[:, mj] = vec_to_mujoco(quat.to_rotvec(quat.mul(quat.conj(a[:, dm]), b[:, dm])) / dt)
            else:
                out[:, mj] = (b[:, dm] - a[:, dm]) / dt
        return out

    def phase(self, t: float | np.ndarray) -> float | np.ndarray:
        """Fraction of the cycle at time t, in [0, 1)."""
        p = np.mod(np.asarray(t, dtype=np.float64) / self.cycle_time, 1.0)
        return float(p) if np.ndim(p) == 0 else p

    def _locate(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cycle count, segment index and fraction within the segment for time(s) t."""
        t = np.asarray(t, dtype=np.float64)
        if not np.all(np.isfinite(t)):
            raise ValueError(f"clip {self.name}: time must be finite, got {t}")
        if self.loop == "wrap":
            count = np.floor(t / self.cycle_time)
            local = t - count * self.cycle_time
        else:
            count = np.zeros_like(t)
            local = np.clip(t, 0.0, self.cycle_time)
        seg = np.clip(np.searchsorted(self._starts, local, side="right") - 1, 0, self.num_frames - 2)
        frac = np.clip((local - self._starts[seg]) / self.durations[seg], 0.0, 1.0)
        return count, seg, frac

    def _evaluate(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(qpos, qvel) at time(s) t, [..., nq] and [..., nv]: lerp, then slerp from the tables."""
        if np.ndim(t) == 0:
            return self.reference(t)
        count, seg, frac = self._locate(t)
        shape = np.shape(count)
        qpos = np.empty((int(np.prod(shape)), self._qpos.shape[1]))
        qvel = np.empty((len(qpos), self._qvel_segments.shape[1]))
        _reference_kernel_many(self._qpos, self._offset_mj, self._quat_cols, self._slerp[0], self._slerp[1],
                               self._slerp[2], self._qvel_segments, np.ravel(count), np.ravel(seg), np.ravel(frac),
                               qpos, qvel)
        return qpos.reshape(shape + qpos.shape[1:]), qvel.reshape(shape + qvel.shape[1:])

    def qpos(self, t: float | np.ndarray) -> np.ndarray:
        """MuJoCo qpos (z-up, MuJoCo order) of the clip at time(s) t."""
        return self._evaluate(t)[0]

    def qvel(self, t: float | np.ndarray) -> np.ndarray:
        """MuJoCo qvel of the clip at time(s) t: finite differences over the current frame interval.

        Root linear velocity in the world frame and angular velocity in the root's frame (MuJoCo's free joint
        convention); ball joints' angular velocity in the child frame; hinge rates.
        """
        return self._evaluate(t)[1]

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(qpos(t), qvel(t))`` for one time, computed together (the environment's per-step query)."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"clip {self.name}: time must be finite, got {t}")
        qpos, qvel = np.empty(self._qpos.shape[1]), np.empty(self._qvel_segments.shape[1])
        reference_at(self.kernel_record, t, qpos, qvel)
        return qpos, qvel

    def pose(self, t: float | np.ndarray) -> np.ndarray:
        """DeepMimic pose vector(s) (y-up, DeepMimic joint order) at time(s) t."""
        q = self.qpos(t)
        L = self.layout
        out = np.empty(q.shape[:-1] + (L.pose_size,))
        out[..., 0:3] = vec_to_deepmimic(q[..., 0:3])
        out[..., 3:7] = quat_to_deepmimic(q[..., 3:7])
        for i, dm in L.dm_pose.items():
            mj = L.qpos_index(i)
            out[..., dm] = quat_to_deepmimic(q[..., mj]) if L.kinds[i] == "ball" else q[..., mj]
        return out


@numba.njit(cache=True)
def _reference_kernel(frames, offset, quat_cols, qa, qb, theta, qvel_segments, count, seg, frac, qpos,
                      qvel):  # pragma: no cover - compiled
    """The clip's qpos and qvel for one (cycle count, segment, fraction), written into ``qpos`` and ``qvel``."""
    for i in range(qpos.shape[0]):
        qpos[i] = frames[seg, i] + frac * (frames[seg + 1, i] - frames[seg, i])
    for i in range(3):
        qpos[i] += count * offset[i]
    for k in range(quat_cols.shape[0]):
        th = theta[seg, k]
        sin = math.sin(th)
        if sin < 1e-9:
            wa, wb = 1.0 - frac, frac
        else:
            wa, wb = math.sin((1.0 - frac) * th) / sin, math.sin(frac * th) / sin
        for c in range(4):
            qpos[quat_cols[k, c]] = wa * qa[seg, k, c] + wb * qb[seg, k, c]
    for i in range(qvel.shape[0]):
        qvel[i] = qvel_segments[seg, i]
    # Root angular velocity: world frame in the table, root frame in MuJoCo's free joint (R^T w).
    w, x, y, z = qpos[3], qpos[4], qpos[5], qpos[6]
    wx, wy, wz = qvel_segments[seg, 3], qvel_segments[seg, 4], qvel_segments[seg, 5]
    r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    qvel[3] = r00 * wx + r10 * wy + r20 * wz
    qvel[4] = r01 * wx + r11 * wy + r21 * wz
    qvel[5] = r02 * wx + r12 * wy + r22 * wz


class _ClipRecord(structref.StructRefProxy):
    """A clip's tables (MuJoCo-layout frames, slerp tables, segment velocities, frame starts and durations), for
    :func:`reference_at`."""


_CLIP_FIELDS = ("frames", "offset", "quat_cols", "qa", "qb", "theta", "qvel_segments", "starts", "durations",
                "cycle_time", "wrap")
compiled_record(_ClipRecord, _CLIP_FIELDS)


@numba.njit(cache=True)
def _new_clip_record(*fields):  # pragma: no cover - compiled
    return _ClipRecord(*fields)


@numba.njit(cache=True)
def reference_at(clip, t, qpos, qvel):  # pragma: no cover - compiled
    """The clip's qpos and qvel at time ``t`` (finite) into ``qpos`` and ``qvel``: ``Clip._locate`` for one
    time, then :func:`_reference_kernel`."""
    if clip.wrap:
        count = math.floor(t / clip.cycle_time)
        local = t - count * clip.cycle_time
    else:
        count, local = 0.0, min(max(t, 0.0), clip.cycle_time)
    seg = min(max(np.searchsorted(clip.starts, local, side="right") - 1, 0), clip.frames.shape[0] - 2)
    frac = min(max((local - clip.starts[seg]) / clip.durations[seg], 0.0), 1.0)
    _reference_kernel(clip.frames, clip.offset, clip.quat_cols, clip.qa, clip.qb, clip.theta, clip.qvel_segments,
                      float(count), seg, frac, qpos, qvel)


@numba.njit(cache=True)
def _reference_kernel_many(frames, offset, quat_cols, qa, qb, theta, qvel_segments, counts, segs, fracs, qpos,
                           qvel):  # pragma: no cover - compiled
    """:func:`_reference_kernel` for each (count, segment, fraction), into the rows of qpos and qvel."""
    for i in range(counts.shape[0]):
        _reference_kernel(frames, offset, quat_cols, qa, qb, theta, qvel_segments, counts[i], segs[i], fracs[i],
                          qpos[i], qvel[i])


def _validate(data: object, path: Path, layout: Layout) -> np.ndarray:
    if not isinstance(data, dict) or "Frames" not in data:
        raise MotionFormatError(f"{path}: expected a JSON object with 'Frames'")
    loop = data.get("Loop")
    if loop not in LOOP_MODES:
        raise MotionFormatError(f"{path}: 'Loop' must be one of {LOOP_MODES}, got {loop!r}")
    raw = data["Frames"]
    if not isinstance(raw, list) or len(raw) < 2:
        raise MotionFormatError(f"{path}: needs at least 2 frames")
    width = 1 + layout.pose_size
    frames = np.empty((len(raw), width))
    for k, frame in enumerate(raw):
        if not isinstance(frame, list) or len(frame) != width:
            n = len(frame) if isinstance(frame, list) else type(frame).__name__
            raise MotionFormatError(f"{path}: frame {k} has {n} entries, expected {width}")
        for v in frame:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v):
                raise MotionFormatError(f"{path}: frame {k} holds a non-finite or non-numeric value "
                                        f"{repr(v)[:40]}{'...' if len(repr(v)) > 40 else ''}")
        frames[k] = frame
        if frames[k, 0] < 0 or (k < len(raw) - 1 and frames[k, 0] == 0):
            raise MotionFormatError(f"{path}: frame {k} has duration {frames[k, 0]}; durations must be positive")
        if not (k == len(raw) - 1 or MIN_FRAME_DURATION <= frames[k, 0]) or frames[k, 0] > MAX_FRAME_DURATION:
            raise MotionFormatError(f"{path}: frame {k} has duration {frames[k, 0]} s; plausible frame durations "
                                    f"are {MIN_FRAME_DURATION}-{MAX_FRAME_DURATION} s")
        if np.abs(frames[k, 1:]).max() > MAX_POSE_ENTRY:
            raise MotionFormatError(f"{path}: frame {k} holds {np.abs(frames[k, 1:]).max():.3g}; root positions (m) "
                                    f"and joint angles (rad) beyond {MAX_POSE_ENTRY:g} are not a motion")
    quat_blocks = [np.arange(4, 8)] + [layout.dm_pose[i] + 1 for i in layout.of_kind("ball")]
    for idx in quat_blocks:
        norms = np.linalg.norm(frames[:, idx], axis=1)
        bad = np.flatnonzero(norms < 1e-6)
        if bad.size:
            raise MotionFormatError(f"{path}: frame {bad[0]} has a zero quaternion at entries {idx[0]}-{idx[-1]}")
        frames[:, idx] /= norms[:, None]
    return frames
