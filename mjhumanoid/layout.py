"""Where each DeepMimic joint lives in a DeepMimic pose vector, in MuJoCo's qpos/qvel, and in the action.

MuJoCo numbers bodies depth-first in the order of the MJCF tree (root, chest, neck, shoulders, ..., hips), while
DeepMimic numbers them by joint id (root, chest, neck, right hip, ...). Every conversion between the two goes
through the index arrays built here, once, from the compiled model and the DeepMimic metadata the converter
stores in it (``<custom>``: joint order, reward weights, end effectors, torque limits).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import mujoco
import numpy as np

__all__ = ["Layout"]


def _custom_text(model: mujoco.MjModel, name: str) -> str:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXT, name)
    if i < 0:
        raise ValueError(f"model has no custom text {name!r}: is it mjhumanoid's humanoid3d?")
    adr, size = model.text_adr[i], model.text_size[i]
    return bytes(model.text_data[adr : adr + size]).decode().rstrip("\x00")


def _custom_numeric(model: mujoco.MjModel, name: str) -> np.ndarray:
    return np.array(model.numeric(name).data, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Layout:
    """Index maps for the humanoid in one compiled model. Arrays are indexed by DeepMimic joint id."""

    names: tuple[str, ...]  # DeepMimic joint (= body) names in DeepMimic order
    kinds: tuple[str, ...]  # "free", "ball", "hinge" or "fixed"
    body_id: np.ndarray  # MuJoCo body id of each DeepMimic link
    qpos_adr: np.ndarray  # first qpos index of each joint (-1 if fixed)
    dof_adr: np.ndarray  # first dof index (-1 if fixed)
    diff_weight: np.ndarray  # reward weight of each joint, normalised to sum 1 (DeepMimic's DiffWeight)
    end_effectors: tuple[int, ...]  # DeepMimic ids of the end-effector links
    torque_limit: np.ndarray  # N m per joint
    kp: np.ndarray  # PD stiffness per joint
    kd: np.ndarray  # PD damping per joint

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> Layout:
        names = tuple(_custom_text(model, "deepmimic_joints").split())
        kinds, body_id, qpos_adr, dof_adr = [], [], [], []
        kind_of = {mujoco.mjtJoint.mjJNT_FREE: "free", mujoco.mjtJoint.mjJNT_BALL: "ball",
                   mujoco.mjtJoint.mjJNT_HINGE: "hinge"}
        for name in names:
            b = model.body(name)
            body_id.append(b.id)
            if b.jntnum[0] == 0:
                kinds.append("fixed")
                qpos_adr.append(-1)
                dof_adr.append(-1)
            else:
                j = model.jnt(int(b.jntadr[0]))
                kinds.append(kind_of[int(j.type[0])])
                qpos_adr.append(int(j.qposadr[0]))
                dof_adr.append(int(j.dofadr[0]))
        weights = _custom_numeric(model, "deepmimic_diff_weight")
        return cls(
            names=names,
            kinds=tuple(kinds),
            body_id=np.array(body_id),
            qpos_adr=np.array(qpos_adr),
            dof_adr=np.array(dof_adr),
            diff_weight=weights / weights.sum(),
            end_effectors=tuple(int(i) for i in _custom_numeric(model, "deepmimic_end_effectors")),
            torque_limit=_custom_numeric(model, "deepmimic_torque_limit"),
            kp=_custom_numeric(model, "deepmimic_kp"),
            kd=_custom_numeric(model, "deepmimic_kd"),
        )

    def of_kind(self, kind: str) -> np.ndarray:
        """DeepMimic ids of the joints of one kind, in DeepMimic order."""
        return np.array([i for i, k in enumerate(self.kinds) if k == kind], dtype=np.int64)

    @cached_property
    def actuated(self) -> np.ndarray:
        """DeepMimic ids of the joints that take a PD target (ball and hinge), in DeepMimic order."""
        return np.array([i for i, k in enumerate(self.kinds) if k in ("ball", "hinge")], dtype=np.int64)

    def _packed(self, widths: dict[str, int], start: int) -> dict[int, np.ndarray]:
        out, k = {}, start
        for i in self.actuated:
            w = widths[self.kinds[i]]
            out[int(i)] = np.arange(k, k + w)
            k += w
        return out

    @cached_property
    def dm_pose(self) -> dict[int, np.ndarray]:
        """Joint id -> indices into a DeepMimic pose vector (a clip frame without its duration)."""
        return self._packed({"ball": 4, "hinge": 1}, 7)

    @cached_property
    def action(self) -> dict[int, np.ndarray]:
        """Joint id -> indices into DeepMimic's action (angle-axis per ball joint, angle per hinge)."""
        return self._packed({"ball": 4, "hinge": 1}, 0)

    @property
    def action_size(self) -> int:
        return sum(len(v) for v in self.action.values())

    @property
    def pose_size(self) -> int:
        return 7 + sum(len(v) for v in self.dm_pose.values())

    @cached_property
    def nv(self) -> int:
        return 6 + sum(len(self.qvel_index(int(i))) for i in self.actuated)

    def qpos_index(self, joint: int) -> np.ndarray:
        width = {"free": 7, "ball": 4, "hinge": 1}[self.kinds[joint]]
        return np.arange(self.qpos_adr[joint], self.qpos_adr[joint] + width)

    def qvel_index(self, joint: int) -> np.ndarray:
        width = {"free": 6, "ball": 3, "hinge": 1}[self.kinds[joint]]
        return np.arange(self.dof_adr[joint], self.dof_adr[joint] + width)
