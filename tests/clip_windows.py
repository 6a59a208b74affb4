"""Stand-in demonstration windows from the DeepMimic motion clips shipped in pybullet_data.

Until the recorded expert demonstrations exist, the tests use the reference motions themselves: kinematic
poses, not physics rollouts, and not DeepMimic's 197-D state. Per 30 Hz control step t of a clip:

    state   (42-D) = [phase in [0, 1], root height (y-up), root orientation quaternion (w, x, y, z),
                      the 36 joint numbers (8 spherical joints as quaternions, 4 revolute as angles)]
    action  (36-D) = the next step's 36 joint numbers: the pose a PD controller would be asked to reach
                     (quaternions where DeepMimic's actions use angle-axis, so the same width, not the same map)
    ("next", "state") = the state at t + 1

Frames are resampled to 30 Hz (linear interpolation, quaternions renormalised, signs kept continuous).
Spin kick is the complex skill; kick, spin and jump its subskills (the paper's choice). Replace this module
by the demonstration pipeline's sampler once it exists: the TensorDict layout is :mod:`svae_torchrl.keys`'s.
"""

from __future__ import annotations

import functools
import json
import os

import numpy as np
import pybullet_data
import torch
from tensordict import TensorDict

from svae_torchrl import keys

COMPLEX = "spinkick"
SUBSKILLS = ("kick", "spin", "jump")
SKILL_IDS = {name: i for i, name in enumerate((COMPLEX, *SUBSKILLS))}
STATE_DIM = 42
ACTION_DIM = 36
CONTROL_DT = 1.0 / 30.0  # seconds per control step, DeepMimic's 30 Hz
#: train.py arguments of a tiny model over these windows (6-step complex, 5-step subskill windows); the 42-D
#: stand-in states are not DeepMimic's 197-D layout, so no valid-state projection.
TINY_TRAIN_ARGS = (
    "--latent_dim", "3", "--encoder_hidden", "8", "--attention_size", "8", "--wavenet_channels", "8",
    "--wavenet_dilations", "1,2", "--policy_hidden", "16", "--batch_size", "4", "--complex_window", "6",
    "--subskill_window", "5", "--eval_interval", "0", "--progress", "false", "--valid_states", "false",
)

# Start of each quaternion in a frame's 43 pose numbers (root position 0-2 comes first).
_QUATERNION_STARTS = (3, 7, 11, 15, 20, 24, 29, 34, 38)


def clip_path(name: str) -> str:
    """Path of humanoid3d_<name>.txt in the installed pybullet_data (it keeps the clips under data/motions)."""
    root = pybullet_data.getDataPath()
    for folder in (os.path.join(root, "data", "motions"), os.path.join(root, "motions")):
        path = os.path.join(folder, f"humanoid3d_{name}.txt")
        if os.path.exists(path):
            return path
    raise FileNotFoundError(f"no humanoid3d_{name}.txt under {root}")


@functools.cache
def clip_poses(name: str) -> np.ndarray:
    """The clip resampled at 30 Hz, [n_steps, 44]: phase (time / clip duration), then the 43 pose numbers
    (root position, root quaternion, joints)."""
    frames = np.asarray(json.load(open(clip_path(name)))["Frames"], dtype=np.float64)
    durations, poses = frames[:, 0], frames[:, 1:].copy()
    for start in _QUATERNION_STARTS:  # keep each quaternion on the hemisphere of the previous frame's
        q = poses[:, start:start + 4]
        for j in range(1, len(q)):
            if np.dot(q[j], q[j - 1]) < 0:
                q[j] = -q[j]
    times = np.concatenate([[0.0], np.cumsum(durations[:-1])])
    steps = np.arange(0.0, times[-1] + 1e-9, CONTROL_DT)
    resampled = np.stack([np.interp(steps, times, poses[:, c]) for c in range(poses.shape[1])], axis=1)
    for start in _QUATERNION_STARTS:
        block = resampled[:, start:start + 4]
        block /= np.linalg.norm(block, axis=1, keepdims=True)
    return np.concatenate([steps[:, None] / times[-1], resampled], axis=1)


def clip_windows(name: str, length: int, stride: int = 1) -> TensorDict:
    """All windows of `length` transitions of a clip, every `stride` steps: a TensorDict [N, length]."""
    poses = clip_poses(name)  # phase, root position (x, y, z), root quaternion, joints
    states = torch.as_tensor(np.concatenate([poses[:, :1], poses[:, 2:3], poses[:, 4:]], axis=1), dtype=torch.float32)
    actions = torch.as_tensor(poses[1:, 8:], dtype=torch.float32)
    starts = range(0, len(poses) - 1 - length + 1, stride)
    if not starts:
        raise ValueError(f"clip {name} has {len(poses) - 1} transitions, fewer than a window of {length}")
    index = torch.tensor([list(range(s, s + length)) for s in starts])
    return TensorDict({
        keys.STATE: states[index],
        keys.ACTION: actions[index],
        keys.NEXT_STATE: states[index + 1],
        keys.SKILL_ID: torch.full(index.shape, SKILL_IDS[name], dtype=torch.int64),
    }, batch_size=index.shape)


def composite_batch(batch_size: int, length: int, *, seed: int = 0) -> TensorDict:
    """A composition batch [B]: "complex" spin-kick windows [B, T] and "subskills" [B, 3, T] (kick, spin,
    jump), windows drawn uniformly with a fixed seed."""
    generator = torch.Generator().manual_seed(seed)

    def draw(name: str) -> TensorDict:
        windows = clip_windows(name, length)
        return windows[torch.randint(len(windows), (batch_size,), generator=generator)]

    subskills = torch.stack([draw(name) for name in SUBSKILLS], dim=1)
    return TensorDict({keys.COMPLEX: draw(COMPLEX), keys.SUBSKILLS: subskills}, batch_size=[batch_size])


def clip_episode(name: str) -> TensorDict:
    """The whole clip as one episode, a TensorDict [n_transitions] (the layout of one demonstration)."""
    return clip_windows(name, len(clip_poses(name)) - 1)[0]
