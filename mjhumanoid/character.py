"""DeepMimic's character (skeleton + body shapes) and PD controller files, parsed and validated.

The character file is the source of truth for the humanoid: link lengths, shapes, masses, limits and torque
limits. The controller file adds the PD gains. Both are DeepMimic's JSON formats; see
``DeepMimic/data/characters/humanoid3d.txt`` and ``DeepMimic/data/controllers/humanoid3d_ctrl.txt``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Joint", "Body", "Character", "load_character", "JOINT_TYPES", "SHAPES"]

#: DeepMimic joint type -> degrees of freedom it adds (root "none" is MuJoCo's free joint).
JOINT_TYPES = {"none": 6, "spherical": 3, "revolute": 1, "fixed": 0}
SHAPES = ("sphere", "capsule", "box")


class CharacterFormatError(ValueError):
    """A DeepMimic character or controller file that cannot describe a humanoid."""


@dataclass(frozen=True)
class Joint:
    """One DeepMimic joint: the frame a link hangs from, in its parent's frame (y-up, metres)."""

    name: str
    type: str
    parent: int
    attach: tuple[float, float, float]
    limits: tuple[tuple[float, float], ...]  # per dof (low, high), radians; empty for root/fixed
    torque_limit: float  # N m
    kp: float  # PD stiffness, N m / rad
    kd: float  # PD damping, N m s / rad
    is_end_effector: bool
    diff_weight: float  # weight of this joint in the imitation reward (before normalisation)


@dataclass(frozen=True)
class Body:
    """One rigid link's collision shape and mass, in its joint's frame (y-up, metres, kg)."""

    name: str
    shape: str
    mass: float
    attach: tuple[float, float, float]
    params: tuple[float, float, float]  # sphere: diameter; capsule: diameter, cylinder length; box: full sizes
    enable_fall_contact: bool


@dataclass(frozen=True)
class Character:
    """A parsed DeepMimic character: joints and bodies in DeepMimic order (joint i carries body i)."""

    joints: tuple[Joint, ...]
    bodies: tuple[Body, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)


def _number(record: dict, key: str, where: str, default: float | None = None) -> float:
    value = record.get(key, default)
    if value is None:
        raise CharacterFormatError(f"{where}: missing '{key}'")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CharacterFormatError(f"{where}: '{key}' must be a finite number, got {value!r}")
    return float(value)


def _read_json(path: Path) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as err:
        raise CharacterFormatError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(data, dict):
        raise CharacterFormatError(f"{path}: expected a JSON object at the top level")
    return data


def load_character(character_file: str | Path, controller_file: str | Path) -> Character:
    """Parse and validate a DeepMimic character file and its PD controller file."""
    character_file, controller_file = Path(character_file), Path(controller_file)
    char = _read_json(character_file)
    ctrl = _read_json(controller_file)
    try:
        joint_records = char["Skeleton"]["Joints"]
        body_records = char["BodyDefs"]
        pd_records = ctrl["PDControllers"]
    except (KeyError, TypeError) as err:
        raise CharacterFormatError(f"{character_file} / {controller_file}: missing section {err}") from err
    if not (len(joint_records) == len(body_records) == len(pd_records)):
        raise CharacterFormatError(
            f"{character_file}: {len(joint_records)} joints, {len(body_records)} bodies and "
            f"{len(pd_records)} PD controllers; DeepMimic needs one of each per link"
        )

    joints, bodies = [], []
    for i, (jr, br, pr) in enumerate(zip(joint_records, body_records, pd_records)):
        where = f"{character_file} joint {i}"
        jtype = jr.get("Type")
        if jtype not in JOINT_TYPES:
            raise CharacterFormatError(f"{where}: unknown joint type {jtype!r} (known: {sorted(JOINT_TYPES)})")
        parent = int(_number(jr, "Parent", where))
        if (i == 0) != (parent == -1) or parent >= i:
            raise CharacterFormatError(f"{where}: parent {parent} must precede it (and only the root has -1)")
        if (jtype == "none") != (i == 0):
            raise CharacterFormatError(f"{where}: only the first joint may be the free root")
        ndof = {"spherical": 3, "revolute": 1}.get(jtype, 0)
        limits = tuple(
            (_number(jr, f"LimLow{k}", where), _number(jr, f"LimHigh{k}", where)) for k in range(ndof)
        )
        if any(lo > hi for lo, hi in limits):
            raise CharacterFormatError(f"{where}: a lower limit exceeds its upper limit: {limits}")
        if pr.get("Name") != jr.get("Name") or br.get("Name") != jr.get("Name"):
            raise CharacterFormatError(f"{where}: joint, body and PD controller names differ")
        joints.append(
            Joint(
                name=str(jr["Name"]),
                type=jtype,
                parent=parent,
                attach=tuple(_number(jr, f"Attach{a}", where) for a in "XYZ"),
                limits=limits,
                torque_limit=_number(jr, "TorqueLim", where, 0.0),
                kp=_number(pr, "Kp", f"{controller_file} controller {i}"),
                kd=_number(pr, "Kd", f"{controller_file} controller {i}"),
                is_end_effector=bool(_number(jr, "IsEndEffector", where, 0.0)),
                diff_weight=_number(jr, "DiffWeight", where, 0.0),
            )
        )
        bwhere = f"{character_file} body {i}"
        shape = br.get("Shape")
        if shape not in SHAPES:
            raise CharacterFormatError(f"{bwhere}: unknown shape {shape!r} (known: {SHAPES})")
        params = tuple(_number(br, f"Param{k}", bwhere) for k in range(3))
        mass = _number(br, "Mass", bwhere)
        if mass <= 0 or min(params) <= 0:
            raise CharacterFormatError(f"{bwhere}: mass and sizes must be positive")
        if any(_number(br, f"AttachTheta{a}", bwhere, 0.0) != 0.0 for a in "XYZ") or any(
            _number(jr, f"AttachTheta{a}", where, 0.0) != 0.0 for a in "XYZ"
        ):
            raise CharacterFormatError(f"{bwhere}: rotated attachments are not supported")
        bodies.append(
            Body(
                name=str(br["Name"]),
                shape=shape,
                mass=mass,
                attach=tuple(_number(br, f"Attach{a}", bwhere) for a in "XYZ"),
                params=params,
                enable_fall_contact=bool(_number(br, "EnableFallContact", bwhere, 0.0)),
            )
        )
    return Character(joints=tuple(joints), bodies=tuple(bodies))
