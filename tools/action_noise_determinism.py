"""How much of a demonstration window's future its first state leaves open under action noise: z's room to matter.

For each skill and noise level, plays each episode id twice from the same reference-state-initialised start with
the skill's default expert (``presets.default_expert``) and independent action-noise seeds, and prints the
normalised MSE between the two rollouts' states (each entry's squared difference over that entry's variance in
the noise-free rollouts of the same episodes, std floored at 0.05; phase difference wrapped), over the whole
horizon and at a few steps. A decoder that ignores z can do no better than half of it; with noise 0 it is 0 (the
expert and the physics are deterministic). Falls end a pair's comparison at the earlier fall.

    python tools/action_noise_determinism.py --skills spinkick backflip --noise 0.015 0.025 --noise_scale a_norm
"""

from __future__ import annotations

import argparse

import torch

from svae_torchrl import keys
from svae_torchrl.arg_types import non_negative_float, positive_int
from svae_torchrl.cvae.modules import StateLayout
from svae_torchrl.reproduce.presets import default_expert, parse_expert
from svae_torchrl.rl.envs import NOISE_SCALES, expert_policy, make_env

MIN_STD = 0.05  # std floor of the normaliser, as the evaluation's


def rollout(skill: str, episode: int, steps: int, noise: float, scale: str, noise_seed: int) -> torch.Tensor:
    """States s_2..s_steps+1 [<= steps, 197] of one episode id (its start fixed by the id), until a fall."""
    env = make_env(skill, seed=0, episode_ids=[episode], time_limit=steps / 30 + 1e-6)
    policy = expert_policy(parse_expert(default_expert(skill))[0], skill, noise_std=noise, seed=noise_seed,
                           noise_scale=scale)
    return env.rollout(steps, policy, break_when_any_done=True)[keys.NEXT_STATE]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--skills", nargs="+", default=["spinkick", "backflip"])
    parser.add_argument("--noise", nargs="+", type=non_negative_float, default=[0.015, 0.025],
                        help="noise_std levels")
    parser.add_argument("--noise_scale", choices=NOISE_SCALES, default="a_norm")
    parser.add_argument("--episodes", type=positive_int, default=6, help="episode ids (start states) per level")
    parser.add_argument("--steps", type=positive_int, default=32, help="horizon (control steps)")
    args = parser.parse_args()
    layout = StateLayout.deepmimic()
    horizons = [h for h in (1, 8, 16, args.steps) if h <= args.steps]
    for skill in args.skills:
        clean = [rollout(skill, e, args.steps, 0.0, args.noise_scale, 0) for e in range(args.episodes)]
        variance = torch.cat(clean).var(0, correction=0).clamp_min(MIN_STD ** 2)
        for noise in args.noise:
            errors = []
            for episode in range(args.episodes):
                a, b = (rollout(skill, episode, args.steps, noise, args.noise_scale, s) for s in (1, 2))
                n = min(len(a), len(b))
                errors.append((layout.difference(a[:n], b[:n]).pow(2) / variance).mean(-1))
            per_step = torch.nn.utils.rnn.pad_sequence(errors, batch_first=True, padding_value=float("nan"))
            at = ", ".join(f"{h}: {torch.nanmean(per_step[:, h - 1]):.3f}" for h in horizons
                           if h <= per_step.shape[1])
            print(f"{skill:10s} noise {noise:g} ({args.noise_scale}): normalised MSE between two noisy rollouts "
                  f"{torch.nanmean(per_step):.3f} over {per_step.shape[1]} steps (at step {at}); "
                  f"{sum(len(e) < args.steps for e in errors)} of {args.episodes} pairs cut by a fall")


if __name__ == "__main__":
    main()
