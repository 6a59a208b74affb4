"""Stability/accuracy/speed trade-off of the physics rate: the basis for the 240 Hz default.

For each rate, each clip is played from phase 0 for up to ``--seconds`` with (a) the clip's pose as PD target
and (b) DeepMimic's pre-trained policy where pybullet_data ships one; prints time to fall, mean reward and
control steps per second.

    python tools/physics_rate_sweep.py --rates 120 240 480 960 --clips walk jump backflip
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import mjhumanoid
from mjhumanoid.experts import SKILLS, DeepMimicPolicy
from svae_torchrl.arg_types import one_of, positive_float


def play(clip: str, rate: float, seconds: float, policy: DeepMimicPolicy | None) -> tuple[float, float, float]:
    env = mjhumanoid.load(clip, task_kwargs={"rsi": False, "physics_timestep": 1 / rate},
                          environment_kwargs={"time_limit": seconds})
    ts = env.reset()
    phys, task = env.physics, env.task
    rewards, start = [], time.perf_counter()
    with torch.no_grad():
        while not ts.last():
            if policy is None:
                action = task.clip_pose_action(phys)
            else:
                action = policy(torch.as_tensor(ts.observation["state"], dtype=torch.float32)).double().numpy()
            ts = env.step(action)
            rewards.append(ts.reward)
    rate_steps = len(rewards) / (time.perf_counter() - start)
    return float(phys.data.time), float(np.mean(rewards)), rate_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rates", type=positive_float, nargs="*", default=[120, 240, 480, 960])
    parser.add_argument("--clips", nargs="*", type=one_of(mjhumanoid.ALL_TASKS, "clip"),
                        default=["walk", "jump", "spinkick", "backflip"])
    parser.add_argument("--seconds", type=positive_float, default=10.0)
    args = parser.parse_args()
    print(f"{'rate (Hz)':>9s} {'clip':10s} {'controller':10s} {'time up (s)':>11s} {'reward':>7s} {'steps/s':>8s}")
    for rate in args.rates:
        for clip in args.clips:
            controllers = [("clip PD", None)]
            if clip in SKILLS:
                controllers.append(("policy", DeepMimicPolicy.from_skill(clip)))
            for label, policy in controllers:
                up, reward, sps = play(clip, rate, args.seconds, policy)
                print(f"{rate:9.0f} {clip:10s} {label:10s} {up:11.2f} {reward:7.3f} {sps:8.0f}", flush=True)


if __name__ == "__main__":
    main()
