"""Control steps per second: mjhumanoid vs pybullet's DeepMimic env vs a raw ``mj_step`` loop, same run.

All drive the same clip with the same actions (the clip's own pose as PD targets, 8 physics steps of 1/240 s
per 1/30 s action; pybullet is forced to 8 updates per action instead of its usual 8-or-9), one after the other
in one process, restarting an episode whenever the character falls. Two raw loops bound what the env could
reach: ``mj_step`` alone (motors off: physics and contacts only) and
``mj_step`` with stable PD recomputed every physics step (what the env simulates, without the env).

    python scripts/bench_env.py --clip walk --steps 2000
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

import mjhumanoid
from mjhumanoid.motion import clip_path
from mjhumanoid.pybullet_reference import PybulletDeepMimic

CONTROL_DT = 1 / 30


def clip_actions(env, steps: int) -> np.ndarray:
    """The clip's pose as PD targets at each control step, from phase 0."""
    phys, clip = env.physics, env.task.clip
    return np.stack([phys.pd_targets_as_action(clip.qpos((k + 1) * CONTROL_DT)) for k in range(steps)])


def bench_mjhumanoid(clip: str, actions: np.ndarray) -> float:
    env = mjhumanoid.load(clip, task_kwargs={"random": 0, "rsi": False}, environment_kwargs={"time_limit": 1e9})
    ts = env.reset()
    start = time.perf_counter()
    for a in actions:
        ts = env.step(a)
        if ts.last():
            ts = env.reset()
    return len(actions) / (time.perf_counter() - start)


def _raw_env(clip: str):
    env = mjhumanoid.load(clip, task_kwargs={"random": 0, "rsi": False})
    env.reset()
    return env.physics


def bench_raw(clip: str, actions: np.ndarray) -> float:
    """Physics only: 8 x ``mj_step`` per action, motors off, back to the start pose whenever the root is low."""
    phys = _raw_env(clip)
    m, d = phys.model.ptr, phys.data.ptr
    qpos0, qvel0 = phys.data.qpos.copy(), phys.data.qvel.copy()
    start = time.perf_counter()
    for _ in actions:
        mujoco.mj_step(m, d, 8)
        if d.qpos[2] < 0.5:
            d.qpos[:], d.qvel[:] = qpos0, qvel0
    return len(actions) / (time.perf_counter() - start)


def bench_raw_pd(clip: str, actions: np.ndarray) -> float:
    """Physics and stable PD every substep (``Physics.step``), with no dm_control env, state or reward."""
    phys = _raw_env(clip)
    start = time.perf_counter()
    for a in actions:
        phys.set_pd_targets(a)
        phys.step(8)
    return len(actions) / (time.perf_counter() - start)


def bench_pybullet(clip: str, actions: np.ndarray) -> float:
    with PybulletDeepMimic(str(clip_path(clip))) as pb:
        pb.set_time(0.0)
        start = time.perf_counter()
        for a in actions:
            _, _, done = pb.step(a, n_updates=8)
            if done:
                pb.set_time(0.0)
        return len(actions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", default="walk")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3, help="best of N for each contender")
    args = parser.parse_args()

    actions = clip_actions(mjhumanoid.load(args.clip, task_kwargs={"rsi": False}), args.steps)
    rates = {
        name: max(fn(args.clip, actions) for _ in range(args.repeats))
        for name, fn in (("pybullet", bench_pybullet), ("mjhumanoid", bench_mjhumanoid), ("raw mj_step", bench_raw),
                         ("raw + PD", bench_raw_pd))
    }
    print(f"clip {args.clip}, {args.steps} control steps (1/30 s, 8 x 1/240 s physics), best of {args.repeats}")
    for name, rate in rates.items():
        print(f"  {name:12s} {rate:8.0f} control steps/s")
    print(f"  mjhumanoid / pybullet       = {rates['mjhumanoid'] / rates['pybullet']:.2f}x  (target >= 6x)")
    print(f"  raw mj_step / pybullet      = {rates['raw mj_step'] / rates['pybullet']:.2f}x")
    print(f"  raw + PD / pybullet         = {rates['raw + PD'] / rates['pybullet']:.2f}x")
    overhead = rates["raw mj_step"] / rates["mjhumanoid"] - 1
    print(f"  env overhead over raw mj_step = {overhead:.0%}  (target < 30%)")
    print(f"  env overhead over raw + PD    = {rates['raw + PD'] / rates['mjhumanoid'] - 1:.0%}")


if __name__ == "__main__":
    main()
