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

os.environ.setdefault("MUJOCO_GL", "osmesa")  # headless by default; set MUJOCO_GL=egl or glfw to override
kernel_cache.refresh(Path(__file__).resolve().parent)  # before any kernel module loads its cached code

from mjhumanoid.tasks import ALL_TASKS, SUITE, load  # noqa: E402

__all__ = ["ALL_TASKS", "SUITE", "load"]
