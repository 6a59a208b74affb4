"""Budgets of ``svae-reproduce``: which tasks, objectives, seeds, demonstrations, steps and videos a run does.

``smoke`` exercises every stage in seconds (tests); ``quick`` is the README default, the paper's experiment
(section 4: eqs. 1, 6 and 7 trained on the subskills, 5 seeds, both tasks; its wall time is in docs/reproduce.md);
``paper`` is the same at more seeds and steps; ``extensions`` runs our protocols beyond the paper (training on
the complex skill, zero-shot, bootstrap, the composition KL); ``sweep`` sweeps lambda.
The expert of each skill is part of the preset (:func:`default_expert`): the policy fine-tuned in mjhumanoid where
one is shipped, else DeepMimic's (walk, jump, spinkick, backflip), else the clip-tracking expert held up by the
labelled root-assist wrench, a diagnostic stand-in.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts import SKILLS as DEEPMIMIC_SKILLS
from mjhumanoid.experts import finetuned_skills
from mjhumanoid.motion import clip_path
from svae_torchrl.config_cli import override
from svae_torchrl.cvae.config import OBJECTIVES, TrainConfig
from svae_torchrl.rl.data import STORED_ACTIONS
from svae_torchrl.rl.envs import NOISE_SCALES

__all__ = ["EXPERT_SPECS", "NOISY_DEMOS", "PAPER_OBJECTIVES", "PROTOCOLS", "DemoSpec", "LearningSpeedSpec", "Preset",
           "PRESETS", "default_expert", "parse_expert"]

#: Eq. 1, eq. 6 and eq. 7: the three sets of VAEs of the paper's experiment (section 4).
PAPER_OBJECTIVES = ("cvae", "variational_mi", "nonvariational_mi")
PROTOCOLS = ("paper", "main", "zeroshot", "bootstrap")

#: Expert specs a skill may name: the svae-collect expert, with the root-assist wrench on or off.
EXPERT_SPECS = {"deepmimic_finetuned": ("deepmimic_finetuned", False), "deepmimic": ("deepmimic", False),
                "tracking": ("tracking", False), "tracking+assist": ("tracking", True)}


def default_expert(skill: str) -> str:
    """The shipped expert that stands on its own: the policy fine-tuned in mjhumanoid where one is shipped
    (:func:`~mjhumanoid.experts.finetuned_skills`, read at call time), else DeepMimic's; else the tracker with the
    root assist, a labelled diagnostic (a non-physical wrench holds the character up; the dataset card says so)."""
    if skill in finetuned_skills():
        return "deepmimic_finetuned"
    return "deepmimic" if skill in DEEPMIMIC_SKILLS else "tracking+assist"


def parse_expert(spec: str) -> tuple[str, bool]:
    """(svae-collect expert, root assist) of an expert spec such as ``"tracking+assist"``."""
    if spec not in EXPERT_SPECS:
        raise ValueError(f"unknown expert spec {spec!r}; choose one of {', '.join(EXPERT_SPECS)}")
    return EXPERT_SPECS[spec]


@dataclass(frozen=True)
class DemoSpec:
    """How every skill's demonstrations are collected (``svae-collect`` options)."""

    episodes: int = 8  # episodes per skill
    time_limit: float = 10.0  # seconds per episode (30 control steps per second)
    noise_std: float = 0.0  # Gaussian noise on the executed action (units: noise_scale)
    noise_scale: str = "action"  # "action" (action units) or "a_norm" (DeepMimic's per-entry action std)
    stored_action: str = "executed"  # what the datasets store: the executed action, or the expert's clean one
    rsi: bool = True  # reference state initialisation: start each episode at a random clip phase
    end_with_clip: bool = True  # a non-looping clip's episodes end where it ends (kick), as its expert was trained
    seed: int = 0
    workers: int = 1  # collector processes per svae-collect call
    experts: tuple[tuple[str, str], ...] = ()  # (skill, expert spec) overrides of default_expert

    def __post_init__(self) -> None:
        if not self.noise_std >= 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}")
        if self.noise_scale not in NOISE_SCALES:
            raise ValueError(f"unknown noise_scale {self.noise_scale!r}; choose one of {', '.join(NOISE_SCALES)}")
        if self.stored_action not in STORED_ACTIONS:
            raise ValueError(f"unknown stored_action {self.stored_action!r}; choose one of "
                             f"{', '.join(STORED_ACTIONS)}")

    def expert_of(self, skill: str) -> str:
        return dict(self.experts).get(skill, default_expert(skill))

    def time_limit_of(self, skill: str) -> float:
        """``time_limit``, or the clip's duration when the clip does not loop (kick): its episodes end where
        the clip ends instead of standing still after it."""
        loop, duration = clip_timing(load_catalogue()[skill].clip)
        return self.time_limit if loop == "wrap" else min(self.time_limit, duration)

    def collect_config(self, skill: str) -> dict[str, object]:
        """The dataset config svae-collect records in its card for ``skill``."""
        expert, assist = parse_expert(self.expert_of(skill))
        return {"expert": expert, "root_assist": assist, "noise_std": self.noise_std,
                "noise_scale": self.noise_scale, "stored_action": self.stored_action,
                "end_with_clip": self.end_with_clip, "rsi": self.rsi,
                "time_limit": self.time_limit_of(skill),
                "seed": self.seed, "episodes": self.episodes}


CLOSED_LOOP_ARMS = ("tracking", "composition")


@dataclass(frozen=True)
class ClosedLoopSpec:
    """The closed-loop stage (svae_torchrl/reproduce/closed_loop_stage.py): for each ``seeds`` run of every
    objective of the primary protocol, the policy decoder fitted by DART and ``rounds`` DAgger rounds
    (``dagger_starts`` starts, ``steps`` Adam steps per fit), then run from ``starts`` held-out RSI starts of
    ``seconds``. Arms: ``tracking`` fits it on the complex skill and asks for the complex skill (the NPMP-style
    test of the skill space); ``composition`` fits it on the skills the run trained on (the subskills in the
    paper protocol) and asks for the complex skill and each subskill (the composition claim in physics)."""

    arms: tuple[str, ...] = CLOSED_LOOP_ARMS
    seeds: tuple[int, ...] = (0,)
    starts: int = 20
    seconds: float = 4.0
    rounds: int = 4
    dagger_starts: int = 32
    steps: int = 1000

    def __post_init__(self) -> None:
        if not self.arms or any(a not in CLOSED_LOOP_ARMS for a in self.arms):
            raise ValueError(f"closed-loop arms must be some of {', '.join(CLOSED_LOOP_ARMS)}, got {self.arms}")
        if not self.seeds or min(self.starts, self.dagger_starts, self.steps) < 1 or self.rounds < 0:
            raise ValueError(f"need seeds, starts, dagger_starts, steps >= 1 and rounds >= 0, got {self}")
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"seconds must be finite and > 0, got {self.seconds}")


@dataclass(frozen=True)
class LearningSpeedSpec:
    """The learning-speed stage (svae_torchrl/reproduce/learning_speed.py): for each ``seeds`` run of the paper
    protocol and each task, PPO on the complex skill for ``frames`` (rounded up to whole batches of
    ``frames_per_batch``, ``envs`` humanoids) from every objective's subskill-fitted policy at the composed z, the
    z-free policy fitted on the same subskills and the same network from scratch; evaluated every
    ``eval_interval`` iterations from ``eval_starts`` seeded starts of ``eval_seconds``; ``target``: the fraction of
    the expert's score from the same starts that counts as learned."""

    tasks: tuple[str, ...] = ("spinkick",)
    seeds: tuple[int, ...] = (0, 1, 2)
    frames: int = 409_600
    frames_per_batch: int = 4096
    envs: int = 32
    actor_lr: float = 5e-5
    critic_lr: float = 1e-4
    critic_warmup: int = 3
    exploration_rate: float = 1.0
    eval_interval: int = 5
    eval_starts: int = 8
    eval_seconds: float = 4.0
    target: float = 0.8
    workers: int = 3  # jobs at once: a job's collector and learner take turns, so 3 keep 2 cores busy

    def __post_init__(self) -> None:
        if not self.tasks or not self.seeds or min(self.frames, self.frames_per_batch, self.envs, self.eval_interval,
                                                   self.eval_starts, self.workers) < 1:
            raise ValueError(f"need tasks, seeds and positive frames, batches, envs and evaluations, got {self}")
        if self.frames_per_batch % self.envs:
            raise ValueError(f"frames_per_batch ({self.frames_per_batch}) must divide among {self.envs} envs")
        if not 0 < self.target <= 1.5:
            raise ValueError(f"target must be in (0, 1.5] (a fraction of the expert's score), got {self.target}")

    def iterations(self) -> int:
        """PPO iterations of the budget: whole batches, at least ``frames``."""
        return -(-self.frames // self.frames_per_batch)


def clip_timing(clip: str) -> tuple[str, float]:
    """(loop mode, duration in seconds) of a DeepMimic clip file: "wrap" clips repeat, "none" clips end."""
    data = json.loads(clip_path(clip).read_text())
    return data["Loop"], float(sum(frame[0] for frame in data["Frames"][:-1]))


def cycle_steps(clip: str, hz: int = 30) -> int:
    """Control steps of one cycle of the clip (rounded up)."""
    return math.ceil(clip_timing(clip)[1] * hz - 1e-9)


@dataclass(frozen=True)
class Preset:
    """One reproduction: every (task, objective, seed) run shares the demonstrations and the training budget."""

    name: str
    tasks: tuple[str, ...] = ("spinkick", "backflip")  # composite skills of motions/catalogue.json
    objectives: tuple[str, ...] = OBJECTIVES
    seeds: tuple[int, ...] = (0, 1)
    steps: int = 300  # optimiser steps per run
    eval_interval: int = 25  # evaluation every this many steps (must divide steps: the last one is final)
    train: Mapping[str, object] = field(default_factory=dict)  # TrainConfig fields set for every run
    # {objective: {TrainConfig field: value}} on top of ``train`` for that objective's runs, e.g. its own lambda
    # (a sweep's lambdas still override it)
    objective_train: Mapping[str, Mapping[str, object]] = field(default_factory=dict)
    demos: DemoSpec = field(default_factory=DemoSpec)
    workers: int = 2  # training runs in parallel (one torch thread each)
    video_seed: int = 0  # seed of the model rendered (the first finished seed if that one failed)
    video_objectives: tuple[str, ...] = ("cvae", "composition_kl")
    video_steps: int = 60  # frames per video (1/30 s each), at most the demonstration's length
    video_size: tuple[int, int] = (320, 240)  # pixels per panel (width, height)
    interpolation_points: int = 3  # panels of the latent interpolation between the first two subskills
    interpolation_objective: str = "composition_kl"  # whose model (seed video_seed) the interpolation decodes
    # The protocols run: "paper" (the paper's section 4: eq. 1, 6 and 7 trained on the subskills, the complex
    # demos entering only through tau~ generated from their posterior; Figure 3 = held-out complex-demo
    # generation error over training; each seed its own episode split), and our extensions: "main" (train on
    # the task), "zeroshot" (train on the subskills only; decode the sum of their embeddings against held-out
    # complex demos), "bootstrap" (start from the zero-shot run's selected weights, train on the task, count
    # iterations to the threshold).
    protocols: tuple[str, ...] = ("main", "zeroshot", "bootstrap")
    protocol_steps: int = 0  # optimiser steps of zero-shot and bootstrap runs (0: steps)
    #: composition_kl's term is defined on complex demos, so it has no subskill-only (zero-shot) form.
    zeroshot_objectives: tuple[str, ...] = ("cvae", "variational_mi", "nonvariational_mi")
    #: The paper protocol's three sets of VAEs (eq. 1, eq. 6, eq. 7), those of ``objectives``.
    paper_objectives: tuple[str, ...] = PAPER_OBJECTIVES
    threshold: float = 1.0  # bootstrap: iterations until held-out normalised generation MSE <= this
    lambdas: tuple[float, ...] = ()  # lambda sweep: each shaping objective at each of these (() = the default)
    windows: tuple[tuple[str, int], ...] = ()  # per-task complex window (transitions), overriding train
    closed_loop: ClosedLoopSpec | None = None  # the closed-loop stage (None: not run)
    learning_speed: LearningSpeedSpec | None = None  # the learning-speed stage (None: not run; needs closed_loop)

    def __post_init__(self) -> None:
        catalogue = load_catalogue()
        for task in self.tasks:
            if task not in catalogue or not catalogue[task].subskills:
                raise ValueError(f"task {task!r} is not a composite skill of the catalogue "
                                 f"({', '.join(k for k, v in catalogue.items() if v.subskills)})")
        if self.learning_speed is not None:
            if "paper" not in self.protocols or self.closed_loop is None:
                raise ValueError("the learning-speed stage starts from the paper protocol's runs with the "
                                 "closed-loop stage's DAgger settings: it needs both")
            if stray := [t for t in self.learning_speed.tasks if t not in self.tasks]:
                raise ValueError(f"learning-speed tasks {stray} are not tasks of the preset")
        for objective in (*self.objectives, *self.video_objectives, self.interpolation_objective,
                          *self.objective_train):
            if objective not in OBJECTIVES:
                raise ValueError(f"unknown objective {objective!r}; choose from {', '.join(OBJECTIVES)}")
        if not (self.tasks and self.objectives and self.seeds):
            raise ValueError("a preset needs at least one task, objective and seed")
        if self.steps < 1 or self.eval_interval < 1 or self.steps % self.eval_interval:
            raise ValueError(f"eval_interval ({self.eval_interval}) must divide steps ({self.steps})")
        unknown = set(self.protocols) - set(PROTOCOLS)
        if unknown or not {"main", "paper"} & set(self.protocols) or (
                {"zeroshot", "bootstrap"} & set(self.protocols) and "main" not in self.protocols) or (
                "bootstrap" in self.protocols and "zeroshot" not in self.protocols):
            raise ValueError(f"protocols must include 'paper' or 'main'; 'zeroshot' needs 'main', and 'bootstrap' "
                             f"needs 'zeroshot'; got {self.protocols}")
        if "paper" in self.protocols and not self.paper_runs():
            raise ValueError(f"the paper protocol trains {', '.join(self.paper_objectives)}; none is among the "
                             f"objectives {', '.join(self.objectives)}")
        if self.workers < 1 or self.video_steps < 2 or self.interpolation_points < 2:
            raise ValueError("need workers >= 1, video_steps >= 2 and interpolation_points >= 2")
        if self.closed_loop is not None and not set(self.closed_loop.seeds) <= set(self.seeds):
            raise ValueError(f"closed-loop seeds {self.closed_loop.seeds} must be among the seeds {self.seeds}")
        for overrides in (self.train, *self.objective_train.values()):
            override(TrainConfig(), overrides)  # an unknown field or a bad value fails here, naming it
        for skill, spec in self.demos.experts:
            parse_expert(spec)
            if skill not in catalogue:
                raise ValueError(f"expert given for unknown skill {skill!r}")

    def paper_runs(self) -> tuple[str, ...]:
        """The objectives the paper protocol trains: :attr:`paper_objectives` among :attr:`objectives`."""
        return tuple(o for o in self.paper_objectives if o in self.objectives)

    def primary_protocol(self) -> str:
        """The protocol whose runs the tables, the held-out figure and the videos show: "main" if run, else
        "paper"."""
        return "main" if "main" in self.protocols else "paper"

    def skills(self) -> tuple[str, ...]:
        """Every skill to collect: each task, then its subskills, without repeats."""
        catalogue = load_catalogue()
        return tuple(dict.fromkeys(s for t in self.tasks for s in (t, *catalogue[t].subskills)))

    def control_subskills(self, task: str) -> tuple[str, ...]:
        """The zero-shot control of ``task``: the other tasks' subskills that are not its own (a wrong set)."""
        catalogue = load_catalogue()
        own = {task, *catalogue[task].subskills}
        return tuple(dict.fromkeys(s for t in self.tasks if t != task for s in catalogue[t].subskills
                                   if s not in own))

    def replace(self, **changes: object) -> Preset:
        return dataclasses.replace(self, **changes)


#: The demonstrations' action noise in the quick and sweep presets: 0.02 x DeepMimic's action-normaliser std per
#: entry (0.4 x its exploration noise). With it a window's future is more than a function of its first state, so
#: there is something for z to encode; it is a little past the level where the experts start to fall more
#: (falls in 16 episodes of 4 s: spinkick 1, backflip 4, jump 1, against 0 / 3 / 0 at 0.015 and 4 / 9 / 0 at
#: 0.025; docs/reproduce.md).
NOISY_DEMOS = {"noise_std": 0.02, "noise_scale": "a_norm"}
#: The model of the quick and sweep presets: windows of 32 transitions, lr 5e-3, a state decoder that does not
#: read the clip phase (it reaches the decoder only through z), batches of 32 rows and the free-running term at
#: weight 30 (with the noise, they made spinkick's cvae decoder read z: docs/reproduce.md).
_QUICK_MODEL = {"complex_window": 32, "subskill_window": 32, "lr": 5e-3, "decoder_reads_phase": False,
                "batch_size": 32, "rollout_weight": 30.0}

_TINY_MODEL = {"latent_dim": 4, "encoder_hidden": 8, "attention_size": 8, "wavenet_channels": 8,
               "wavenet_dilations": (1, 2), "policy_hidden": (16,), "batch_size": 4, "complex_window": 8,
               "subskill_window": 8, "eval_windows": 8, "checkpoint_interval": 3, "log_interval": 2}

#: The paper protocol's model: the quick model at batches of 16 (a third of the step time of 32 rows with the
#: subskills reconstructed: 0.16-0.25 s per step, docs/reproduce.md).
_PAPER_MODEL = {**_QUICK_MODEL, "batch_size": 16}
#: Each shaping objective's lambda: the extension protocols' (read off test-split tables before the paper protocol
#: existed, so not chosen on validation: docs/reproduce.md says so).
_LAMBDAS = {"variational_mi": {"lmbda": 0.3}, "composition_kl": {"lmbda": 0.3}, "nonvariational_mi": {"lmbda": 0.15}}
_QUICK_DEMOS = DemoSpec(episodes=16, time_limit=4.0, workers=1, **NOISY_DEMOS)

PRESETS: dict[str, Preset] = {
    # Every stage, tiny: 1 task, 1 seed, 3 objectives (two in the paper protocol), 6 steps, one short small video.
    "smoke": Preset("smoke", tasks=("backflip",), objectives=("cvae", "composition_kl", "nonvariational_mi"),
                    seeds=(0,), steps=6, eval_interval=3, train=_TINY_MODEL,
                    demos=DemoSpec(episodes=3, time_limit=1.0),
                    protocols=("paper", "main", "zeroshot", "bootstrap"),
                    video_objectives=("composition_kl",), video_steps=8, video_size=(96, 72),
                    interpolation_points=2,
                    closed_loop=ClosedLoopSpec(starts=2, seconds=0.3, rounds=1, dagger_starts=2, steps=5),
                    learning_speed=LearningSpeedSpec(tasks=("backflip",), seeds=(0,), frames=64, frames_per_batch=32,
                                                     envs=4, critic_warmup=1, eval_interval=1, eval_starts=1,
                                                     eval_seconds=0.3)),
    # README default: the paper's experiment (section 4, Figure 3) on both tasks, 5 seeds (the paper's number),
    # the three objectives, 200 steps at lr 5e-3, evaluated every 25; windows of 32 transitions (1.07 s;
    # spinkick's cycle is 39 steps, backflip's 53); 16 episodes of 4 s per skill. What it leaves out (the paper
    # preset runs it): more seeds and steps. Our extensions (training on the complex skill, zero-shot,
    # bootstrap, the composition KL) are in the "extensions" preset.
    "quick": Preset("quick", objectives=PAPER_OBJECTIVES, seeds=(0, 1, 2, 3, 4), steps=200, eval_interval=25,
                    protocols=("paper",), train=_PAPER_MODEL, objective_train=_LAMBDAS, demos=_QUICK_DEMOS,
                    video_objectives=("cvae", "nonvariational_mi"), video_size=(320, 240),
                    closed_loop=ClosedLoopSpec(arms=("tracking",))),
    # The paper's experiment at more seeds, data and steps: 10 seeds, 32 episodes per skill, complex windows of
    # one clip cycle, 300 steps evaluated every 25 (at 600 steps a run's validation complex-demo error was least at
    # step 50 and grew to 2.7x that by step 600: docs/results.md), videos of every objective.
    "paper": Preset("paper", objectives=PAPER_OBJECTIVES, seeds=tuple(range(10)), steps=300, eval_interval=25,
                    protocols=("paper",), train=_PAPER_MODEL, objective_train=_LAMBDAS,
                    windows=(("spinkick", cycle_steps("spinkick")), ("backflip", cycle_steps("backflip"))),
                    demos=DemoSpec(episodes=32, time_limit=4.0, workers=2, **NOISY_DEMOS),
                    video_objectives=PAPER_OBJECTIVES, video_steps=90, video_size=(640, 480),
                    closed_loop=ClosedLoopSpec(), learning_speed=LearningSpeedSpec(seeds=(0, 1, 2, 3, 4))),
    # Our extensions beyond the paper: both tasks, 2 seeds, every objective at the default model size, trained
    # on the task ("main"), zero-shot and bootstrap; 600 steps (100 for zero-shot and bootstrap) at lr 5e-3: the
    # decoder learns to read z only after several hundred steps (docs/reproduce.md).
    # Each shaping objective's lambda gives its term a mean share of the encoder's gradient inside 10-60% beside
    # the free-running term at weight 30 (variational_mi and composition_kl 0.3, nonvariational_mi 0.15: 16-41%
    # over the first 100 steps, docs/reproduce.md; at 0.1 / 0.05 they fell to 3-15%).
    "extensions": Preset("extensions", seeds=(0, 1), steps=600, eval_interval=25, protocol_steps=100, threshold=0.8,
                         train=_QUICK_MODEL, objective_train=_LAMBDAS, demos=_QUICK_DEMOS, video_size=(640, 480)),
    # Lambda sweep of the shaping objectives (cvae as the reference), main protocol only.
    "sweep": Preset("sweep", seeds=(0, 1), steps=200, eval_interval=25, protocols=("main",),
                    lambdas=(0.01, 0.1, 1.0, 10.0),
                    train=_QUICK_MODEL, demos=_QUICK_DEMOS, video_objectives=("composition_kl",)),
}
