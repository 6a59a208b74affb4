"""Demonstrations stage: ``python -m svae_torchrl.rl.collect --config FILE`` (a :class:`CollectConfig`) once per
(expert, root assist, time limit) group of missing skills.

A skill already in the dataset card with the preset's config is reused as it is; one collected with another
config is an error (the card is the record of what produced the data). After collection every training window
must fit the longest episode of its skill, so short expert episodes fail here, before any training.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path

from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts.acting import expert_weights_sha256
from mjhumanoid.tasks import CONTROL_TIMESTEP
from svae_torchrl.config_cli import write_config_file
from svae_torchrl.reproduce.presets import Preset, parse_expert
from svae_torchrl.rl.collect import CollectConfig
from svae_torchrl.rl.data import CARD, WEIGHTS_DIGEST, collected_with, read_card, reuse_problem

__all__ = ["collect", "check_windows", "dataset_notes"]

COLLECT_MODULE = "svae_torchrl.rl.collect"  # run as python -m, so an installed package needs no checkout


def _missing(root: Path, preset: Preset) -> list[str]:
    card = read_card(root)["skills"] if (root / CARD).is_file() else {}
    missing = []
    for skill in preset.skills():
        want, have = preset.demos.collect_config(skill), card.get(skill)
        if have is None:
            missing.append(skill)
        elif problem := reuse_problem(have, want, expert_weights_sha256(want["expert"], skill)):
            raise ValueError(f"{root}: {skill!r} {problem}, but the preset asks for those; use another --out or "
                             "--demos")
    return missing


def collect(root: Path, preset: Preset, env: Mapping[str, str]) -> list[str]:
    """Collect the preset's skills missing from ``root``; returns the skills collected now."""
    missing = _missing(root, preset)
    groups: dict[tuple[str, bool, float], list[str]] = {}
    for skill in missing:  # one call per (expert, assist, time limit): non-looping clips end with the clip
        key = (*parse_expert(preset.demos.expert_of(skill)), preset.demos.time_limit_of(skill))
        groups.setdefault(key, []).append(skill)
    spec = preset.demos
    for (expert, assist, time_limit), skills in groups.items():
        config = CollectConfig(**preset.demos.collect_config(skills[0]))  # the same for every skill of the group
        with tempfile.TemporaryDirectory() as folder:
            path = write_config_file(config, Path(folder) / "collect.json")
            cmd = [sys.executable, "-m", COLLECT_MODULE, "--out", str(root), "--skills", *skills, "--config",
                   str(path), "--workers", str(spec.workers)]
            print(f"[demos] {', '.join(skills)}: {expert}{' + root assist' if assist else ''}, {spec.episodes} "
                  f"episodes of at most {time_limit:.2f} s", flush=True)
            code = subprocess.run(cmd, env=dict(env)).returncode
            if code:
                raise RuntimeError(f"collecting {', '.join(skills)} failed (exit {code}): {' '.join(cmd)}")
    if not missing:
        print(f"[demos] skip: every skill is in {root / CARD} already", flush=True)
    return missing


def check_windows(root: Path, task: str, complex_window: int, subskill_window: int) -> None:
    """Raise if a skill's longest episode is shorter than the window its runs sample from it."""
    card = read_card(root)["skills"]
    windows = [(task, complex_window)] + [(s, subskill_window) for s in load_catalogue()[task].subskills]
    for skill, window in windows:
        longest = max(card[skill]["lengths"])
        if longest < window:
            raise ValueError(f"{skill}: the longest {card[skill]['expert']} demonstration is {longest} steps, "
                             f"shorter than the {window}-step training window; collect longer episodes or pass "
                             f"smaller complex_window / subskill_window with --train KEY=VALUE")


def _caveat(card: dict) -> str:
    """The warning a reader needs: demos from an expert that falls, or that needs the non-physical assist."""
    out = []
    if card["falls"]:
        out.append(f"its expert FALLS in {card['falls']} of {len(card['lengths'])} episodes (the last "
                   "fall_margin steps of those are cut before training and evaluation)")
    if card["root_assist"]:
        out.append("its expert NEEDS THE ROOT ASSIST (a non-physical wrench) to stay up")
    return (" Caveat: " + "; ".join(out) + ".") if out else ""


def _noise(card: dict) -> str:
    """The action noise's std with its unit."""
    per_entry = collected_with(card)["noise_scale"] == "a_norm" and card["noise_std"]
    return f"{card['noise_std']:g}" + (" x DeepMimic's action-normaliser std per entry" if per_entry else "")


def _stored(card: dict) -> str:
    """Which action the dataset stores, where noise makes it matter."""
    if not card["noise_std"]:
        return ""
    stored = collected_with(card)["stored_action"]
    return " (stored: the expert's clean action)" if stored == "expert" else " (stored: the noisy executed action)"


def _weights(card: dict) -> str:
    """Which weights acted: a network expert's digest, or that the card predates recording it."""
    if WEIGHTS_DIGEST not in card:
        return ", weights not recorded (collected before cards named them)" if card["expert"] != "tracking" else ""
    digest = card[WEIGHTS_DIGEST]
    return f", weights sha256 {digest[:12]}" if digest is not None else ""


def dataset_notes(root: Path, skills: tuple[str, ...]) -> list[str]:
    """One sentence per skill: which expert (and root assist) produced its dataset, and how it went."""
    card = read_card(root)["skills"]
    notes = []
    for skill in skills:
        c = card[skill]
        assist = (f"with the labelled root-assist wrench (mean {c['mean_root_assist_force_N']:.0f} N, "
                  f"{c['mean_root_assist_torque_Nm']:.0f} N m)") if c["root_assist"] else "without root assist"
        lengths = c["lengths"]
        mean_s = sum(lengths) / len(lengths) * CONTROL_TIMESTEP
        notes.append(f"{skill}: expert {c['expert']}{_weights(c)} {assist}; {len(lengths)} episodes of "
                     f"{min(lengths)}-{max(lengths)} steps (mean {mean_s:.2f} s of "
                     f"{c['time_limit']:.2f} s), {c['falls']} falls, mean reward {c['mean_reward']:.3f}, "
                     f"seed {c['seed']}, action noise {_noise(c)}{_stored(c)}." + _caveat(c))
    return notes
