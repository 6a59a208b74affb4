"""Control steps per second: mjhumanoid vs pybullet's DeepMimic env vs raw MuJoCo on the same states, same run.

All drive the same clip with the same actions (the clip's own pose as PD targets, 8 physics steps of 1/240 s
per 1/30 s action; pybullet is forced to 8 updates per action instead of its usual 8-or-9), one after the other
in one process, restarting an episode whenever the character falls. Two raw loops bound what the env could
reach, both over the very states the env goes through (its run is recorded once, untimed):

- ``raw + PD``: ``Physics.step`` (physics with stable PD recomputed every physics step) on the same actions and
  the same resets, without the dm_control env, state, reward or fall checks: the same trajectory, bit for bit
  (checked at the end of every run);
- ``raw mj_step``: ``mj_step`` x 8 from each recorded control-step state, with the torques of the env's last
  physics step of that control step held over all 8: the physics and contacts alone, from the same states.

    python scripts/bench_env.py --clip walk --steps 2000
    python scripts/bench_env.py --noslip-iterations 0   # the model's contact setting traded for speed

``--noslip-iterations`` overrides the model's noslip solver (5; it keeps Bullet's hard friction, see
mjhumanoid/assets/README.md) in the mjhumanoid and raw loops, to measure what it costs.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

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


def _load(clip: str, noslip: int | None, **environment_kwargs):
    env = mjhumanoid.load(clip, task_kwargs={"random": 0, "rsi": False}, environment_kwargs=environment_kwargs)
    if noslip is not None:
        env.physics.model.opt.noslip_iterations = noslip
    return env


@dataclass
class Recording:
    """The env's run: per control step the state it started from, the torques of its last physics step, and
    whether the episode restarted after it."""

    qpos: np.ndarray
    qvel: np.ndarray
    ctrl: np.ndarray
    reset_after: np.ndarray
    final_qpos: np.ndarray  # after the last control step


def record(clip: str, actions: np.ndarray, noslip: int | None) -> Recording:
    env = _load(clip, noslip, time_limit=1e9)
    env.reset()
    data = env.physics.data
    qpos, qvel, ctrl, resets = [], [], [], []
    for a in actions:
        qpos.append(data.qpos.copy())
        qvel.append(data.qvel.copy())
        ts = env.step(a)
        ctrl.append(data.ctrl.copy())
        resets.append(ts.last())
        if ts.last():
            env.reset()
    return Recording(np.array(qpos), np.array(qvel), np.array(ctrl), np.array(resets), data.qpos.copy())


def bench_mjhumanoid(clip: str, actions: np.ndarray, noslip: int | None, rec: Recording) -> float:
    env = _load(clip, noslip, time_limit=1e9)
    ts = env.reset()
    start = time.perf_counter()
    for a in actions:
        ts = env.step(a)
        if ts.last():
            ts = env.reset()
    return len(actions) / (time.perf_counter() - start)


def bench_raw(clip: str, actions: np.ndarray, noslip: int | None, rec: Recording) -> float:
    """Physics only: from each recorded control-step state, 8 x ``mj_step`` with the recorded torques held."""
    phys = _load(clip, noslip).physics
    m, d = phys.model.ptr, phys.data.ptr
    start = time.perf_counter()
    for q, v, u in zip(rec.qpos, rec.qvel, rec.ctrl, strict=True):
        d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, u
        mujoco.mj_step(m, d, 8)
    return len(actions) / (time.perf_counter() - start)


def bench_raw_pd(clip: str, actions: np.ndarray, noslip: int | None, rec: Recording) -> float:
    """Physics and stable PD every substep (``Physics.step``) along the env's trajectory, resets included, with
    no dm_control env, state, reward or fall check."""
    env = _load(clip, noslip)
    env.reset()
    phys, start_qpos, start_qvel = env.physics, rec.qpos[0], rec.qvel[0]
    m, d = phys.model.ptr, phys.data.ptr
    start = time.perf_counter()
    for a, reset in zip(actions, rec.reset_after, strict=True):
        phys.set_pd_targets(a)
        phys.step(8)
        if reset:
            mujoco.mj_resetData(m, d)  # as the env's reset: zero warm start, time and controls
            phys.set_clip_state(start_qpos, start_qvel)
    rate = len(actions) / (time.perf_counter() - start)
    if not np.array_equal(phys.data.qpos, rec.final_qpos):
        raise RuntimeError("raw + PD left the env's trajectory: the comparison would not be like for like")
    return rate


def bench_pybullet(clip: str, actions: np.ndarray, noslip: int | None, rec: Recording) -> float:
    """pybullet's DeepMimic env (its own contact solver: ``noslip`` does not apply)."""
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
    parser.add_argument("--repeats", type=int, default=3, help="rounds; each contender's best is reported")
    parser.add_argument("--noslip-iterations", type=int, default=None, help="override the model's 5")
    args = parser.parse_args()

    actions = clip_actions(mjhumanoid.load(args.clip, task_kwargs={"rsi": False}), args.steps)
    rec = record(args.clip, actions, args.noslip_iterations)
    contenders = (("pybullet", bench_pybullet), ("mjhumanoid", bench_mjhumanoid), ("raw mj_step", bench_raw),
                  ("raw + PD", bench_raw_pd))
    runs: dict[str, list[float]] = {name: [] for name, _ in contenders}
    for _ in range(args.repeats):  # rounds interleave the contenders, so a slow spell of the machine hits all
        for name, fn in contenders:
            runs[name].append(fn(args.clip, actions, args.noslip_iterations, rec))
    rates = {name: max(r) for name, r in runs.items()}
    noslip = "model's" if args.noslip_iterations is None else str(args.noslip_iterations)
    print(f"clip {args.clip}, {args.steps} control steps (1/30 s, 8 x 1/240 s physics), best of {args.repeats}, "
          f"noslip iterations: {noslip}, {int(rec.reset_after.sum())} falls")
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
