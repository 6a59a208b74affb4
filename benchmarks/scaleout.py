"""Demonstration collection frames/s with 1 and 2 workers: local processes, and Ray actors (issue 13's targets).

Four contenders, each collecting episodes as ``python -m svae_torchrl.rl.collect`` does (the same skill and expert, as
many episodes, ``--envs`` humanoids per worker as one batched env): 1 and 2 processes (``--backend process``), 1 and
2 Ray actors (``--backend ray``, one local Ray on 127.0.0.1 started once, dashboard and usage statistics off); every
worker, and this process when it is the 1 process, runs one torch thread. Each round runs every contender once, the
order rotating from round to round; a contender's start-up (worker processes or actors, their imports and first
episodes: one per humanoid per worker) is not timed, then ``--episodes`` episodes are. Printed per round: each
contender's frames/s, the ratios 2 processes / 1 process and Ray 2 / Ray 1, and the load average; then the median
and range of each over the rounds. Targets: 2 processes >= 1.8x 1; Ray 2 workers >= 1.6x 1. Ratios mean something
only on a machine with 2 idle cores: read them next to the load average.

Each round also measures the machine's own ceiling: bare physics (``mj_step`` x 8 per control step from clip
states, no env, no policy, no torch) in 1 and 2 processes started together; "bare physics 2 / 1" is how far two
cores scale for this work whatever the code around it (shared caches and memory, a VM's cores).

    python benchmarks/scaleout.py                 # about 2-3 minutes
    python benchmarks/scaleout.py --quick         # a check that it runs (1 round, few episodes)
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import shutil
import statistics
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import mujoco
import numpy as np
import torch

import mjhumanoid
from mjhumanoid.catalogue import load_catalogue
from svae_torchrl import keys
from svae_torchrl.arg_types import one_of, positive_float, positive_int
from svae_torchrl.rl.collect import CollectConfig, make_episode_collector
from svae_torchrl.rl.data import collected_with
from svae_torchrl.rl.envs import EXPERTS, skill_names
from svae_torchrl.rl.ray_backend import ray_init_config

CONTENDERS = (("process", 1), ("process", 2), ("ray", 1), ("ray", 2))
SETTLE_S = 2.0  # pause after each contender, so that its workers have exited before the next one starts
RATIOS = {"2 processes / 1": (("process", 2), ("process", 1)), "Ray 2 / Ray 1": (("ray", 2), ("ray", 1))}
CEILING = "bare physics 2 / 1"  # the machine's own scaling for this work


def frames_per_second(skill: str, config: dict, backend: str, workers: int, num_envs: int, episodes: int) -> float:
    """Frames/s of ``episodes`` whole episodes, after every worker delivered its first ``num_envs`` (start-up)."""
    warmup = workers * num_envs
    torch.set_num_threads(1)  # the 1-process contender runs here as a worker does; a multi-process collector's
    # shutdown raises this process's thread count again
    collector = make_episode_collector(skill, list(range(2 * (warmup + episodes))), config, workers, num_envs,
                                       backend, None)
    try:
        seen, frames, start = 0, 0, None
        for batch in collector:
            ids = batch[keys.EPISODE_ID].reshape(-1)
            ids = ids[ids >= 0]  # surplus episodes of a worker done with its shard: not counted
            seen += int(torch.unique(ids).numel())
            if start is None:
                if seen >= warmup:
                    start = time.perf_counter()
                continue
            frames += ids.numel()
            if seen >= warmup + episodes:
                return frames / (time.perf_counter() - start)
    finally:
        collector.shutdown()
    raise RuntimeError("the collector stopped early")


def _bare_physics(clip: str, steps: int, start, seconds) -> None:  # runs in a spawned process
    """``steps`` control steps of bare physics from clip states, timed from ``start`` (a barrier) into ``seconds``."""
    env = mjhumanoid.load(clip)
    m, d, c = env.physics.model.ptr, env.physics.data.ptr, env.task.clip
    times = np.arange(steps) * env.control_timestep() % c.cycle_time
    states = [(c.qpos(t), c.qvel(t)) for t in times]
    start.wait(timeout=120)
    began = time.perf_counter()
    for qpos, qvel in states:
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_step(m, d, env._n_sub_steps)
    seconds.put(time.perf_counter() - began)


def bare_physics_rate(clip: str, processes: int, steps: int) -> float:
    """Control steps/s of bare physics summed over ``processes`` processes running at once."""
    ctx = multiprocessing.get_context("spawn")
    start, seconds = ctx.Barrier(processes), ctx.Queue()
    workers = [ctx.Process(target=_bare_physics, args=(clip, steps, start, seconds)) for _ in range(processes)]
    for w in workers:
        w.start()
    try:
        elapsed = [seconds.get(timeout=600) for _ in workers]
    finally:
        for w in workers:
            w.join(timeout=60)
    return processes * steps / max(elapsed)


def _remove(folder: Path, wait_s: float = 10.0) -> None:
    """Remove Ray's session folder, retrying while its exiting processes still write into it."""
    deadline = time.monotonic() + wait_s
    while folder.exists() and time.monotonic() < deadline:
        shutil.rmtree(folder, ignore_errors=True)
        time.sleep(0.5)


def _summary(values: list[float]) -> str:
    return f"{statistics.median(values):.2f} [{min(values):.2f}-{max(values):.2f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skill", type=one_of(skill_names(), "skill"), default="walk")
    parser.add_argument("--expert", type=one_of(EXPERTS, "expert"), default="deepmimic")
    parser.add_argument("--episodes", type=positive_int, default=32, help="timed episodes per contender and round")
    parser.add_argument("--envs", type=positive_int, default=4, help="humanoids per worker (one batched env)")
    parser.add_argument("--time_limit", type=positive_float, default=2.0, help="seconds per episode")
    parser.add_argument("--rounds", type=positive_int, default=3)
    parser.add_argument("--physics_steps", type=positive_int, default=10000,
                        help="control steps per process of the bare-physics ceiling")
    parser.add_argument("--quick", action="store_true", help="1 round of 8 episodes of 1 s: checks that it runs")
    args = parser.parse_args()
    if args.quick:
        args.rounds, args.episodes, args.time_limit, args.physics_steps = 1, 8, 1.0, 1000
    clip = load_catalogue()[args.skill].clip
    config = collected_with(asdict(CollectConfig(expert=args.expert, time_limit=args.time_limit)))

    import ray  # one local Ray for every Ray contender: its start is not part of any measurement

    os.environ["RAY_enable_worker_prestart"] = "0"  # no idle workers starting up while another contender runs

    ray_tmp = tempfile.mkdtemp(prefix="ray_", dir="/tmp")  # short: Ray's socket paths must stay < 108 characters
    ray.init(**ray_init_config(num_cpus=max(w for _, w in CONTENDERS), temp_dir=ray_tmp))
    print(f"{args.skill}, expert {args.expert}, {args.envs} humanoids per worker, {args.episodes} timed episodes "
          f"of {args.time_limit:g} s per contender, {args.rounds} round(s), {os.cpu_count()} cores")
    rates: dict[tuple[str, int], list[float]] = {c: [] for c in CONTENDERS}
    ratios: dict[str, list[float]] = {name: [] for name in (*RATIOS, CEILING)}
    bare: dict[int, list[float]] = {1: [], 2: []}  # control steps/s of bare physics in 1 and 2 processes
    loads = []
    try:
        for r in range(args.rounds):
            order = CONTENDERS[r % len(CONTENDERS):] + CONTENDERS[:r % len(CONTENDERS)]
            for backend, workers in order:
                rates[backend, workers].append(frames_per_second(args.skill, config, backend, workers, args.envs,
                                                                 args.episodes))
                time.sleep(SETTLE_S)
            for n in (1, 2) if r % 2 else (2, 1):
                bare[n].append(bare_physics_rate(clip, n, args.physics_steps))
            loads.append(os.getloadavg()[0])
            for name, (a, b) in RATIOS.items():
                ratios[name].append(rates[a][-1] / rates[b][-1])
            ratios[CEILING].append(bare[2][-1] / bare[1][-1])
            line = "  ".join(f"{b} {w}: {rates[b, w][-1]:6.0f}" for b, w in CONTENDERS)
            line += f"  bare physics 1: {bare[1][-1]:6.0f}  2: {bare[2][-1]:6.0f}"
            print(f"round {r + 1}: frames/s {line}  |  " + "  ".join(f"{n} {v[-1]:.2f}x" for n, v in ratios.items())
                  + f"  |  load {loads[-1]:.2f}", flush=True)
    finally:
        ray.shutdown()
        _remove(Path(ray_tmp))
    print("median [range] over rounds:")
    for backend, workers in CONTENDERS:
        print(f"  {backend} x{workers}: {_summary(rates[backend, workers])} frames/s")
    for n, values in bare.items():
        print(f"  bare physics x{n}: {_summary(values)} control steps/s")
    for name, values in ratios.items():
        print(f"  {name}: {_summary(values)}x")
    print(f"  load average (1 min) {_summary(loads)}; targets: 2 processes >= 1.8x, Ray 2 workers >= 1.6x")


if __name__ == "__main__":
    main()
