"""Convert DeepMimic's humanoid3d (character + PD controller JSON) to MJCF, in MuJoCo Menagerie's layout.

Run ``python -m mjhumanoid.converter`` to regenerate ``mjhumanoid/assets/humanoid3d.xml`` from the DeepMimic
files; a test regenerates it and compares with the committed file.

Choices (each measured or taken from the reference implementation, see mjhumanoid/assets/README.md):

* z-up: positions map ``(x, y, z) -> (x, -z, y)`` (:mod:`mjhumanoid.frames`); the revolute axis z becomes -y.
* Inertia as Bullet computes it from the collision shapes (DeepMimic and pybullet both do): solid spheres and
  boxes, capsules approximated by their bounding box grown by pybullet's 1 mm collision margin. The values
  equal pybullet's ``getDynamicsInfo`` for every link.
* One motor per actuated dof, named after its joint (ball joints get ``<joint>_x``, ``_y``, ``_z``, about the
  joint's local axes), in dof order, with ``ctrlrange`` = DeepMimic's ``TorqueLim``. The PD controller is not in
  the model: :mod:`mjhumanoid.stable_pd` computes DeepMimic's stable-PD torques every physics step and writes
  them to ``ctrl``, so the torque limit clips them exactly as pybullet's ``STABLE_PD_CONTROL`` does. The gains
  are kept in ``<custom>``.
* Gravity 9.8 m/s^2, DeepMimic's and pybullet's value.
* ``noslip_iterations = 5``: Bullet solves friction as a hard constraint, MuJoCo's soft friction lets a stance
  foot creep, which turns the walking policy's heading faster than pybullet does; with the noslip pass more of
  DeepMimic's policy runs meet the transfer target (``tools/transfer_policies.py --rsi 3``; measured:
  docs/code-notes.md#converter).
* Constraint islands off (``<flag island="disable"/>``): one character is one island, so finding islands is pure
  overhead. Off, ``mj_step`` is faster, with bit-identical trajectories (measured: docs/code-notes.md#converter).
* Collisions as pybullet's URDF loader sets them: self-collision on, except between a link and its ancestors.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from xml.etree import ElementTree as ET

from mjhumanoid.character import Body, Character, load_character
from mjhumanoid.frames import vec_to_mujoco

__all__ = ["character_to_mjcf", "bullet_inertia", "default_sources", "ASSETS"]

ASSETS = Path(__file__).resolve().parent / "assets"
#: pybullet inflates every capsule's inertia box by this collision margin (metres, at the character's scale).
BULLET_CAPSULE_MARGIN = 0.001
GROUND_FRICTION = 0.9  # sliding friction of every geom and the floor, as DeepMimic and pybullet use
RGBA = "0.4706 0.549 0.6863 1"  # DeepMimic's body colour


def default_sources() -> tuple[Path, Path]:
    """DeepMimic's humanoid3d character and controller files in the shared DeepMimic data folder."""
    root = Path(os.environ.get("DEEPMIMIC_DATA", Path(__file__).resolve().parents[2] / "shared" / "deepmimic"))
    return root / "characters" / "humanoid3d.txt", root / "controllers" / "humanoid3d_ctrl.txt"


def bullet_inertia(body: Body) -> tuple[float, float, float]:
    """Principal moments (kg m^2) in DeepMimic's body axes, as Bullet computes them from the shape."""
    m = body.mass
    if body.shape == "sphere":
        r = body.params[0] / 2
        return (0.4 * m * r * r,) * 3
    if body.shape == "box":
        lx, ly, lz = body.params
    else:  # capsule along the body's y axis: Bullet uses the bounding box plus its margin
        d, length = body.params[0], body.params[1]
        lx = lz = d + 2 * BULLET_CAPSULE_MARGIN
        ly = d + length + 2 * BULLET_CAPSULE_MARGIN
    return (m / 12 * (ly * ly + lz * lz), m / 12 * (lx * lx + lz * lz), m / 12 * (lx * lx + ly * ly))


def _fmt(values) -> str:
    return " ".join(f"{v:.9g}" if abs(v) > 1e-15 else "0" for v in values)


def _geom(body: Body) -> ET.Element:
    pos = vec_to_mujoco(body.attach)
    attrs = {"name": body.name, "class": "collision", "pos": _fmt(pos)}
    if body.shape == "sphere":
        attrs.update(type="sphere", size=_fmt([body.params[0] / 2]))
    elif body.shape == "capsule":  # DeepMimic's capsule axis is the body's y, which is MuJoCo's z
        attrs.update(type="capsule", size=_fmt([body.params[0] / 2, body.params[1] / 2]))
    else:
        lx, ly, lz = body.params
        attrs.update(type="box", size=_fmt([lx / 2, lz / 2, ly / 2]))
    return ET.Element("geom", attrs)


def _inertial(body: Body) -> ET.Element:
    ixx, iyy, izz = bullet_inertia(body)
    return ET.Element(
        "inertial",
        {"pos": _fmt(vec_to_mujoco(body.attach)), "mass": _fmt([body.mass]), "diaginertia": _fmt([ixx, izz, iyy])},
    )


def _joint(char: Character, i: int) -> ET.Element | None:
    j = char.joints[i]
    if j.type == "none":
        return ET.Element("freejoint", {"name": j.name})
    if j.type == "fixed":
        return None
    attrs = {"name": j.name}
    if j.type == "spherical":
        attrs.update(type="ball", **{"class": "spherical"})
    else:  # revolute about DeepMimic's z, which is MuJoCo's -y; limits enforced as in pybullet's URDF
        (lo, hi), = j.limits
        attrs.update(type="hinge", axis="0 -1 0", range=_fmt([lo, hi]), **{"class": "revolute"})
    return ET.Element("joint", attrs)


def _ancestors(char: Character, i: int) -> list[int]:
    out, p = [], char.joints[i].parent
    while p >= 0:
        out.append(p)
        p = char.joints[p].parent
    return out


def character_to_mjcf(char: Character, root_height: float = 0.95) -> str:
    """The character MJCF (no floor, no lights: see scene.xml) as a string."""
    mj = ET.Element("mujoco", {"model": "humanoid3d"})
    ET.SubElement(mj, "compiler", {"angle": "radian", "autolimits": "true"})
    option = ET.SubElement(mj, "option", {"timestep": _fmt([1 / 240]), "integrator": "Euler",
                                          "gravity": "0 0 -9.8", "noslip_iterations": "5"})
    ET.SubElement(option, "flag", {"island": "disable"})
    default = ET.SubElement(ET.SubElement(mj, "default"), "default", {"class": "humanoid3d"})
    ET.SubElement(default, "joint", {"armature": "0", "frictionloss": "0", "limited": "false"})
    ET.SubElement(default, "geom", {"friction": _fmt([GROUND_FRICTION, 0.005, 0.0001]), "rgba": RGBA})
    ET.SubElement(ET.SubElement(default, "default", {"class": "spherical"}), "joint", {"type": "ball"})
    revolute = ET.SubElement(default, "default", {"class": "revolute"})
    ET.SubElement(revolute, "joint", {"type": "hinge", "limited": "true"})
    ET.SubElement(ET.SubElement(default, "default", {"class": "collision"}), "geom", {"condim": "3", "group": "0"})

    world = ET.SubElement(mj, "worldbody")
    elements: dict[int, ET.Element] = {}
    for i, (j, b) in enumerate(zip(char.joints, char.bodies)):
        parent = world if j.parent < 0 else elements[j.parent]
        pos = [0.0, 0.0, root_height] if j.parent < 0 else vec_to_mujoco(j.attach)
        attrs = {"name": j.name, "pos": _fmt(pos)}
        if j.parent < 0:
            attrs["childclass"] = "humanoid3d"
        el = ET.SubElement(parent, "body", attrs)
        el.append(_inertial(b))
        joint = _joint(char, i)
        if joint is not None:
            el.append(joint)
        el.append(_geom(b))
        elements[i] = el

    actuator = ET.SubElement(mj, "actuator")
    for j in char.joints:
        limit = _fmt([-j.torque_limit, j.torque_limit])
        if j.type == "spherical":
            for axis, gear in zip("xyz", ("1 0 0 0 0 0", "0 1 0 0 0 0", "0 0 1 0 0 0")):
                ET.SubElement(actuator, "motor", {"name": f"{j.name}_{axis}", "joint": j.name, "gear": gear,
                                                  "ctrlrange": limit})
        elif j.type == "revolute":
            ET.SubElement(actuator, "motor", {"name": j.name, "joint": j.name, "ctrlrange": limit})

    custom = ET.SubElement(mj, "custom")
    ET.SubElement(custom, "text", {"name": "deepmimic_joints", "data": " ".join(char.names)})
    for name, values in (
        ("deepmimic_diff_weight", [j.diff_weight for j in char.joints]),
        ("deepmimic_end_effectors", [i for i, j in enumerate(char.joints) if j.is_end_effector]),
        ("deepmimic_torque_limit", [j.torque_limit for j in char.joints]),
        ("deepmimic_kp", [j.kp for j in char.joints]),
        ("deepmimic_kd", [j.kd for j in char.joints]),
    ):
        ET.SubElement(custom, "numeric", {"name": name, "size": str(len(values)), "data": _fmt(values)})

    contact = ET.SubElement(mj, "contact")
    for i in range(len(char.joints)):
        for a in _ancestors(char, i)[1:]:  # MuJoCo already skips parent-child pairs
            ET.SubElement(contact, "exclude", {"name": f"{char.joints[a].name}_{char.joints[i].name}",
                                               "body1": char.joints[a].name, "body2": char.joints[i].name})
    ET.indent(mj, space="  ")
    header = (
        "<!-- humanoid3d: DeepMimic's humanoid character converted to MuJoCo by mjhumanoid.converter.\n"
        "     Generated file: do not edit; run `python -m mjhumanoid.converter` to regenerate. -->\n"
    )
    return header + ET.tostring(mj, encoding="unicode") + "\n"


def main() -> None:
    character, controller = default_sources()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--character", type=Path, default=character)
    parser.add_argument("--controller", type=Path, default=controller)
    parser.add_argument("--out", type=Path, default=ASSETS / "humanoid3d.xml")
    args = parser.parse_args()
    args.out.write_text(character_to_mjcf(load_character(args.character, args.controller)))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
