"""Track every clip with the reference-tracking expert, with and without root assistance, and print a table.

Per clip, from the clip's first frame: seconds until the episode ended by a fall (capped by ``--seconds``), mean
joint-angle error (rad: the rotation angle between actual and clip orientation of each spherical joint, the
absolute angle difference of each revolute joint, averaged over joints and steps), mean root position error (m),
mean reward, and the mean root-assist force and torque magnitude (N, N m) when it is on.

    python tools/track_clips.py [--clips walk backflip] [--seconds 10]
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

import mjhumanoid
from mjhumanoid import quaternion as quat
from mjhumanoid.experts import TrackingExpert
from svae_torchrl.arg_types import one_of, positive_float


def joint_angle_error(layout, qpos: np.ndarray, reference: np.ndarray) -> float:
    """Mean over the actuated joints of the angle between the actual and reference joint positions (rad)."""
    errors = []
    for i in layout.of_kind("ball"):
        idx = layout.qpos_index(int(i))
        errors.append(np.linalg.norm(quat.to_rotvec(quat.mul(reference[idx], quat.conj(qpos[idx])))))
    for i in layout.of_kind("hinge"):
        adr = layout.qpos_adr[int(i)]
        errors.append(abs(reference[adr] - qpos[adr]))
    return float(np.mean(errors))


def track(clip: str, seconds: float, root_assist: bool) -> dict:
    """One episode of the tracking expert on ``clip`` from its first frame."""
    env = mjhumanoid.load(clip, task_kwargs={"rsi": False, "root_assist": root_assist, "extra_observations": True},
                          environment_kwargs={"time_limit": seconds})
    expert = TrackingExpert(clip)
    phys, task = env.physics, env.task
    ts = env.reset()
    joint, root, rewards = [], [], []
    while not ts.last():
        ts = env.step(expert.action(float(ts.observation["clip_time"][0])))
        reference = task.clip.qpos(task.clip_time(phys))
        joint.append(joint_angle_error(phys.layout, phys.data.qpos, reference))
        root.append(float(np.linalg.norm(phys.data.qpos[:3] - reference[:3])))
        rewards.append(ts.reward)
    force, torque = task.mean_assist()
    fell = task.fallen or task.diverged
    return {"up": float(phys.data.time), "fell": fell, "joint": float(np.mean(joint)), "root": float(np.mean(root)),
            "reward": float(np.mean(rewards)), "force": force, "torque": torque}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", nargs="*", type=one_of(mjhumanoid.ALL_TASKS, "clip"),
                        default=list(mjhumanoid.ALL_TASKS))
    parser.add_argument("--seconds", type=positive_float, default=10.0, help="cap on each episode (s)")
    args = parser.parse_args()

    rows = [(clip, assist, track(clip, args.seconds, assist))
            for clip in tqdm(args.clips, desc="clips", unit="clip") for assist in (False, True)]
    print(f"\nTracking expert (clip pose one control step ahead as PD targets), from phase 0, cap {args.seconds:g} s")
    print(f"{'clip':16s} {'assist':>6s} {'up (s)':>7s} {'fell':>5s} {'joint err (rad)':>15s} {'root err (m)':>12s} "
          f"{'reward':>7s} {'force (N)':>9s} {'torque (N m)':>12s}")
    for clip, assist, r in rows:
        print(f"{clip:16s} {'on' if assist else 'off':>6s} {r['up']:7.2f} {'yes' if r['fell'] else 'no':>5s} "
              f"{r['joint']:15.3f} {r['root']:12.3f} {r['reward']:7.3f} {r['force']:9.1f} {r['torque']:12.1f}")


if __name__ == "__main__":
    main()
