"""Held-out evaluation of the experts: seeded random starts and the phase-0 run, no root assist; a markdown table.

Per (skill, expert): ``--starts`` (20) clip times drawn uniformly over the clip's cycle from the seed stream
``np.random.default_rng([seed, HELD_OUT_STREAM])`` (fine-tuning selects its actors on ``[seed, 7]``, and
``tools/transfer_policies.py`` draws from ``default_rng(seed)``, so these starts were used by neither), plus the
run from phase 0. Each run is the dm_control env's from that start (:func:`mjhumanoid.rollout.rollout`, row by
row), deterministic mean actions, ``--seconds`` (10) or, for a clip that does not loop (kick, punch, the get-ups),
until the clip's end if that comes first. Reported: runs that stayed up to their end (and falls) of the random
starts, time up (mean, min), mean reward (summed over a run and divided by its full horizon, so a fall forfeits the
rest; and per step while up), and the phase-0 run's reward and time up; with issue 14's targets, met or not. Below
the table, the clip phases the falling random starts started from.

    python -m mjhumanoid.experts.evaluate --skill kick --expert tracking
    python -m mjhumanoid.experts.evaluate --all --json experts.json

``--all``: DeepMimic's policies (walk, jump, spinkick, backflip), every fine-tuned policy shipped
(:func:`~mjhumanoid.experts.finetuned_skills`), and the tracker, with no assist, for every catalogue skill that has
neither (the presets' fallback expert, which needs the root assist to stay up).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts.acting import EXPERTS, batched_expert, expert_weights_sha256
from mjhumanoid.experts.zoo import SKILLS, finetuned_skills
from mjhumanoid.motion import Clip
from mjhumanoid.physics import Physics
from mjhumanoid.rollout import RolloutRecord, rollout

__all__ = ["HELD_OUT_STREAM", "TARGETS", "ExpertEvaluation", "evaluate_expert", "held_out_starts", "shipped_experts"]

HELD_OUT_STREAM = 14  # seed stream of the held-out start times (fine-tuning's selection starts use stream 7)
#: Issue 14's targets: (runs up to the end of 20, minimum mean reward or None, minimum phase-0 reward or None).
#: spinkick and backflip: the phase-0 rewards of DeepMimic's policies in pybullet's own env (mean action, 10 s;
#: ``tools/transfer_policies.py``, docs/validation.md).
TARGETS = {"kick": (19, 0.5, None), "spin": (19, 0.5, None), "roll": (19, 0.5, None), "jump": (19, 0.5, None),
           "spinkick": (19, None, 0.211), "backflip": (19, None, 0.441)}
_TARGET_STARTS, _TARGET_SECONDS = 20, 10.0  # the targets are for 20 starts of 10 s (kick: to the clip's end)


@dataclass(frozen=True)
class ExpertEvaluation:
    """The runs of one expert on one skill: the phase-0 run and the held-out random starts (judged against the
    targets only at their setting: 20 starts, 10 s)."""

    skill: str
    expert: str
    seconds: float
    phase0: RolloutRecord
    runs: list[RolloutRecord]
    weights_sha256: str | None  # the actor's DeepMimicPolicy.weights_sha256 (None: the tracker)

    def summary(self) -> dict[str, float | int | str | bool | None]:
        up = [r.time_up for r in self.runs]
        falls = sum(r.fell for r in self.runs)
        summary = {"skill": self.skill, "expert": self.expert, "starts": len(self.runs),
                   "up_to_the_end": len(self.runs) - falls, "falls": falls, "time_up_mean": float(np.mean(up)),
                   "time_up_min": float(np.min(up)), "reward": float(np.mean([r.reward for r in self.runs])),
                   "reward_while_up": float(np.mean([r.reward_while_up for r in self.runs])),
                   "phase0_reward": self.phase0.reward, "phase0_time_up": self.phase0.time_up,
                   "phase0_fell": self.phase0.fell, "weights_sha256": self.weights_sha256}
        judged = len(self.runs) == _TARGET_STARTS and self.seconds >= _TARGET_SECONDS
        return {**summary, "target": target_text(self.skill), "target_met": target_met(summary) if judged else None}

    def as_dict(self) -> dict:
        return {**self.summary(), "seconds": self.seconds, "phase0_run": self.phase0.as_dict(),
                "runs": [r.as_dict() for r in self.runs]}


def target_text(skill: str) -> str:
    if skill not in TARGETS:
        return "none set"
    up, reward, phase0 = TARGETS[skill]
    parts = [f">= {up}/{_TARGET_STARTS} up"]
    parts += [f"reward >= {reward:g}"] if reward is not None else []
    parts += [f"phase-0 reward >= {phase0:g}"] if phase0 is not None else []
    return ", ".join(parts)


def target_met(summary: dict) -> bool | None:
    """Whether a summary of 20 runs meets its skill's target; None where none is set."""
    if summary["skill"] not in TARGETS:
        return None
    up, reward, phase0 = TARGETS[summary["skill"]]
    return (summary["up_to_the_end"] >= up
            and (reward is None or summary["reward"] >= reward)
            and (phase0 is None or (summary["phase0_reward"] >= phase0 and not summary["phase0_fell"])))


def _cycle_time(clip: str) -> float:
    return Clip.load(clip, Physics.from_scene().layout).cycle_time


def held_out_starts(clip: str, count: int, seed: int = 0) -> list[float]:
    """``count`` clip times uniform over ``clip``'s cycle from the held-out stream ``[seed, HELD_OUT_STREAM]``."""
    cycle = _cycle_time(clip)
    rng = np.random.default_rng([seed, HELD_OUT_STREAM])
    return [float(t) for t in rng.uniform(0.0, cycle, size=count)]


def shipped_experts() -> list[tuple[str, str]]:
    """(skill, expert) of ``--all``: DeepMimic's policies, the fine-tuned ones, the tracker for the rest."""
    catalogue = load_catalogue()
    pairs = [(s, "deepmimic") for s in catalogue if s in SKILLS]
    pairs += [(s, "deepmimic_finetuned") for s in finetuned_skills() if s in catalogue]
    covered = {s for s, _ in pairs}
    return pairs + [(s, "tracking") for s in catalogue if s not in covered]


def evaluate_expert(skill: str, expert: str, *, starts: int = 20, seconds: float = 10.0, seed: int = 0,
                    weights: Path | None = None, progress: bool = False) -> ExpertEvaluation:
    """Run ``expert`` on ``skill`` from phase 0 and from ``starts`` held-out random clip times (``weights``: a
    fine-tuned state dict to evaluate in place of the shipped one)."""
    clip = load_catalogue()[skill].clip
    policy = batched_expert(expert, skill, weights)
    times = [0.0, *held_out_starts(clip, starts, seed)]
    records = rollout(policy.policy, clip, times, seconds, reads=policy.reads, progress=progress,
                      desc=f"{skill} {expert}")
    digest = expert_weights_sha256(expert, skill, weights)
    return ExpertEvaluation(skill, expert, seconds, records[0], records[1:], digest)


def markdown_table(evaluations: list[ExpertEvaluation]) -> str:
    head = ("| skill | expert | up to the end | time up mean / min (s) | reward | reward while up | phase-0 reward "
            "| phase-0 up (s) | target (issue 14) | met |")
    lines = [head, "|" + "---|" * head.count(" | ") + "---|"]
    for e in evaluations:
        s = e.summary()
        met = {True: "yes", False: "**no**", None: "-"}[s["target_met"]]
        lines.append(f"| {s['skill']} | {s['expert']} | {s['up_to_the_end']}/{s['starts']} "
                     f"| {s['time_up_mean']:.2f} / {s['time_up_min']:.2f} | {s['reward']:.3f} "
                     f"| {s['reward_while_up']:.3f} | {s['phase0_reward']:.3f} | {s['phase0_time_up']:.2f} "
                     f"| {s['target']} | {met} |")
    return "\n".join(lines)


def fall_lines(evaluations: list[ExpertEvaluation]) -> list[str]:
    """Per evaluation whose random starts fell, the clip phases those started from and how long each stayed
    up (the phase-0 run is in the table): where to look next (``tools/start_state_impacts.py``)."""
    lines, catalogue = [], load_catalogue()
    for e in evaluations:
        falls = sorted((r.start_time, r.time_up) for r in e.runs if r.fell)
        if falls:
            cycle = _cycle_time(catalogue[e.skill].clip)
            starts = ", ".join(f"{t / cycle % 1.0:.3f} (up {up:.2f} s)" for t, up in falls)
            lines.append(f"{e.skill} {e.expert}: falls from the starts at phases {starts}")
    return lines


def _at_least(kind: type, low: float, what: str):
    """An argparse type: ``kind`` >= ``low`` and finite, else a usage error (mjhumanoid does not import
    svae_torchrl's shared argument types)."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not (np.isfinite(value) and value >= low) or (kind is float and value == low):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value
    return parse


def main(argv: list[str] | None = None) -> None:
    positive_int, non_negative_int = _at_least(int, 1, "an integer >= 1"), _at_least(int, 0, "an integer >= 0")
    positive_float = _at_least(float, 0.0, "a number > 0")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--skill", choices=tuple(load_catalogue()), help="a catalogue skill (with --expert)")
    which.add_argument("--all", action="store_true", help="every shipped expert, and the tracker for the rest")
    parser.add_argument("--expert", choices=EXPERTS, help="with --skill")
    parser.add_argument("--starts", type=positive_int, default=20, help="held-out random starts per expert")
    parser.add_argument("--seconds", type=positive_float, default=10.0, help="horizon (a non-looping clip's end "
                        "comes first if sooner)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seeds the held-out stream [seed, 14]")
    parser.add_argument("--json", type=Path, default=None, help="write every run's record here")
    parser.add_argument("--weights", type=Path, default=None, help="with --skill and --expert deepmimic_finetuned: "
                        "a candidate state dict (a run's best.pt; its checkpoint.pt: the last actor) in place of the "
                        "shipped one")
    args = parser.parse_args(argv)
    if args.weights is not None and (args.all or args.expert != "deepmimic_finetuned"):
        parser.error("--weights goes with --skill and --expert deepmimic_finetuned")
    if args.skill is not None and args.expert is None:
        parser.error("--skill needs --expert (one of " + ", ".join(EXPERTS) + ")")
    if args.all and args.expert is not None:
        parser.error("--expert goes with --skill, not --all")
    pairs = shipped_experts() if args.all else [(args.skill, args.expert)]
    evaluations = []
    for skill, expert in tqdm(pairs, desc="experts", unit="expert", disable=len(pairs) == 1):
        try:
            evaluations.append(evaluate_expert(skill, expert, starts=args.starts, seconds=args.seconds,
                                               seed=args.seed, weights=args.weights, progress=True))
        except (ValueError, FileNotFoundError) as err:
            sys.exit(f"evaluate: {err}")
    print(f"Held-out evaluation, {args.starts} random starts (stream [{args.seed}, {HELD_OUT_STREAM}]) + phase 0, "
          f"{args.seconds:g} s (a clip that does not loop: to its end), no root assist, "
          f"{datetime.date.today().isoformat()}")
    print(markdown_table(evaluations))
    for line in fall_lines(evaluations):
        print(line)
    if args.json is not None:
        args.json.write_text(json.dumps({
            "command": "python -m mjhumanoid.experts.evaluate " + " ".join(sys.argv[1:] if argv is None else argv),
            "date": datetime.date.today().isoformat(), "seed": args.seed, "stream": HELD_OUT_STREAM,
            "seconds": args.seconds, "evaluations": [e.as_dict() for e in evaluations]}, indent=1))


if __name__ == "__main__":
    main()
