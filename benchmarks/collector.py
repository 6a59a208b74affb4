"""Frames per second of TorchRL collectors over mjhumanoid against a raw loop of the same env and policy.

Three figures, same skill, env settings and policy (the tracking expert, root assist on, so episodes run to the
time limit): a raw ``policy -> env.step_and_maybe_reset`` loop, ``Collector`` in the same process, and
``MultiSyncCollector`` with 1 and with 2 worker processes (the first batch, which includes start-up, is not timed).
Targets: collector >= 80% of the raw loop; two workers >= 1.7x one.

    python benchmarks/collector.py [--skill walk] [--frames 3000]
"""

from __future__ import annotations

import argparse
import functools
import os
import time

from torchrl.collectors import Collector, MultiSyncCollector

from svae_torchrl.arg_types import positive_int
from svae_torchrl.rl.envs import expert_policy, make_env, make_worker_env

FRAMES_PER_BATCH = 200  # per worker


def raw_loop(make, policy, frames: int) -> float:
    """Frames per second of a hand-written policy/step loop."""
    env = make()
    td = env.reset()
    td = env.step_and_maybe_reset(policy(td))[1]  # warm-up step
    start = time.perf_counter()
    for _ in range(frames):
        _, td = env.step_and_maybe_reset(policy(td))
    return frames / (time.perf_counter() - start)


def timed(collector, frames: int) -> float:
    """Frames per second of a collector after its first batch."""
    iterator = iter(collector)
    next(iterator)
    start, done = time.perf_counter(), 0
    for batch in iterator:
        done += batch.numel()
        if done >= frames:
            break
    rate = done / (time.perf_counter() - start)
    collector.shutdown()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skill", default="walk")
    parser.add_argument("--frames", type=positive_int, default=3000, help="timed frames per measurement")
    args = parser.parse_args()
    make = functools.partial(make_env, args.skill, seed=0, root_assist=True)
    make_worker = functools.partial(make_worker_env, args.skill, seed=0, root_assist=True)
    policy = functools.partial(expert_policy, "tracking", args.skill)

    raw = raw_loop(make, policy(), args.frames)
    single = timed(Collector(make(), policy(), frames_per_batch=FRAMES_PER_BATCH, total_frames=-1,
                             auto_register_policy_transforms=False), args.frames)
    multi = {n: timed(MultiSyncCollector([make_worker] * n, policy_factory=policy,
                                         frames_per_batch=FRAMES_PER_BATCH * n, total_frames=-1,
                                         auto_register_policy_transforms=False), args.frames)
             for n in (1, 2)}
    print(f"\n{args.skill}, tracking expert + root assist, {os.cpu_count()} CPU cores, frames per second:")
    print(f"raw env loop                {raw:8.0f}")
    print(f"Collector (same process)    {single:8.0f}   {single / raw:5.2f} x raw (target >= 0.80: "
          f"{'met' if single >= 0.8 * raw else 'NOT met'})")
    print(f"MultiSyncCollector, 1 worker {multi[1]:7.0f}")
    print(f"MultiSyncCollector, 2 workers {multi[2]:6.0f}   {multi[2] / multi[1]:5.2f} x 1 worker (target >= 1.70: "
          f"{'met' if multi[2] >= 1.7 * multi[1] else 'NOT met'})")


if __name__ == "__main__":
    main()
