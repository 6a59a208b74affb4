"""Seed-steps per core-second: K seeds as one vmapped ensemble step against the same K seeds one at a time.

The quick preset's runs of one task (``svae_torchrl.reproduce.presets``: its model, batch and
windows) on its demonstrations (``--data``: a dataset the quick preset collected, e.g. ``OUT/demos``), seeds
0..K-1, one thread. Per objective, each round times one :class:`~svae_torchrl.cvae.ensemble.EnsembleStep` of the
K members and one ordinary training step (loss, backward, clip, Adam) of each of K separate models, in
alternation, so a load change hits both alike; the medians give each contender's seed-steps per second and
their ratio. ``--profile`` prints the top operators of one step of each (torch profiler). The last line is the
smallest speedup over the objectives: ``speedup R.RRx``.

    python benchmarks/train_throughput.py --data runs/quick/demos --quick
    python benchmarks/train_throughput.py --data runs/quick/demos --objectives cvae --rounds 10 --profile
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from pathlib import Path

import torch

from svae_torchrl.arg_types import positive_int
from svae_torchrl.cvae.config import OBJECTIVES, TrainConfig
from svae_torchrl.cvae.ensemble import EnsembleStep
from svae_torchrl.cvae.training import build_loss, fit_delta_normalizer, fit_normalizer, make_batches, seed_everything
from svae_torchrl.reproduce.presets import PRESETS
from svae_torchrl.reproduce.runs import plan_runs


def quick_configs(data: Path, task: str, objective: str, seeds: int) -> list[TrainConfig]:
    """The quick preset's configs (its first protocol: the paper's) of ``task`` / ``objective`` for seeds
    0..seeds-1 on ``data``."""
    preset = dataclasses.replace(PRESETS["quick"], seeds=tuple(range(seeds)))
    specs = [s for s in plan_runs(preset, Path("/nonexistent-benchmark-out"), data)
             if s.task == task and s.objective == objective and s.protocol == preset.protocols[0]]
    return [s.config for s in sorted(specs, key=lambda s: s.seed)]


class Solo:
    """One model trained the ordinary way (what svae_torchrl.cvae.training does per step, logging off)."""

    def __init__(self, config: TrainConfig) -> None:
        seed_everything(config.seed)
        self.config, self.batches = config, make_batches(config)
        self.loss = build_loss(config, self.batches.state_dim, self.batches.action_dim,
                               fit_normalizer(config, self.batches), fit_delta_normalizer(config, self.batches))
        self.optimiser = torch.optim.Adam(self.loss.parameters(), lr=config.lr)
        self.rng = torch.get_rng_state()

    def step(self) -> None:
        out = self.loss(self.batches.sample(self.config.batch_size))
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        self.optimiser.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(self.loss.parameters(), self.config.max_grad_norm)
        self.optimiser.step()


def _profile(label: str, step) -> None:
    from torch.profiler import profile

    with profile() as prof:
        step()
    print(f"--- {label}: top operators by self CPU time")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


def measure(configs: list[TrainConfig], rounds: int, profile: bool) -> float:
    """Print both contenders' seed-steps per second for one objective; returns the speedup."""
    solos = [Solo(c) for c in configs]  # the ensemble's members start as these models do
    members = [Solo(c) for c in configs]
    ensemble = EnsembleStep([m.loss for m in members], lr=configs[0].lr, max_grad_norm=configs[0].max_grad_norm,
                            rng_states=[m.rng for m in members])

    def ensemble_step() -> None:
        ensemble([m.batches.sample(configs[0].batch_size) for m in members])

    def solo_steps() -> None:
        for solo in solos:
            solo.step()

    ensemble_step(), solo_steps()  # warm-up (and the ensemble's one recording pass)
    times: dict[str, list[float]] = {"ensemble": [], "one at a time": []}
    for _ in range(rounds):
        for name, run in (("ensemble", ensemble_step), ("one at a time", solo_steps)):
            start = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - start)
    k = len(configs)
    rates = {name: k / statistics.median(t) for name, t in times.items()}
    for name, rate in rates.items():
        print(f"  {name:>13}: {rate:6.2f} seed-steps/s (median of {rounds} rounds of {k} seed-steps; "
              f"{1e3 * statistics.median(times[name]) / k:.0f} ms per seed-step)")
    if profile:
        _profile("one model's step", solos[0].step)
        _profile(f"ensemble step of {k}", ensemble_step)
    return rates["ensemble"] / rates["one at a time"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="the quick preset's demonstrations (OUT/demos)")
    parser.add_argument("--task", default="spinkick", choices=PRESETS["quick"].tasks)
    parser.add_argument("--objectives", nargs="+", default=["cvae", "nonvariational_mi"], choices=OBJECTIVES)
    parser.add_argument("--members", type=positive_int, default=5, help="K: seeds in the ensemble")
    parser.add_argument("--rounds", type=positive_int, default=8, help="timed rounds per objective")
    parser.add_argument("--quick", action="store_true", help="3 rounds per objective (about 2 minutes)")
    parser.add_argument("--profile", action="store_true", help="print the top operators of one step of each")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rounds = 3 if args.quick else args.rounds
    print(f"one thread; load average before: {os.getloadavg()[0]:.2f}; K = {args.members}, task {args.task}")
    speedups = {}
    for objective in args.objectives:
        print(objective)
        speedups[objective] = measure(quick_configs(args.data, args.task, objective, args.members), rounds,
                                      args.profile)
        print(f"  ensemble / one at a time: {speedups[objective]:.2f}x")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    worst = min(speedups, key=speedups.get)
    print(f"speedup {speedups[worst]:.2f}x ({worst}, the smaller)")


if __name__ == "__main__":
    main()
