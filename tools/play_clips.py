"""Play every DeepMimic clip in mjhumanoid, kinematically and in physics, and print a table.

Kinematic: the character is set to the clip's pose and velocity at every control step and scored against the
clip (checks the reference path: the reward must be 1). Physics: from the clip's first frame, the clip's own pose
is the PD target at every step, with no policy, until the character falls or the time limit.

    python tools/play_clips.py [--clips walk jump] [--seconds 10]
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

import mjhumanoid
from mjhumanoid.tasks import CONTROL_TIMESTEP
from svae_torchrl.arg_types import one_of, positive_float


def play_kinematic(env, seconds: float) -> float:
    """Mean reward of the clip scored against itself."""
    env.reset()
    phys, task = env.physics, env.task
    rewards = []
    for k in range(int(round(seconds / CONTROL_TIMESTEP))):
        t = k * CONTROL_TIMESTEP
        phys.set_clip_state(*task.clip.reference(t))
        phys.data.time = t - task.start_time
        rewards.append(task.get_reward(phys))
    return float(np.mean(rewards))


def play_physics(env) -> tuple[float, float, bool]:
    """Mean reward, seconds until the episode ended, and whether it ended by a fall."""
    ts = env.reset()
    phys, task = env.physics, env.task
    rewards = []
    while not ts.last():
        ts = env.step(task.clip_pose_action(phys))
        rewards.append(ts.reward)
    return float(np.mean(rewards)), float(phys.data.time), task.fallen or task.diverged


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", nargs="*", type=one_of(mjhumanoid.ALL_TASKS, "clip"),
                        default=list(mjhumanoid.ALL_TASKS))
    parser.add_argument("--seconds", type=positive_float, default=10.0, help="time limit of each physics run")
    args = parser.parse_args()

    rows = []
    for name in tqdm(args.clips, desc="clips", unit="clip"):
        env = mjhumanoid.load(name, task_kwargs={"rsi": False}, environment_kwargs={"time_limit": args.seconds})
        cycle = env.task.clip.cycle_time
        kin = play_kinematic(env, min(cycle, args.seconds))
        reward, duration, fell = play_physics(env)
        rows.append((name, cycle, kin, reward, duration if fell else None))

    print()
    print("PD targets from the clip, no policy, from phase 0, 30 Hz control over 240 Hz stable PD")
    header = ("clip", "cycle (s)", "kinematic reward", "physics reward", "time to fall (s)")
    print(f"{header[0]:16s} {header[1]:>9s} {header[2]:>16s} {header[3]:>14s} {header[4]:>16s}")
    for name, cycle, kin, reward, fall in rows:
        fall_text = f"{fall:.2f}" if fall is not None else f"> {args.seconds:g}"
        print(f"{name:16s} {cycle:9.3f} {kin:16.4f} {reward:14.3f} {fall_text:>16s}")


if __name__ == "__main__":
    main()
