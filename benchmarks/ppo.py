"""PPO fine-tuning frames/s of this checkout against another (e.g. the commit before the batched env), alternating.

Each round runs PPO fine-tuning (``svae-finetune``, or an older checkout's ``scripts/finetune_policy.py``) in both
checkouts, one after the other, with the same settings and no evaluations but the compulsory first and last, and
reads the frames/s of collection plus updates from their ``log.csv``, from iteration 3 on: iteration 1 includes the
workers' start-up, and iterations 1-2 update only the critic (``critic_warmup``), so they would flatter both builds.
``--contender NAME ARGS`` adds this checkout run with other settings (e.g. another recipe) to each round.

    git archive <commit> | tar -x -C /tmp/before
    python benchmarks/ppo.py --baseline /tmp/before --iterations 6 --repeats 3 \
        [--contender critic1 "--critic_epochs 1"]
"""

from __future__ import annotations

import argparse
import csv
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from svae_torchrl.arg_types import positive_int
from svae_torchrl.config_cli import ConfigError, ConfigParser
from svae_torchrl.rl.ppo import FinetuneConfig

ROOT = Path(__file__).resolve().parents[1]
FIRST_TIMED = FinetuneConfig.critic_warmup + 1  # after the start-up (1) and the critic-only warm-up iterations


def ppo_rate(checkout: Path, iterations: int, extra: list[str]) -> tuple[float, float]:
    """Frames per second of iterations 3.. of one short fine-tuning run: of collection and updates, and of the
    collection alone."""
    with tempfile.TemporaryDirectory() as out:
        entry = ["scripts/finetune_policy.py"] if (checkout / "scripts" / "finetune_policy.py").is_file() \
            else ["-m", "svae_torchrl.rl.ppo"]
        command = [sys.executable, *entry, "--skill", "walk", "--iterations", str(iterations),
                   "--eval_interval", "1000", "--eval_seconds", "0.5", "--eval_random_starts", "1",
                   "--progress", "false", "--out_dir", out, *extra]
        env = {**os.environ, "PYTHONPATH": str(checkout)}
        subprocess.run(command, cwd=checkout, env=env, check=True, capture_output=True, timeout=1800)
        with (Path(out) / "log.csv").open() as f:
            rows = [r for r in csv.DictReader(f) if int(r["iteration"]) >= FIRST_TIMED]
    frames = len(rows) * (int(rows[0]["frames"]) // int(rows[0]["iteration"]))  # frames_per_batch each
    collect = sum(float(r["collect_s"]) for r in rows)
    return frames / (collect + sum(float(r["update_s"]) for r in rows)), frames / collect


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True, help="the other checkout (its repository root)")
    parser.add_argument("--iterations", type=positive_int, default=6)
    parser.add_argument("--repeats", type=positive_int, default=2)
    parser.add_argument("--envs_per_worker", type=positive_int, default=16,
                        help="this checkout's batched envs per worker")
    parser.add_argument("--contender", nargs=2, action="append", default=[], metavar=("NAME", "ARGS"),
                        help="also run this checkout with these svae-finetune arguments (repeatable)")
    args = parser.parse_args()
    if args.iterations < FIRST_TIMED:
        parser.error(f"--iterations must be >= {FIRST_TIMED}: the timed iterations start at {FIRST_TIMED}")
    now = ["--envs_per_worker", str(args.envs_per_worker)]
    contenders = {"before": (args.baseline.resolve(), []), "now": (ROOT, now),
                  **{name: (ROOT, now + shlex.split(extra)) for name, extra in args.contender}}
    if len(contenders) != 2 + len(args.contender):
        parser.error("contender names must differ from each other and from 'before' and 'now'")
    for name, extra in args.contender:  # refused now, not after the first rounds
        try:
            ConfigParser(FinetuneConfig).parse(shlex.split(extra))
        except (ConfigError, ValueError) as err:
            parser.error(f"--contender {name}: {err}")
    rates: dict[str, list[tuple[float, float]]] = {name: [] for name in contenders}
    for _ in range(args.repeats):
        for name, (checkout, extra) in contenders.items():
            rates[name].append(ppo_rate(checkout, args.iterations, extra))
    print(f"PPO fine-tuning, walk, 4096 frames per iteration, 2 workers, iterations {FIRST_TIMED}-{args.iterations}, "
          f"{args.repeats} rounds; load {os.getloadavg()}")
    for k, what, target in ((0, "collection + updates", 4.0), (1, "collection alone", None)):
        before = np.array([r[k] for r in rates["before"]])
        print(f"  {what}: before {np.median(before):.0f} frames/s")
        for name in list(contenders)[1:]:
            rate = np.array([r[k] for r in rates[name]])
            ratios = rate / before
            line = (f"    {name}: {np.median(rate):.0f} frames/s, {np.median(ratios):.2f}x before "
                    f"[{ratios.min():.2f} - {ratios.max():.2f}]")
            if target is not None:
                line += f" (target >= {target:g}: {'met' if np.median(ratios) >= target else 'NOT met'})"
            print(line)


if __name__ == "__main__":
    main()
