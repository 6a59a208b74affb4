"""Training steps per second of the default model (svae_torchrl/cvae/config.py defaults) on this machine's CPU.

Builds the default data (clip-tracking rollouts in mjhumanoid, 197-D; or ``--data DIR``, collected demos) and,
per objective and contender, times optimiser steps (sample a composition batch, loss, backward, Adam) after
warm-up steps; evaluation, logging and checkpoints are off. A *contender* is a set of config overrides
(``--contender NAME "--key value ..."``, repeatable; default: the defaults alone, as "default"); contenders of
one objective are timed in alternation, one step each in turn, so a load change on a shared machine hits all
alike, and the ratio of their medians is printed. ``--grad_shares`` also times the encoder gradient-share
computation that training runs every log_interval. Prints the machine's load average before and after.

    python benchmarks/train_step.py --steps 20 --objectives cvae nonvariational_mi
    python benchmarks/train_step.py --contender teacher_forced "--rollout_weight 0 --normalize_deltas false \\
        --valid_states false" --contender default ""
"""

from __future__ import annotations

import argparse
import os
import shlex
import statistics
import time

import torch

from svae_torchrl.arg_types import non_negative_int, positive_int
from svae_torchrl.cvae.config import OBJECTIVES, TrainConfig
from svae_torchrl.cvae.training import (
    build_loss,
    encoder_grad_shares,
    fit_delta_normalizer,
    fit_normalizer,
    make_batches,
    seed_everything,
)


class TimedRun:
    """One contender's model, optimiser and batches; :meth:`step` times one optimiser step."""

    def __init__(self, config: TrainConfig, batches, grad_shares: bool) -> None:
        seed_everything(config.seed)
        self.config, self.batches, self.grad_shares = config, batches, grad_shares
        self.loss = build_loss(config, batches.state_dim, batches.action_dim, fit_normalizer(config, batches),
                               fit_delta_normalizer(config, batches))
        self.optimiser = torch.optim.Adam(self.loss.parameters(), lr=config.lr)

    def step(self) -> float:
        start = time.perf_counter()
        out = self.loss(self.batches.sample(self.config.batch_size))
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        if self.grad_shares:
            encoder_grad_shares(out, self.loss)
        self.optimiser.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(self.loss.parameters(), self.config.max_grad_norm)
        self.optimiser.step()
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=positive_int, default=20, help="timed steps per objective and contender")
    parser.add_argument("--warmup", type=non_negative_int, default=3, help="untimed steps first")
    parser.add_argument("--objectives", nargs="+", default=list(OBJECTIVES), choices=OBJECTIVES)
    parser.add_argument("--contender", nargs=2, action="append", metavar=("NAME", "OVERRIDES"),
                        help='config overrides timed against the others, e.g. teacher_forced "--rollout_weight 0"')
    parser.add_argument("--data", default="", help="collected demonstrations (default: clip-tracking rollouts)")
    parser.add_argument("--grad_shares", action="store_true", help="also compute the encoder gradient shares")
    parser.add_argument("--threads", type=non_negative_int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    base = TrainConfig(data=args.data)
    contenders = [(name, TrainConfig.from_args(shlex.split(text), base)) for name, text in
                  (args.contender or [("default", "")])]
    batches = make_batches(base)
    print(f"default model: latent {base.latent_dim}, encoder {base.encoder_hidden}x2, WaveNet "
          f"{base.wavenet_channels} ch {base.wavenet_dilations}, policy {base.policy_hidden}; batch "
          f"{base.batch_size} x (1 + {len(base.subskills)}) windows of {base.complex_window}/{base.subskill_window}; "
          f"{batches.state_dim}-D states; torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"load average (1, 5, 15 min): {os.getloadavg()}")
    print(f"{'objective':>18} {'contender':>16} {'ms/step':>9} {'steps/s':>8} {'/ first':>8}")
    for objective in args.objectives:
        runs = [TimedRun(TrainConfig.from_args(["--objective", objective], config), batches, args.grad_shares)
                for _, config in contenders]
        times: list[list[float]] = [[] for _ in runs]
        for i in range(args.warmup + args.steps):
            for run, record in zip(runs, times, strict=True):
                seconds = run.step()
                if i >= args.warmup:
                    record.append(seconds)
        medians = [statistics.median(record) for record in times]
        for (name, _), median in zip(contenders, medians, strict=True):
            print(f"{objective:>18} {name:>16} {1e3 * median:>9.1f} {1 / median:>8.2f} {median / medians[0]:>7.2f}x")
    print(f"load average (1, 5, 15 min): {os.getloadavg()}")


if __name__ == "__main__":
    main()
