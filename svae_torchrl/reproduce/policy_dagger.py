"""The CVAE's policy decoder trained for closed loop: DART labels, then DAgger rounds (issue 35, item 2).

Behaviour cloning on the demos' executed actions leaves pi(a | s, z) with nothing to say about the states its own
errors lead to, and it falls within about a second from every start (docs/closed-loop.md). Here the trained CVAE
keeps its encoder and state decoder; only its policy MLP is fitted again, by the Gaussian negative
log-likelihood of the skill's shipped expert's clean actions (:func:`svae_torchrl.reproduce.presets.default_expert`,
deterministic, so relabelling a recorded state gives the action the expert computed there):

- **DART** (round 0): the training-split demo states (collected with noise in the executed action) labelled with
  the expert's clean action, each state with the posterior mean of its demo window as z.
- **DAgger** (rounds 1..R): the current policy runs in physics from ``starts`` RSI starts per skill (a seed stream
  of its own, disjoint from the demos' and from the closed-loop evaluation's), with the tracking z of the
  training-split window nearest in phase, set again every window as in the evaluation; the states it visits
  while up are labelled by the expert and added to the data, and the policy is fitted again on all of it.

``zfree=True`` is the ``zfree_bc`` baseline: the same policy network, initialised afresh, fitted the same way on
the same kinds of data for the same steps with z held at zero. Nothing here reads a validation or test episode.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.physics import ACTION_SIZE
from mjhumanoid.vector import VectorImitation
from svae_torchrl import keys
from svae_torchrl.arg_types import int_in, non_negative_int, one_of, positive_float_at_most, strict_bool
from svae_torchrl.checkpoint import save_checkpoint
from svae_torchrl.cvae.batches import episode_windows
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.evaluate import PHASE, encode
from svae_torchrl.cvae.objectives import CVAELoss
from svae_torchrl.reproduce.closed_loop import (
    MAX_STARTS,
    Labeller,
    Latents,
    PolicyActor,
    closed_loop_seeds,
    demo_seeds,
    expert_labeller,
    load_run,
    phase_latents,
    recorded_fingerprint,
    run_split,
    skill_window,
    start_limits,
)
from svae_torchrl.rl.data import read_card

__all__ = ["DAGGER_STREAM", "DaggerConfig", "finetune_policy", "held_out_seeds", "training_skills"]

DAGGER_STREAM = 36  # seed stream of the DAgger rollouts' starts (the evaluation's is 35)


@dataclass(frozen=True)
class DaggerConfig:
    """How the policy is fitted: ``rounds`` DAgger rounds after the DART round (0: DART alone), each rolling out
    ``starts`` RSI starts of ``seconds`` per skill, and ``steps`` Adam steps of ``batch_size`` transitions at
    ``lr`` per fit; ``seed`` seeds the starts and the minibatches."""

    rounds: int = 4  # backflip's rollouts stayed up from 16%, 72%, 84%, 88% of the starts after rounds 1-4
    starts: int = 32
    seconds: float = 4.0
    steps: int = 1000
    batch_size: int = 256
    lr: float = 1e-3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.rounds < 0 or min(self.starts, self.steps, self.batch_size) < 1:
            raise ValueError(f"need rounds >= 0 and starts, steps, batch_size >= 1, got {self}")
        if not (math.isfinite(self.seconds) and self.seconds > 0 and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"need a finite seconds > 0 and lr > 0, got {self.seconds} and {self.lr}")


def training_skills(config: TrainConfig) -> tuple[str, ...]:
    """The skills whose demo actions the run's policy decoder was trained on: the reconstructed window groups'."""
    complex_ = ((config.complex_skill,) if "complex" in config.reconstruct and config.train_on_complex else ())
    return complex_ + (tuple(config.subskills) if "subskills" in config.reconstruct else ())


class _Data:
    """The aggregated (state, z, expert action) triples, float32."""

    def __init__(self) -> None:
        self.parts: list[tuple[Tensor, Tensor, Tensor]] = []

    def add(self, states: np.ndarray | Tensor, z: Tensor, actions: np.ndarray) -> None:
        self.parts.append((torch.as_tensor(states, dtype=torch.float32), z.to(torch.float32),
                           torch.as_tensor(actions, dtype=torch.float32)))

    def __len__(self) -> int:
        return sum(len(s) for s, _, _ in self.parts)

    def tensors(self) -> tuple[Tensor, Tensor, Tensor]:
        return tuple(torch.cat(column) for column in zip(*self.parts, strict=True))  # type: ignore[return-value]


def _dart(loss: CVAELoss, split_train: Sequence, window: int, clip_cycle: float, label: Labeller, zfree: bool,
          data: _Data) -> None:
    """Round 0: every training-split window's states, labelled, with the window's posterior mean as z."""
    windows = [w for e in split_train for w in episode_windows(e, window)]
    if not windows:
        raise ValueError(f"no training episode holds a {window}-step window")
    stacked = torch.stack(windows)
    states = stacked.get(keys.STATE)  # [N, T, D]
    z = encode(loss, stacked)
    z = torch.zeros_like(z) if zfree else z
    flat = states.reshape(-1, states.shape[-1]).double().numpy()
    data.add(flat, z[:, None].expand(-1, window, -1).reshape(-1, z.shape[-1]),
             label(flat, flat[:, PHASE] * clip_cycle))


@torch.no_grad()
def _visit(loss: CVAELoss, latents: Latents, window: int, envs: VectorImitation, seeds: Sequence[int],
           seconds: float, label: Labeller, data: _Data) -> float:
    """One DAgger round of one skill: the policy from ``seeds``' RSI starts of ``envs`` (one env per seed); its
    states while up, labelled, are added. Returns the fraction of starts that reached their horizon."""
    envs.reset(seeds=list(seeds))
    _, limits = start_limits(envs, seconds)
    act = PolicyActor(loss, latents, window)
    running, steps = np.ones(len(seeds), bool), np.zeros(len(seeds))
    states, zs, times = [], [], []
    actions = np.zeros((len(seeds), ACTION_SIZE))
    for step in range(int(limits.max())):
        out = act(envs, step)
        states.append(envs.state[running].copy())
        zs.append(act.z[torch.from_numpy(running)])
        times.append(envs.clip_time[running].copy())
        actions[running] = out[running]
        envs.step(actions)
        steps += running
        ended = running & ((steps >= limits) | envs.terminated)
        running &= ~ended
        if not running.any():
            break
    visited = np.concatenate(states)
    data.add(visited, torch.cat(zs), label(visited, np.concatenate(times)))
    return float(np.mean(steps >= limits))


def _fit(policy: nn.Module, data: _Data, dagger: DaggerConfig, generator: torch.Generator) -> float:
    """``dagger.steps`` Adam steps of the Gaussian NLL of the labelled actions; returns the last 100 steps' mean."""
    states, z, actions = data.tensors()
    optimiser = torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=dagger.lr)
    recent: list[float] = []
    policy.train()
    for _ in range(dagger.steps):
        index = torch.randint(len(states), (dagger.batch_size,), generator=generator)
        loc, scale = policy(states[index], z[index])
        nll = torch.distributions.Normal(loc, scale).log_prob(actions[index]).neg().mean()
        optimiser.zero_grad()
        nll.backward()
        optimiser.step()
        recent = [*recent[-99:], nll.item()]
    policy.eval()
    return float(np.mean(recent))


def held_out_seeds(card: dict, skills: Sequence[str], seed: int = 0) -> dict[str, list[int]]:
    """Per skill, the env seeds DAgger must not start from: the dataset's episodes' and the closed-loop
    evaluation's (its stream at ``seed``, as many as the evaluation may draw)."""
    return {skill: demo_seeds(card, skill) + closed_loop_seeds(skill, MAX_STARTS, seed) for skill in skills}


def finetune_policy(loss: CVAELoss, config: TrainConfig, skills: Sequence[str], dagger: DaggerConfig = DaggerConfig(),
                    *, zfree: bool = False, exclude_seeds: dict[str, Sequence[int]] | None = None,
                    progress: bool = False) -> tuple[CVAELoss, dict]:
    """A copy of ``loss`` whose policy decoder is fitted by DART and ``dagger.rounds`` DAgger rounds on ``skills``
    (see the module doc; ``zfree``: a fresh policy network with z held at zero). ``exclude_seeds`` per skill: env
    seeds the rollouts must not start from (the demos' and the evaluation's). Returns the model and a record per
    round: transitions, mean NLL of the last 100 steps, the rollouts' success per skill, seconds."""
    if not skills:
        raise ValueError("no skill to fit the policy on")
    tuned = copy.deepcopy(loss).eval()
    for p in tuned.parameters():
        p.requires_grad_(False)
    policy = tuned.policy_network.module
    if zfree:
        with torch.random.fork_rng():  # a fresh network, the same for the same seed whatever ran before
            torch.manual_seed(dagger.seed)
            for layer in policy.net:
                if isinstance(layer, nn.Linear):
                    layer.reset_parameters()
    for p in policy.net.parameters():
        p.requires_grad_(True)
    generator = torch.Generator().manual_seed(dagger.seed)
    catalogue, data, rounds = load_catalogue(), _Data(), []
    splits, labels, tracking, envs = {}, {}, {}, {}
    for skill in skills:
        window = skill_window(config, skill)
        splits[skill] = run_split(config, skill, window)
        labels[skill] = expert_labeller(skill)[1]
        envs[skill] = VectorImitation(catalogue[skill].clip, dagger.starts, seeds=range(dagger.starts),
                                      time_limit=math.inf, task_kwargs={"rsi": True})  # reset with each round's
        clip = envs[skill].envs[0].task.clip
        _dart(loss, splits[skill].train, window, clip.cycle_time, labels[skill], zfree, data)
        tracked = phase_latents(loss, splits[skill].train, window, clip.loop == "wrap")
        if tracked is None:
            raise ValueError(f"no training episode of {skill} holds a {window}-step window")
        tracking[skill] = Latents(torch.zeros_like(tracked.z), tracked.phase, tracked.loops) if zfree else tracked
    start = time.perf_counter()
    with tqdm(total=dagger.rounds + 1, desc="policy DAgger" + (" (z-free)" if zfree else ""), unit="round",
              disable=not progress) as bar:
        rounds.append({"round": 0, "transitions": len(data), "nll": _fit(policy, data, dagger, generator),
                       "seconds": time.perf_counter() - start})
        bar.update()
        for r in range(1, dagger.rounds + 1):
            success = {}
            for skill in skills:
                exclude = list((exclude_seeds or {}).get(skill, ()))
                seeds = closed_loop_seeds(skill, dagger.starts, dagger.seed * 1000 + r, exclude, stream=DAGGER_STREAM)
                success[skill] = _visit(tuned, tracking[skill], skill_window(config, skill), envs[skill], seeds,
                                        dagger.seconds, labels[skill], data)
            rounds.append({"round": r, "transitions": len(data), "rollout_success": success,
                           "nll": _fit(policy, data, dagger, generator), "seconds": time.perf_counter() - start})
            bar.update()
    return tuned, {"config": asdict(dagger), "skills": list(skills), "zfree": zfree, "rounds": rounds}


def main(argv: list[str] | None = None) -> None:
    """``svae-dagger RUN --data DEMOS --out FILE``: fit the run's policy decoder (or, ``--zfree true``, the z-free
    baseline) and write a checkpoint that ``svae-closed-loop`` reads. A usage error exits 2; a run or dataset
    that cannot be read exits 1 with the reason on one line."""
    parser = argparse.ArgumentParser(prog="svae-dagger", description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a training run folder or checkpoint")
    parser.add_argument("--data", type=Path, required=True, help="the dataset the run was trained on")
    parser.add_argument("--out", type=Path, required=True, help="the checkpoint file to write")
    parser.add_argument("--skills", nargs="+", type=one_of(load_catalogue(), "skill"), default=None,
                        help="skills to fit on (default: those the run's policy was trained on)")
    defaults = DaggerConfig()
    parser.add_argument("--rounds", type=int_in(0, 50), default=defaults.rounds, help="DAgger rounds after DART")
    parser.add_argument("--starts", type=int_in(1, MAX_STARTS), default=defaults.starts, help="starts per round")
    parser.add_argument("--seconds", type=positive_float_at_most(60.0), default=defaults.seconds, help="horizon")
    parser.add_argument("--steps", type=int_in(1, 10**6), default=defaults.steps, help="Adam steps per fit")
    parser.add_argument("--batch_size", type=int_in(1, 65536), default=defaults.batch_size)
    parser.add_argument("--lr", type=positive_float_at_most(1.0), default=defaults.lr)
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seeds the starts and minibatches")
    parser.add_argument("--zfree", type=strict_bool, default=False, help="the zfree_bc baseline (true/false)")
    parser.add_argument("--progress", type=strict_bool, default=True, help="a progress bar (true/false)")
    args = parser.parse_args(argv)
    if args.out.is_dir() or not args.out.parent.is_dir():
        parser.error(f"--out {args.out}: pass a file path in an existing folder")
    dagger = DaggerConfig(args.rounds, args.starts, args.seconds, args.steps, args.batch_size, args.lr, args.seed)
    try:
        card = read_card(args.data)
        loss, config, weights = load_run(args.run)
        config = dataclasses.replace(config, data=str(args.data))
        skills = tuple(args.skills or training_skills(config))
        if missing := [s for s in skills if s not in card["skills"]]:
            raise ValueError(f"--data {args.data} has no demonstrations of {', '.join(missing)}")
        tuned, record = finetune_policy(loss, config, skills, dagger, zfree=args.zfree,
                                        exclude_seeds=held_out_seeds(card, skills), progress=args.progress)
    except (OSError, ValueError) as err:
        sys.exit(f"svae-dagger: {err}")
    save_checkpoint(args.out, {"model": tuned.state_dict(), "config": config.to_dict(), "dagger": record,
                               "data_fingerprint": recorded_fingerprint(weights)})
    for r in record["rounds"]:
        print(f"round {r['round']}: {r['transitions']} transitions, NLL {r['nll']:.3f}, "
              f"rollouts up {r.get('rollout_success', '-')}, {r['seconds']:.0f} s")


if __name__ == "__main__":
    main()
