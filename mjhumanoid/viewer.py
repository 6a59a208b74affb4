"""dm_control's interactive viewer on an mjhumanoid task, with an expert acting (needs a display)::

    python -m mjhumanoid.viewer backflip --expert deepmimic

Space pauses, Backspace restarts the episode, the mouse moves the camera (dm_control's viewer keys). Without a
display, write a video instead: ``python -m mjhumanoid.render TASK --expert NAME --out clip.mp4``.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> None:
    display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if display and os.environ.setdefault("MUJOCO_GL", "glfw") != "glfw":  # before dm_control picks its backend
        sys.exit(f"dm_control's viewer draws with GLFW, but MUJOCO_GL={os.environ['MUJOCO_GL']}: "
                 "unset it or set MUJOCO_GL=glfw")
    import mjhumanoid
    from mjhumanoid.experts.acting import EXPERTS, dm_control_policy

    parser = argparse.ArgumentParser(prog="mjhumanoid-viewer", description=__doc__.splitlines()[0])
    parser.add_argument("task", choices=mjhumanoid.ALL_TASKS, metavar="TASK",
                        help=f"one of: {', '.join(mjhumanoid.ALL_TASKS)}")
    parser.add_argument("--expert", choices=EXPERTS, default="deepmimic", help="who acts (default: deepmimic)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    parser.add_argument("--rsi", action="store_true", help="start episodes at a random phase of the clip")
    parser.add_argument("--visualize_reward", action="store_true", help="colour the character by its reward")
    args = parser.parse_args(argv)
    if not display:
        sys.exit("mjhumanoid-viewer needs a display (DISPLAY is unset); for a video without one use: "
                 "mjhumanoid-render TASK --expert NAME --out clip.mp4")
    from dm_control import viewer

    env = mjhumanoid.suite.load("humanoid3d", args.task, task_kwargs={"random": args.seed, "rsi": args.rsi},
                                visualize_reward=args.visualize_reward)
    try:
        policy = dm_control_policy(args.expert, env)
    except ValueError as err:
        parser.error(str(err))
    viewer.launch(env, policy=policy)


if __name__ == "__main__":
    main()
