"""Same state, same action, one physics update in mjhumanoid and in pybullet: where do the dynamics differ?

Both start from the clip's pose at t, both take the DeepMimic policy's action (or the clip's own pose with
``--clip_pd``), both advance ``--updates`` x 1/240 s; prints, per link, the difference in the 197-D state's
angular velocities. States agree to 1e-5 before the step (tests/test_equivalence.py), so what differs after
it is the PD controller and the dynamics.

    python tools/compare_dynamics.py --skill walk --updates 1
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import mjhumanoid
from mjhumanoid.experts import DeepMimicPolicy
from mjhumanoid.motion import clip_path
from mjhumanoid.tasks import clip_pose_action
from pybullet_reference import PybulletDeepMimic
from svae_torchrl.arg_types import non_negative_float, positive_int


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skill", default="walk")
    parser.add_argument("--time", type=non_negative_float, default=0.0)
    parser.add_argument("--updates", type=positive_int, default=1)
    parser.add_argument("--clip_pd", action="store_true", help="act with the clip's pose instead of the policy")
    args = parser.parse_args()

    env = mjhumanoid.load(args.skill, task_kwargs={"rsi": False})
    env.reset()
    phys, clip = env.physics, env.task.clip
    phys.set_clip_state(*clip.reference(args.time))
    with PybulletDeepMimic(str(clip_path(args.skill))) as pb:
        pb.set_time(args.time)
        before = pb.state()
        if args.clip_pd:
            action = clip_pose_action(phys, clip, args.time)
        else:
            with torch.no_grad():
                action = DeepMimicPolicy.from_skill(args.skill)(torch.as_tensor(before, dtype=torch.float32))
            action = action.double().numpy()
        theirs, _, _ = pb.step(action, n_updates=args.updates)
    phys.set_pd_targets(action)
    phys.step(args.updates)
    ours = phys.deepmimic_state(clip.phase(args.time + args.updates / 240))
    print(f"after {args.updates} update(s) of 1/240 s: max |pose diff| {np.abs(ours - theirs)[:107].max():.4f}")
    print(f"{'link':15s} {'pybullet angular velocity':>28s} {'mjhumanoid':>28s}")
    for i, name in enumerate(phys.layout.names):
        sl = slice(107 + 6 * i + 3, 107 + 6 * i + 6)
        theirs_text, ours_text = np.array2string(theirs[sl], precision=3), np.array2string(ours[sl], precision=3)
        print(f"{name:15s} {theirs_text:>28s} {ours_text:>28s}")


if __name__ == "__main__":
    main()
