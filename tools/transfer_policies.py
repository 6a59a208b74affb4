"""DeepMimic's pre-trained policies in mjhumanoid against pybullet: time up and mean reward, side by side.

Each policy acts deterministically (its mean action) from the clip's pose at phase 0 (and, with ``--rsi N``,
from N random start times) for ``--seconds``; pybullet's DeepMimic env runs the same policy from the same start
in the same process. The target (issue 3): no fall in 10 s and a mean reward of at least 90% of pybullet's.
``--finetuned`` runs, in mjhumanoid only, the actors fine-tuned there (``svae-finetune``,
shipped in mjhumanoid/experts/finetuned/) where one exists; pybullet keeps the original, the reference.
``--weights FILE`` (with ``--finetuned`` and one skill) runs a candidate state dict instead (a run's ``best.pt``,
or its ``checkpoint.pt`` for the last actor).

``--phases`` runs from those clip phases (fractions of the cycle) instead, e.g. to map where a policy falls; the
last lines list the phases each skill fell from.

    python tools/transfer_policies.py --seconds 10 --rsi 4
    python tools/transfer_policies.py --skills walk --rsi 3 --finetuned
    python tools/transfer_policies.py --skills backflip --phases 0.30 0.33 0.36 0.39 0.42 --seconds 3
    python tools/transfer_policies.py --skills backflip --phases 0.30 0.36 --finetuned --weights RUN/best.pt
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

import mjhumanoid
from mjhumanoid.experts import DeepMimicPolicy, finetuned_skills
from mjhumanoid.experts.zoo import load_finetuned
from mjhumanoid.motion import clip_path
from mjhumanoid.rollout import RowByRow, rollout
from pybullet_reference import PybulletDeepMimic
from svae_torchrl.arg_types import non_negative_int, positive_float, positive_int, unit_interval

SKILLS = ("walk", "jump", "spinkick", "backflip")
TARGET_RATIO = 0.9


def run_mujoco(policy: DeepMimicPolicy, skill: str, start: float, seconds: float) -> tuple[float, float]:
    """(time up in s, mean per-step reward) of the policy in mjhumanoid from clip time ``start``."""
    run = rollout(RowByRow(policy), skill, [start], seconds)[0]
    return run.time_up, run.reward_while_up


def run_pybullet(policy: DeepMimicPolicy, skill: str, start: float, seconds: float,
                 n_updates: int | None) -> tuple[float, float]:
    """(time up in s, mean per-step reward) of the policy in pybullet's DeepMimic env from clip time ``start``."""
    with PybulletDeepMimic(str(clip_path(skill))) as pb:
        pb.set_time(start)
        state, rewards, done = pb.state(), [], False
        while pb.time - start < seconds - 1e-9 and not done:
            with torch.no_grad():
                action = policy(torch.as_tensor(state, dtype=torch.float32)).double().numpy()
            state, reward, done = pb.step(action, n_updates=n_updates)
            rewards.append(reward)
        return float(pb.time - start), float(np.mean(rewards))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skills", nargs="+", default=list(SKILLS), choices=SKILLS)
    parser.add_argument("--seconds", type=positive_float, default=10.0)
    parser.add_argument("--rsi", type=non_negative_int, default=0, help="extra random start times per skill (seeded)")
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument("--phases", type=unit_interval, nargs="+", default=None,
                        help="start at these clip phases in [0, 1) instead of phase 0 and --rsi random times")
    parser.add_argument("--no_pybullet", action="store_true", help="skip the pybullet reference runs")
    parser.add_argument("--finetuned", action="store_true",
                        help="in mjhumanoid, run the actor fine-tuned there where one is shipped")
    parser.add_argument("--pybullet_updates", type=positive_int, default=None,
                        help="physics updates per action in pybullet (default: its own 8-or-9 cadence)")
    parser.add_argument("--weights", type=Path, default=None,
                        help="with --finetuned and one skill: a candidate state dict in place of the shipped one")
    args = parser.parse_args()
    if args.weights is not None and not (args.finetuned and len(args.skills) == 1):
        parser.error("--weights goes with --finetuned and one skill")

    rng = np.random.default_rng(args.seed)
    print(f"{'skill':10s} {'start':>6s} {'mj up':>6s} {'mj reward':>9s} {'pb up':>6s} {'pb reward':>9s} "
          f"{'ratio':>6s}  target met")
    summary, fell_from = [], {}
    for skill in args.skills:
        policy = DeepMimicPolicy.from_skill(skill)
        tuned = args.finetuned and (skill in finetuned_skills() or args.weights is not None)
        mj_policy = load_finetuned(skill, args.weights) if tuned else policy
        fell_from[skill] = []
        cycle = mjhumanoid.load(skill).task.clip.cycle_time
        if args.phases is not None:
            starts = [phase * cycle for phase in args.phases]
        else:
            starts = [0.0] + [float(t) for t in rng.uniform(0.0, cycle, size=args.rsi)]
        for start in starts:
            t0 = time.perf_counter()
            up, reward = run_mujoco(mj_policy, skill, start, args.seconds)
            mj_wall = time.perf_counter() - t0
            fell = up < args.seconds - 1e-6
            if fell and args.phases is not None:
                fell_from[skill].append(start / cycle)
            if args.no_pybullet:
                pb_text, ratio_text, met = f"{'-':>6s} {'-':>9s}", f"{'-':>6s}", not fell
            else:
                pb_up, pb_reward = run_pybullet(policy, skill, start, args.seconds, args.pybullet_updates)
                ratio = reward / pb_reward
                met = not fell and ratio >= TARGET_RATIO
                pb_text, ratio_text = f"{pb_up:6.2f} {pb_reward:9.3f}", f"{ratio:6.2f}"
            summary.append(met)
            label = f"{skill}*" if tuned else skill
            print(f"{label:10s} {start:6.2f} {up:6.2f} {reward:9.3f} {pb_text} {ratio_text}  "
                  f"{'yes' if met else 'NO'}  ({mj_wall:.1f} s wall)", flush=True)
    print(f"target met in {sum(summary)} of {len(summary)} runs" + ("  (*: fine-tuned in mjhumanoid)"
                                                                    if args.finetuned else ""))
    if args.phases is not None:
        for skill, phases in fell_from.items():
            print(f"falls in mjhumanoid, {skill}: {len(phases)} of {len(args.phases)} phases"
                  + (f": {' '.join(f'{phase:.2f}' for phase in phases)}" if phases else ""))


if __name__ == "__main__":
    main()
