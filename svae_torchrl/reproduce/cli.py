"""Reproduce the paper end to end: demonstrations, every objective x seed x task, Figure 3, videos, report.html.

    svae-reproduce --preset quick --out runs/quick       # what bash scripts/run.sh runs
    svae-reproduce --preset paper --out runs/paper       # 2 tasks x 4 objectives x 5 seeds
    svae-reproduce --preset quick --out runs/q2 --demos runs/quick/demos --seeds 1 \\
        --expert kick=tracking --train lr=1e-3 --override 'spinkick/*/*' lmbda=0.5
    svae-reproduce --preset quick --out runs/z0 --objectives cvae --protocols main --noise_std 0
    svae-reproduce --preset paper --out /shared/runs/paper --ray_address HEAD:6379   # runs on a cluster

Rerun with the same --out to continue: finished stages and runs are skipped, interrupted runs resume. Exits 1
when a training run crashed (the others still finish; the report lists it), 2 on a usage error.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")

from svae_torchrl.arg_types import int_in, non_negative_float, positive_int  # noqa: E402
from svae_torchrl.config_cli import ConfigError, parse_assignments  # noqa: E402
from svae_torchrl.cvae.config import TrainConfig  # noqa: E402
from svae_torchrl.folder_lock import FolderLockedError  # noqa: E402
from svae_torchrl.reproduce import reproduce  # noqa: E402
from svae_torchrl.reproduce.presets import EXPERT_SPECS, PRESETS  # noqa: E402
from svae_torchrl.rl.envs import NOISE_SCALES  # noqa: E402
from svae_torchrl.rl.ray_backend import BACKENDS, ray_init_config  # noqa: E402

#: Ceilings of the reproduction's counts: training seeds per task and objective, training runs in parallel.
MAX_SEEDS, MAX_WORKERS = 1000, 1024


def _expert(text: str) -> tuple[str, str]:
    skill, sep, spec = text.partition("=")
    if not sep or spec not in EXPERT_SPECS:
        raise argparse.ArgumentTypeError(f"expected SKILL=EXPERT with EXPERT one of {', '.join(EXPERT_SPECS)}")
    return skill, spec


def main(argv: list[str] | None = None) -> int:
    """``svae-reproduce``: the exit status (0, 1 when a training run crashed, 2 on a usage error)."""
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="svae-reproduce", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    parser.add_argument("--out", type=Path, required=True, help="output folder (rerun to continue)")
    parser.add_argument("--demos", type=Path, help="dataset folder to reuse or fill (default OUT/demos)")
    parser.add_argument("--tasks", nargs="+", help="composite skills (default: the preset's)")
    parser.add_argument("--objectives", nargs="+", help="objectives (default: the preset's)")
    parser.add_argument("--seeds", type=int_in(1, MAX_SEEDS),
                        help=f"number of seeds, 0..N-1, N at most {MAX_SEEDS} (default: the preset's)")
    parser.add_argument("--steps", type=positive_int,
                        help="optimiser steps per run (a multiple of the eval interval)")
    parser.add_argument("--workers", type=int_in(1, MAX_WORKERS),
                        help=f"training runs in parallel, at most {MAX_WORKERS} (default: the preset's)")
    parser.add_argument("--backend", choices=BACKENDS, default=None,
                        help="ray: each training run is a Ray task (pip install ray==2.60.0); default process, or "
                             "ray with --ray_address")
    parser.add_argument("--ray_address", default=None,
                        help="the Ray cluster of the training runs (HOST:PORT of `ray start --head`, or auto; its "
                             "nodes must share this checkout and --out); default RAY_ADDRESS, else a local Ray on "
                             "127.0.0.1 with --workers CPUs")
    parser.add_argument("--expert", type=_expert, action="append", default=[], metavar="SKILL=EXPERT",
                        help=f"expert of a skill's demonstrations: {', '.join(EXPERT_SPECS)}")
    parser.add_argument("--protocols", nargs="+", choices=("main", "zeroshot", "bootstrap"),
                        help="protocols to run (default: the preset's; main is required)")
    parser.add_argument("--noise_std", type=non_negative_float,
                        help="action noise of the demonstrations (default: the preset's)")
    parser.add_argument("--noise_scale", choices=NOISE_SCALES,
                        help="its unit: action (every entry alike) or a_norm (DeepMimic's per-entry action std)")
    parser.add_argument("--train", action="append", default=[], metavar="KEY=VALUE",
                        help="a TrainConfig field (svae-train --help lists them) set for every run (repeatable)")
    parser.add_argument("--override", nargs="+", action="append", default=[], metavar=("PATTERN", "KEY=VALUE"),
                        help="TrainConfig fields set for the runs whose id (task/objective/seedK) matches the "
                             "fnmatch PATTERN (repeatable)")
    args = parser.parse_args(argv)

    preset = PRESETS[args.preset]
    changes: dict[str, object] = {}
    for name in ("tasks", "objectives", "protocols"):
        if getattr(args, name):
            changes[name] = tuple(getattr(args, name))
    if args.seeds is not None:
        changes["seeds"] = tuple(range(args.seeds))
    for name in ("steps", "workers"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    try:
        if args.train:
            changes["train"] = {**preset.train, **parse_assignments(TrainConfig, args.train)}
        overrides = [(pattern, parse_assignments(TrainConfig, fields)) for pattern, *fields in args.override]
    except ConfigError as err:
        parser.error(str(err))
    demos = {name: getattr(args, name) for name in ("noise_std", "noise_scale") if getattr(args, name) is not None}
    if args.expert:
        demos["experts"] = (*preset.demos.experts, *args.expert)
    if demos:
        changes["demos"] = dataclasses.replace(preset.demos, **demos)
    backend = args.backend or ("ray" if args.ray_address else "process")
    if backend == "process" and args.ray_address:
        parser.error("--ray_address needs --backend ray")
    ray_init = None
    if backend == "ray":
        try:
            ray_init = ray_init_config(args.ray_address, num_cpus=changes.get("workers", preset.workers))
        except ImportError as err:  # Ray is not installed
            parser.error(str(err))
    try:
        preset = preset.replace(**changes)
        return 1 if reproduce(preset, args.out, demos=args.demos, overrides=overrides,
                              ray_init=ray_init) else 0
    except (ValueError, KeyError, FileNotFoundError, FolderLockedError) as err:
        print(f"svae-reproduce: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
