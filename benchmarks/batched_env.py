"""Frames per second of the batched env against a plain loop of the dm_control env, same actions, same run.

Contenders, all on the same clip from phase 0 (no RSI), restarting an episode when it ends (a fall, or the
10 s limit), in one process, taking turns ``--chunk`` control steps at a time so that a slow spell of a shared
machine slows all terms of a ratio alike (ratios are taken within each round; median and range reported):

- ``dm_control env``: ``mjhumanoid.load`` stepped in a Python loop (the reference);
- ``vector env``: :class:`mjhumanoid.vector.VectorImitation`, N humanoids, numpy, one compiled call per step;
- ``batched TorchRL``: :func:`svae_torchrl.rl.envs.make_batched_env`, N rows, ``step_and_maybe_reset``;
- ``single TorchRL``: :func:`svae_torchrl.rl.envs.make_env` (DMControlWrapper + DoubleToFloat + StepCounter);
- with ``--policy``, DeepMimic's actor in the loop: the dm_control env with the actor at batch 1, and the batched
  TorchRL env with the actor's forward batched over its N rows.

Actions are the clip's pose one control step ahead as PD targets (the same sequence for every row). With
``--processes``, the batched TorchRL env also runs in 1 and in 2 processes at once (rounds alternating), for the
aggregate frames/s; that figure needs 2 idle cores (``uptime`` is printed).

    python benchmarks/batched_env.py --num_envs 16 --steps 600 --repeats 3 --policy --processes
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterator

import numpy as np
import torch
from tqdm import tqdm

import mjhumanoid
from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts import DeepMimicPolicy
from mjhumanoid.tasks import CONTROL_TIMESTEP, clip_pose_action
from mjhumanoid.vector import VectorImitation
from svae_torchrl import keys
from svae_torchrl.arg_types import positive_int
from svae_torchrl.rl.envs import make_batched_env, make_env

TIME_LIMIT = 10.0


def clip_actions(clip: str, steps: int) -> np.ndarray:
    """The clip's pose one control step ahead as PD targets, from phase 0."""
    env = mjhumanoid.load(clip, task_kwargs={"rsi": False})
    return np.stack([clip_pose_action(env.physics, env.task.clip, k * CONTROL_TIMESTEP) for k in range(steps)])


def _chunks(n: int, size: int) -> Iterator[range]:
    for begin in range(0, n, size):
        yield range(begin, min(begin + size, n))




def dm_control_env(clip, actions, chunk, policy=None):
    env = mjhumanoid.load(clip, task_kwargs={"rsi": False}, environment_kwargs={"time_limit": TIME_LIMIT})
    ts = env.reset()
    for steps in _chunks(len(actions), chunk):
        start = time.perf_counter()
        for k in steps:
            if policy is None:
                action = actions[k]
            else:
                with torch.no_grad():
                    action = policy(torch.as_tensor(ts.observation["state"], dtype=torch.float32)).double().numpy()
            ts = env.step(action)
            if ts.last():
                ts = env.reset()
        yield time.perf_counter() - start, len(steps)


def vector_env(clip, actions, n, chunk):
    vec = VectorImitation(clip, n, seeds=[0] * n, time_limit=TIME_LIMIT, task_kwargs={"rsi": False})
    batch = np.repeat(actions[:, None], n, axis=1)
    for steps in _chunks(len(actions), chunk):
        start = time.perf_counter()
        for k in steps:
            vec.step(batch[k], auto_reset=True)
        yield time.perf_counter() - start, n * len(steps)


def _torchrl_loop(env, actions, chunk, frames_per_step, policy=None):
    batch = torch.as_tensor(actions, dtype=torch.float32)
    td = env.reset()
    for steps in _chunks(len(actions), chunk):
        start = time.perf_counter()
        for k in steps:
            if policy is None:
                td[keys.ACTION] = batch[k].expand_as(env.action_spec.zero())
            else:
                with torch.no_grad():
                    td = policy(td)
            _, td = env.step_and_maybe_reset(td)
        yield time.perf_counter() - start, frames_per_step * len(steps)


def batched_torchrl(skill, actions, n, chunk, policy=None):
    env = make_batched_env(skill, n, seed=0, rsi=False, time_limit=TIME_LIMIT)
    yield from _torchrl_loop(env, actions, chunk, n, policy)


def single_torchrl(skill, actions, chunk):
    yield from _torchrl_loop(make_env(skill, seed=0, rsi=False, time_limit=TIME_LIMIT), actions, chunk, 1)


def run_round(contenders: dict[str, Callable[[], Iterator[tuple[float, int]]]]) -> dict[str, float]:
    """Frames per second of each contender, the contenders taking turns (each keeps its episodes going)."""
    runs = {name: make() for name, make in contenders.items()}
    seconds, frames = dict.fromkeys(runs, 0.0), dict.fromkeys(runs, 0)
    while runs:
        for name, run in list(runs.items()):
            try:
                s, f = next(run)
                seconds[name] += s
                frames[name] += f
            except StopIteration:
                del runs[name]
    return {name: frames[name] / seconds[name] for name in seconds}


def _process_worker(args: tuple) -> tuple[float, int]:
    """One process stepping the batched TorchRL env; returns (seconds, frames) of the timed loop."""
    skill, n, actions, barrier = args
    torch.set_num_threads(1)
    env = make_batched_env(skill, n, seed=0, rsi=False, time_limit=TIME_LIMIT)
    for _ in _torchrl_loop(env, actions[:5], 5, n):  # warm up
        pass
    barrier.wait()
    seconds = frames = 0
    for s, f in _torchrl_loop(env, actions, len(actions), n):
        seconds, frames = seconds + s, frames + f
    return seconds, frames


def processes_rate(skill: str, n: int, actions: np.ndarray, count: int) -> float:
    """Aggregate frames/s of ``count`` processes stepping at once (each timed from a common start barrier)."""
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        barrier = manager.Barrier(count)
        with ctx.Pool(count) as pool:
            results = pool.map(_process_worker, [(skill, n, actions, barrier)] * count)
    return sum(f for _, f in results) / max(s for s, _ in results)


def _ratio_line(label: str, runs: dict[str, list[float]], num: str, den: str, target: float | None) -> str:
    ratios = np.array(runs[num]) / np.array(runs[den])
    line = f"  {label:44s} {np.median(ratios):5.2f}x [{ratios.min():.2f} - {ratios.max():.2f}]"
    if target is not None:
        line += f"  target >= {target:g}: {'met' if np.median(ratios) >= target else 'NOT met'}"
    return line


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skill", default="walk")
    parser.add_argument("--num_envs", type=positive_int, default=16)
    parser.add_argument("--steps", type=positive_int, default=600, help="control steps per contender and round")
    parser.add_argument("--repeats", type=positive_int, default=3, help="rounds")
    parser.add_argument("--chunk", type=positive_int, default=20, help="control steps per turn of a contender")
    parser.add_argument("--policy", action="store_true", help="also run DeepMimic's actor in the loop")
    parser.add_argument("--processes", action="store_true", help="also measure 1 against 2 processes")
    args = parser.parse_args()
    skill, clip = args.skill, load_catalogue()[args.skill].clip
    torch.set_num_threads(1)
    actions, n, chunk = clip_actions(clip, args.steps), args.num_envs, args.chunk
    contenders = {
        "dm_control env": lambda: dm_control_env(clip, actions, chunk),
        "vector env": lambda: vector_env(clip, actions, n, chunk),
        "batched TorchRL": lambda: batched_torchrl(skill, actions, n, chunk),
        "single TorchRL": lambda: single_torchrl(skill, actions, chunk),
    }
    if args.policy:
        actor = DeepMimicPolicy.from_skill(args.skill)
        module = actor.as_tensordict_module(keys.STATE, keys.ACTION)
        contenders["dm_control env + actor (batch 1)"] = lambda: dm_control_env(clip, actions, chunk, actor)
        contenders["batched TorchRL + actor (batched)"] = lambda: batched_torchrl(skill, actions, n, chunk, module)
    runs: dict[str, list[float]] = {name: [] for name in contenders}
    for _ in tqdm(range(args.repeats), desc="rounds", leave=False):
        for name, rate in run_round(contenders).items():
            runs[name].append(rate)
    print(f"{args.skill}, N = {n}, {args.steps} control steps per contender and round, {args.repeats} rounds, "
          f"turns of {chunk} steps, torch threads 1, {os.cpu_count()} cores; load {os.getloadavg()}")
    for name, rates in runs.items():
        print(f"  {name:34s} {np.median(rates):8.0f} frames/s (median; best {max(rates):.0f})")
    print("  ratios within each round, median [min - max]:")
    print(_ratio_line("batched TorchRL / dm_control env", runs, "batched TorchRL", "dm_control env", 0.9))
    print(_ratio_line("vector env / dm_control env", runs, "vector env", "dm_control env", None))
    print(_ratio_line("single TorchRL / dm_control env", runs, "single TorchRL", "dm_control env", None))
    if args.policy:
        print(_ratio_line("batched TorchRL + actor / dm_control env", runs, "batched TorchRL + actor (batched)",
                          "dm_control env", 0.8))
        print(_ratio_line("batched TorchRL + actor / dm_control + actor", runs, "batched TorchRL + actor (batched)",
                          "dm_control env + actor (batch 1)", None))
    if args.processes:
        rates = {1: [], 2: []}
        for _ in tqdm(range(args.repeats), desc="process rounds", leave=False):
            for count in (1, 2):
                rates[count].append(processes_rate(args.skill, n, actions, count))
        ratios = np.array(rates[2]) / np.array(rates[1])
        print(f"  batched TorchRL in 1 process {np.median(rates[1]):.0f}, in 2 processes {np.median(rates[2]):.0f} "
              f"frames/s: {np.median(ratios):.2f}x [{ratios.min():.2f} - {ratios.max():.2f}] (target >= 1.8: "
              f"{'met' if np.median(ratios) >= 1.8 else 'NOT met'}); load {os.getloadavg()}")


if __name__ == "__main__":
    main()
