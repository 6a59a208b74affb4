"""mjhumanoid: DeepMimic's humanoid3d in MuJoCo, with DeepMimic's 197-D state, 36-D action and imitation tasks.

>>> import mjhumanoid
>>> env = mjhumanoid.load("walk", task_kwargs={"random": 0})
>>> timestep = env.reset()
>>> timestep.observation["state"].shape
(197,)
"""

import os
from pathlib import Path

from mjhumanoid import kernel_cache

if "MUJOCO_GL" not in os.environ and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ["MUJOCO_GL"] = "osmesa"  # no display: software rendering; a user's MUJOCO_GL or display wins
kernel_cache.refresh(Path(__file__).resolve().parent)  # before any kernel module loads its cached code

from mjhumanoid import suite  # noqa: E402
from mjhumanoid.tasks import ALL_TASKS, SUITE, load  # noqa: E402

__all__ = ["ALL_TASKS", "SUITE", "load", "suite"]
