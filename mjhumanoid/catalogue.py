"""The motion catalogue (``motions/catalogue.json``): each skill's clip and, for composite skills, subskills."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mjhumanoid.motion import is_motion_path, read_json

__all__ = ["Skill", "load_catalogue", "CATALOGUE"]

CATALOGUE = Path(__file__).resolve().parent / "motions" / "catalogue.json"  # mjhumanoid/motions -> ../motions


@dataclass(frozen=True)
class Skill:
    name: str
    clip: str  # a pybullet_data clip name or a path to a DeepMimic-format file (relative: to the catalogue's folder)
    subskills: tuple[str, ...] = ()  # for composite skills: embedding(name) ~ sum of embeddings(subskills)
    why: str = ""


def load_catalogue(path: str | Path = CATALOGUE) -> dict[str, Skill]:
    """Parse and validate the catalogue: every subskill must itself be a skill, and not composite. The file is
    read as :func:`~mjhumanoid.motion.read_json` reads (regular file, bounded depth); every defect is a
    ``ValueError`` naming it."""
    path = Path(path)
    raw = read_json(path)  # MotionFormatError (a ValueError) names the file
    if not isinstance(raw, dict) or not isinstance(raw.get("skills"), dict):
        raise ValueError(f"{path}: expected {{'skills': {{name: {{'clip': ...}}}}}}")
    raw = raw["skills"]
    skills = {}
    for name, entry in raw.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("clip"), str):
            raise ValueError(f"{path}: skill {name!r} needs a 'clip' string")
        subskills = entry.get("subskills", [])
        if not isinstance(subskills, list) or not all(isinstance(sub, str) for sub in subskills):
            raise ValueError(f"{path}: skill {name!r} has 'subskills' {subskills!r}; expected a list of names")
        clip = entry["clip"]
        if is_motion_path(clip):
            clip = str(path.parent / clip)  # an absolute path stays as it is
        skills[name] = Skill(name, clip, tuple(entry.get("subskills", ())), entry.get("why", ""))
    for skill in skills.values():
        for sub in skill.subskills:
            if sub not in skills:
                raise ValueError(f"{path}: {skill.name!r} lists unknown subskill {sub!r}")
            if skills[sub].subskills:
                raise ValueError(f"{path}: subskill {sub!r} of {skill.name!r} is itself composite")
    return skills
