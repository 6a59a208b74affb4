"""Training steps per second of the default model (svae_torchrl/config.py defaults) on this machine's CPU.

Builds the default data (clip-tracking rollouts in mjhumanoid, 197-D) and, per objective, times optimiser
steps (sample a composition batch, loss, backward, Adam) after warm-up steps; evaluation, logging and
checkpoints are off. Prints the median of the timed steps and the steps/s it gives, and the machine's load
average before and after (timings on a shared machine are only comparable at similar load).

    python scripts/bench_train.py --steps 20 --objectives cvae nonvariational_mi
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time

import torch

from svae_torchrl.arg_types import non_negative_int, positive_int
from svae_torchrl.config import OBJECTIVES, TrainConfig
from svae_torchrl.training import build_loss, fit_normalizer, make_batches, seed_everything


def step_seconds(config: TrainConfig, batches, steps: int, warmup: int) -> list[float]:
    """Wall time of each of ``steps`` optimiser steps after ``warmup`` untimed ones."""
    seed_everything(config.seed)
    loss = build_loss(config, batches.state_dim, batches.action_dim, fit_normalizer(config, batches))
    optimiser = torch.optim.Adam(loss.parameters(), lr=config.lr)
    times = []
    for i in range(warmup + steps):
        start = time.perf_counter()
        out = loss(batches.sample(config.batch_size))
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        optimiser.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(loss.parameters(), config.max_grad_norm)
        optimiser.step()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=positive_int, default=20, help="timed steps per objective")
    parser.add_argument("--warmup", type=non_negative_int, default=3, help="untimed steps first")
    parser.add_argument("--objectives", nargs="+", default=list(OBJECTIVES), choices=OBJECTIVES)
    args = parser.parse_args()
    base = TrainConfig()
    batches = make_batches(base)
    print(f"default model: latent {base.latent_dim}, encoder {base.encoder_hidden}x2, WaveNet "
          f"{base.wavenet_channels} ch {base.wavenet_dilations}, policy {base.policy_hidden}; batch "
          f"{base.batch_size} x (1 + {len(base.subskills)}) windows of {base.complex_window}/{base.subskill_window}; "
          f"{batches.state_dim}-D states; torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"load average (1, 5, 15 min): {os.getloadavg()}")
    print(f"{'objective':>18} {'ms/step':>9} {'steps/s':>8}")
    for objective in args.objectives:
        times = step_seconds(dataclasses.replace(base, objective=objective), batches, args.steps, args.warmup)
        median = statistics.median(times)
        print(f"{objective:>18} {1e3 * median:>9.1f} {1 / median:>8.2f}")
    print(f"load average (1, 5, 15 min): {os.getloadavg()}")


if __name__ == "__main__":
    main()
