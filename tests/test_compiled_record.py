"""The kernels' numba records survive numba's on-disk cache: a fresh process that loads the compiled kernels
from it (instead of compiling them) steps the env exactly as this process does, and code it compiles anew can
still read the records those cached kernels built."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

import mjhumanoid

_STEP_WALK = """
import json, numba, numpy as np, mjhumanoid
from mjhumanoid import control_step, motion, mujoco_c, physics, reward, stable_pd
env = mjhumanoid.load("walk", task_kwargs={"random": 7})
env.reset()
for _ in range(20):
    ts = env.step(env.task.clip_pose_action(env.physics))
kernels = (control_step.control_step_kernel, mujoco_c._new_data_views, physics._new_physics_record,
           stable_pd._new_controller_record, physics._new_act_record, motion._new_clip_record,
           reward._new_reward_record, control_step.new_step_record)  # the env's kernel and every record built
hits = [sum(kernel.stats.cache_hits.values()) for kernel in kernels]
# A kernel compiled now must still read a record that a cached constructor built.
root_height = numba.njit(lambda rec: rec.sim.qpos[2])(env.physics.kernel_record)
print(json.dumps({"state": ts.observation["state"].tolist(), "reward": ts.reward, "cache_hits": hits,
                  "root_height": root_height, "qpos": env.physics.data.qpos[2]}))
"""


def _step_walk_here() -> tuple[np.ndarray, float]:
    env = mjhumanoid.load("walk", task_kwargs={"random": 7})
    env.reset()
    for _ in range(20):
        ts = env.step(env.task.clip_pose_action(env.physics))
    return ts.observation["state"], ts.reward


def test_a_fresh_process_runs_the_cached_kernels_and_matches():
    state, reward = _step_walk_here()  # compiles (or loads) and so fills the cache
    out = subprocess.run([sys.executable, "-c", _STEP_WALK], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert min(result["cache_hits"]) >= 1, f"compiled, not loaded from numba's cache: {result['cache_hits']}"
    np.testing.assert_array_equal(result["state"], state)
    assert result["reward"] == reward
    assert result["root_height"] == result["qpos"]
