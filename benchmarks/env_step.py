"""Control steps per second: mjhumanoid vs pybullet's DeepMimic env vs raw MuJoCo on the same states, same run.

All drive the same clip with the same actions (the clip's own pose as PD targets, 8 physics steps of 1/240 s
per 1/30 s action; pybullet is forced to 8 updates per action instead of its usual 8-or-9, and checks for a fall
once per action, as mjhumanoid does, not after every update as testrl does), in one process, restarting an
episode whenever the character falls. Two raw loops bound what the env could
reach, both over the very states the env goes through (its run is recorded once, untimed):

- ``raw + PD``: ``Physics.act`` (PD targets, then physics with stable PD recomputed every physics step) on the
  same actions and the same resets, without the dm_control env, state, reward or fall checks: the same
  trajectory, bit for bit (checked at the end of every run);
- ``raw mj_step``: ``mj_step`` x 8 from each recorded control-step state, with the torques of the env's last
  physics step of that control step held over all 8: the physics and contacts alone, from the same states.

In a round every contender runs the whole action sequence, the four taking turns ``--chunk`` control steps at a
time (tens of milliseconds), so that a slow spell of a shared machine (they last from a fraction of a second to
minutes) slows all terms of a ratio alike. Ratios are taken within each round; the median over rounds is
reported with its range.

    python benchmarks/env_step.py --clip walk --steps 2000 --repeats 5
    python benchmarks/env_step.py --noslip_iterations 0   # the model's contact setting traded for speed

``--noslip_iterations`` overrides the model's noslip solver (5; it keeps Bullet's hard friction, see
mjhumanoid/assets/README.md) in the mjhumanoid and raw loops, to measure what it costs.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator
from dataclasses import dataclass

import mujoco
import numpy as np
from tqdm import tqdm

import mjhumanoid
from mjhumanoid.motion import clip_path
from mjhumanoid.tasks import CONTROL_TIMESTEP, clip_pose_action
from pybullet_reference import PybulletDeepMimic
from svae_torchrl.arg_types import non_negative_int, positive_int


def clip_actions(env, steps: int) -> np.ndarray:
    """The clip's pose as PD targets at each control step, from phase 0."""
    phys, clip = env.physics, env.task.clip
    return np.stack([clip_pose_action(phys, clip, k * CONTROL_TIMESTEP) for k in range(steps)])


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


def _chunks(n: int, size: int) -> Iterator[range]:
    for begin in range(0, n, size):
        yield range(begin, min(begin + size, n))


def bench_mjhumanoid(clip: str, actions: np.ndarray, noslip: int | None, rec: Recording,
                     chunk: int) -> Iterator[float]:
    """The env (dm_control step: PD physics, fall and divergence checks, reward, state), resets included."""
    env = _load(clip, noslip, time_limit=1e9)
    env.reset()
    for steps in _chunks(len(actions), chunk):
        start = time.perf_counter()
        for k in steps:
            if env.step(actions[k]).last():
                env.reset()
        yield time.perf_counter() - start


def bench_raw(clip: str, actions: np.ndarray, noslip: int | None, rec: Recording, chunk: int) -> Iterator[float]:
    """Physics only: from each recorded control-step state, 8 x ``mj_step`` with the recorded torques held."""
    phys = _load(clip, noslip).physics
    m, d = phys.model.ptr, phys.data.ptr
    for steps in _chunks(len(actions), chunk):
        start = time.perf_counter()
        for k in steps:
            d.qpos[:], d.qvel[:], d.ctrl[:] = rec.qpos[k], rec.qvel[k], rec.ctrl[k]
            mujoco.mj_step(m, d, 8)
        yield time.perf_counter() - start


def bench_raw_pd(clip: str, actions: np.ndarray, noslip: int | None, rec: Recording,
                 chunk: int) -> Iterator[float]:
    """Physics and stable PD every substep (``Physics.act``) along the env's trajectory, resets included, with
    no dm_control env, state, reward or fall check."""
    env = _load(clip, noslip)
    env.reset()
    phys, start_qpos, start_qvel = env.physics, rec.qpos[0], rec.qvel[0]
    m, d = phys.model.ptr, phys.data.ptr
    for steps in _chunks(len(actions), chunk):
        start = time.perf_counter()
        for k in steps:
            phys.act(actions[k], 8)  # PD targets and the 8 stable-PD physics steps, one compiled call
            if rec.reset_after[k]:
                mujoco.mj_resetData(m, d)  # as the env's reset: zero warm start, time and controls
                phys.set_clip_state(start_qpos, start_qvel)
        yield time.perf_counter() - start
    if not np.array_equal(phys.data.qpos, rec.final_qpos):
        raise RuntimeError("raw + PD left the env's trajectory: the comparison would not be like for like")


def bench_pybullet(clip: str, actions: np.ndarray, noslip: int | None, rec: Recording,
                   chunk: int) -> Iterator[float]:
    """pybullet's DeepMimic env, doing per control step what mjhumanoid does (and pybullet's gym env): 8 updates,
    then one fall check, state and reward (its own contact solver: ``noslip`` does not apply)."""
    with PybulletDeepMimic(str(clip_path(clip))) as pb:
        pb.set_time(0.0)
        for steps in _chunks(len(actions), chunk):
            start = time.perf_counter()
            for k in steps:
                if pb.step(actions[k], n_updates=8, stop_at_contact=False)[2]:
                    pb.set_time(0.0)
            yield time.perf_counter() - start


CONTENDERS = {"pybullet": bench_pybullet, "mjhumanoid": bench_mjhumanoid, "raw mj_step": bench_raw,
              "raw + PD": bench_raw_pd}


def run_round(clip: str, actions: np.ndarray, noslip: int | None, rec: Recording, chunk: int) -> dict[str, float]:
    """Control steps per second of each contender over the whole action sequence, the contenders taking turns
    ``chunk`` steps at a time (each keeps its own episode going between turns)."""
    runs = {name: fn(clip, actions, noslip, rec, chunk) for name, fn in CONTENDERS.items()}
    seconds = dict.fromkeys(runs, 0.0)
    while runs:
        for name, run in list(runs.items()):
            try:
                seconds[name] += next(run)
            except StopIteration:
                del runs[name]
    return {name: len(actions) / s for name, s in seconds.items()}


#: (label, numerator, denominator, target) of each reported ratio of rates; a target is (">=", x) or ("<", x).
RATIOS = (
    ("mjhumanoid / pybullet", "mjhumanoid", "pybullet", (">=", 6.0)),
    ("raw mj_step / pybullet", "raw mj_step", "pybullet", None),
    ("raw + PD / pybullet", "raw + PD", "pybullet", None),
    ("raw mj_step / mjhumanoid", "raw mj_step", "mjhumanoid", ("<", 1.3)),  # the env's overhead over raw physics
    ("raw + PD / mjhumanoid", "raw + PD", "mjhumanoid", None),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", default="walk")
    parser.add_argument("--steps", type=positive_int, default=2000)
    parser.add_argument("--repeats", type=positive_int, default=5, help="rounds, each running every contender once")
    parser.add_argument("--chunk", type=positive_int, default=50, help="control steps per turn of a contender")
    parser.add_argument("--noslip_iterations", type=non_negative_int, default=None, help="override the model's 5")
    args = parser.parse_args()

    actions = clip_actions(mjhumanoid.load(args.clip, task_kwargs={"rsi": False}), args.steps)
    rec = record(args.clip, actions, args.noslip_iterations)
    runs: dict[str, list[float]] = {name: [] for name in CONTENDERS}
    for _ in tqdm(range(args.repeats), desc="rounds", leave=False):
        for name, rate in run_round(args.clip, actions, args.noslip_iterations, rec, args.chunk).items():
            runs[name].append(rate)
    noslip = "model's" if args.noslip_iterations is None else str(args.noslip_iterations)
    print(f"clip {args.clip}, {args.steps} control steps (1/30 s, 8 x 1/240 s physics) per run, {args.repeats} "
          f"rounds, turns of {args.chunk} steps, noslip iterations: {noslip}, {int(rec.reset_after.sum())} falls")
    for name, rates in runs.items():
        print(f"  {name:12s} {np.median(rates):8.0f} control steps/s (median; best {max(rates):.0f})")
    print("  ratios within each round, median [min - max] over rounds:")
    for label, num, den, target in RATIOS:
        ratios = np.array(runs[num]) / np.array(runs[den])
        line = f"  {label:26s} {np.median(ratios):5.2f}x [{ratios.min():.2f} - {ratios.max():.2f}]"
        if target is not None:
            op, bound = target
            passes = np.greater_equal if op == ">=" else np.less
            line += f"  target {op} {bound:g}: {'met' if passes(np.median(ratios), bound) else 'NOT met'} in the " \
                    f"median, in {int(passes(ratios, bound).sum())} of {len(ratios)} rounds"
        print(line)


if __name__ == "__main__":
    main()
