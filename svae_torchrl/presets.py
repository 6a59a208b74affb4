"""Budgets of ``scripts/reproduce.py``: which tasks, objectives, seeds, demonstrations, steps and videos a run does.

``smoke`` exercises every stage in seconds (tests); ``quick`` is the README default (both tasks, 2 seeds, every
objective, 200 steps: 3.6 minutes measured on this 2-core CPU); ``paper`` is the paper's comparison (both tasks,
5 seeds, every objective, 1500 steps; sized to fit the 60-minute budget: at 600 steps it took 18 minutes).
The expert of each skill is part of the preset: DeepMimic's shipped policy where there is one (walk, jump,
spinkick, backflip), else the clip-tracking expert with the labelled root-assist wrench.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts import SKILLS as DEEPMIMIC_SKILLS
from svae_torchrl.config import OBJECTIVES

__all__ = ["EXPERT_SPECS", "DemoSpec", "Preset", "PRESETS", "default_expert", "parse_expert"]

#: Expert specs a skill may name: the collect_demos expert, with the root-assist wrench on or off.
EXPERT_SPECS = {"deepmimic": ("deepmimic", False), "tracking": ("tracking", False),
                "tracking+assist": ("tracking", True)}


def default_expert(skill: str) -> str:
    """DeepMimic's policy for the skills it ships one for, else tracking with root assist."""
    return "deepmimic" if skill in DEEPMIMIC_SKILLS else "tracking+assist"


def parse_expert(spec: str) -> tuple[str, bool]:
    """(collect_demos expert, root assist) of an expert spec such as ``"tracking+assist"``."""
    if spec not in EXPERT_SPECS:
        raise ValueError(f"unknown expert spec {spec!r}; choose one of {', '.join(EXPERT_SPECS)}")
    return EXPERT_SPECS[spec]


@dataclass(frozen=True)
class DemoSpec:
    """How every skill's demonstrations are collected (``scripts/collect_demos.py`` options)."""

    episodes: int = 8  # episodes per skill
    time_limit: float = 10.0  # seconds per episode (30 control steps per second)
    noise_std: float = 0.0  # Gaussian action noise (action units)
    rsi: bool = True  # reference state initialisation: start each episode at a random clip phase
    seed: int = 0
    workers: int = 1  # collector processes per collect_demos call
    experts: tuple[tuple[str, str], ...] = ()  # (skill, expert spec) overrides of default_expert

    def expert_of(self, skill: str) -> str:
        return dict(self.experts).get(skill, default_expert(skill))

    def collect_config(self, skill: str) -> dict[str, object]:
        """The dataset config collect_demos records in its card for ``skill``."""
        expert, assist = parse_expert(self.expert_of(skill))
        return {"expert": expert, "root_assist": assist, "noise_std": self.noise_std, "rsi": self.rsi,
                "time_limit": self.time_limit, "seed": self.seed, "episodes": self.episodes}


@dataclass(frozen=True)
class Preset:
    """One reproduction: every (task, objective, seed) run shares the demonstrations and the training budget."""

    name: str
    tasks: tuple[str, ...] = ("spinkick", "backflip")  # composite skills of motions/catalogue.json
    objectives: tuple[str, ...] = OBJECTIVES
    seeds: tuple[int, ...] = (0, 1)
    steps: int = 300  # optimiser steps per run
    eval_interval: int = 25  # evaluation every this many steps (must divide steps: the last one is final)
    train_args: tuple[str, ...] = ()  # extra TrainConfig overrides for every run (``--key value`` pairs)
    demos: DemoSpec = field(default_factory=DemoSpec)
    workers: int = 2  # training runs in parallel (one torch thread each)
    video_seed: int = 0  # seed of the model rendered (the first finished seed if that one failed)
    video_objectives: tuple[str, ...] = ("cvae", "composition_kl")
    video_steps: int = 60  # frames per video (1/30 s each), at most the demonstration's length
    video_size: tuple[int, int] = (320, 240)  # pixels per panel (width, height)
    interpolation_points: int = 3  # panels of the latent interpolation between the first two subskills
    interpolation_objective: str = "composition_kl"  # whose model (seed video_seed) the interpolation decodes

    def __post_init__(self) -> None:
        catalogue = load_catalogue()
        for task in self.tasks:
            if task not in catalogue or not catalogue[task].subskills:
                raise ValueError(f"task {task!r} is not a composite skill of the catalogue "
                                 f"({', '.join(k for k, v in catalogue.items() if v.subskills)})")
        for objective in (*self.objectives, *self.video_objectives, self.interpolation_objective):
            if objective not in OBJECTIVES:
                raise ValueError(f"unknown objective {objective!r}; choose from {', '.join(OBJECTIVES)}")
        if not (self.tasks and self.objectives and self.seeds):
            raise ValueError("a preset needs at least one task, objective and seed")
        if self.steps < 1 or self.eval_interval < 1 or self.steps % self.eval_interval:
            raise ValueError(f"eval_interval ({self.eval_interval}) must divide steps ({self.steps})")
        if self.workers < 1 or self.video_steps < 2 or self.interpolation_points < 2:
            raise ValueError("need workers >= 1, video_steps >= 2 and interpolation_points >= 2")
        for skill, spec in self.demos.experts:
            parse_expert(spec)
            if skill not in catalogue:
                raise ValueError(f"expert given for unknown skill {skill!r}")

    def skills(self) -> tuple[str, ...]:
        """Every skill to collect: each task, then its subskills, without repeats."""
        catalogue = load_catalogue()
        return tuple(dict.fromkeys(s for t in self.tasks for s in (t, *catalogue[t].subskills)))

    def replace(self, **changes: object) -> Preset:
        return dataclasses.replace(self, **changes)


_TINY_MODEL = ("--latent_dim", "4", "--encoder_hidden", "8", "--attention_size", "8", "--wavenet_channels", "8",
               "--wavenet_dilations", "1,2", "--policy_hidden", "16", "--batch_size", "4", "--complex_window", "8",
               "--subskill_window", "8", "--eval_windows", "8", "--checkpoint_interval", "3")

PRESETS: dict[str, Preset] = {
    # Every stage, tiny: 1 task, 1 seed, 2 objectives, 6 steps, one short small video.
    "smoke": Preset("smoke", tasks=("backflip",), objectives=("cvae", "composition_kl"), seeds=(0,), steps=6,
                    eval_interval=3, train_args=_TINY_MODEL, demos=DemoSpec(episodes=2, time_limit=1.0),
                    video_objectives=("composition_kl",), video_steps=8, video_size=(96, 72),
                    interpolation_points=2),
    # README default: both tasks, 2 seeds, every objective at the default model size.
    "quick": Preset("quick", seeds=(0, 1), steps=200, eval_interval=25, demos=DemoSpec(episodes=4, workers=1)),
    # The paper's comparison: both tasks, 5 seeds, every objective, videos of every objective.
    "paper": Preset("paper", seeds=(0, 1, 2, 3, 4), steps=1500, eval_interval=100,
                    demos=DemoSpec(episodes=8, workers=2), video_objectives=OBJECTIVES, video_steps=90,
                    video_size=(480, 360), interpolation_points=5),
}
