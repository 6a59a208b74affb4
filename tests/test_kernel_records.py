"""The compiled kernels' records stay current: rebuilt for a new timestep or mjData, fall-contact changes seen,
mismatched data refused; and numba's cache is cleared when a kernel module changes."""

from __future__ import annotations

import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest

import mjhumanoid
from mjhumanoid import kernel_cache
from mjhumanoid import mujoco_c as mjc
from mjhumanoid.physics import DEFAULT_FALL_CONTACT_BODIES


def _clip_action(env) -> np.ndarray:
    return env.task.clip_pose_action(env.physics)


def test_a_new_timestep_after_stepping_steps_as_a_physics_built_with_it():
    changed = mjhumanoid.load("walk", task_kwargs={"rsi": False})
    changed.reset()
    changed.step(_clip_action(changed))  # the controller's record is built for 1/240 s
    fresh = mjhumanoid.load("walk", task_kwargs={"rsi": False, "physics_timestep": 1 / 480})
    fresh.reset()
    changed.physics.model.opt.timestep = 1 / 480
    mujoco.mj_copyData(fresh.physics.data.ptr, fresh.physics.model.ptr, changed.physics.data.ptr)
    action, before = _clip_action(changed), changed.physics.data.qpos.copy()
    for env in (changed, fresh):
        env.physics.act(action, 16)
    np.testing.assert_array_equal(changed.physics.data.qpos, fresh.physics.data.qpos)
    assert not np.array_equal(changed.physics.data.qpos, before)


def _drop_into_the_floor(env) -> None:
    physics = env.physics
    physics.data.qpos[2] -= 0.7  # the torso onto the floor
    mujoco.mj_forward(physics.model.ptr, physics.data.ptr)


def test_fall_contact_bodies_changed_after_stepping_take_effect():
    env = mjhumanoid.load("walk", task_kwargs={"random": 0}, environment_kwargs={"time_limit": 5})
    physics = env.physics
    for fall_bodies, falls in (((), False), (DEFAULT_FALL_CONTACT_BODIES, True)):
        env.reset()
        env.step(_clip_action(env))  # the records exist by now
        physics.set_fall_contact_bodies(fall_bodies)
        _drop_into_the_floor(env)
        assert physics.fall_contact() == falls
        ts = env.step(_clip_action(env))
        assert env.task.fallen == falls and ts.last() == falls


def test_views_of_mismatched_data_are_refused():
    env = mjhumanoid.load("walk")
    other = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body>"
                                           "</worldbody></mujoco>")
    with pytest.raises(ValueError, match="not of this model"):
        mjc.data_views(env.physics.model.ptr, mujoco.MjData(other))
    with pytest.raises(ValueError, match="another model"):
        env.physics.stable_pd.advance(mjc.data_views(other, mujoco.MjData(other)), 1)


def _package_copy(tmp_path: Path) -> Path:
    package = Path(mjhumanoid.__file__).resolve().parent
    copy = tmp_path / "pkg"
    (copy / "__pycache__").mkdir(parents=True)
    for path in package.glob("*.py"):
        shutil.copy(path, copy / path.name)
    return copy


def test_every_module_that_compiles_is_covered_by_the_kernel_cache():
    package = Path(mjhumanoid.__file__).resolve().parent
    compiled = {path.relative_to(package).with_suffix("").as_posix() for path in package.rglob("*.py")
                if "numba.njit" in path.read_text() or "numba.experimental" in path.read_text()}
    assert compiled <= set(kernel_cache.kernel_modules(package))
    assert {"control_step", "physics", "stable_pd", "motion", "reward", "mujoco_c", "compiled_record"} <= compiled


@pytest.mark.parametrize("module", ["compiled_record", "control_step", "motion", "mujoco_c", "physics", "reward",
                                    "stable_pd"])
def test_the_kernel_cache_is_cleared_when_any_kernel_module_changes(tmp_path, module):
    package = _package_copy(tmp_path)
    cached = package / "__pycache__" / "control_step.control_step_kernel-60.py311.nbi"
    cached.write_bytes(b"index")
    assert kernel_cache.refresh(package) and not cached.exists()  # no stamp yet: cleared
    cached.write_bytes(b"index")
    assert not kernel_cache.refresh(package) and cached.exists()  # sources unchanged: kept
    source = package / f"{module}.py"
    source.write_text(source.read_text() + "\n# an edit\n")
    assert kernel_cache.refresh(package) and not cached.exists()  # a callee changed: cleared


def test_a_new_kernel_module_is_covered_without_being_listed(tmp_path):
    package = _package_copy(tmp_path)
    kernel_cache.refresh(package)
    (package / "new_kernels.py").write_text("import numba\n\n\n@numba.njit(cache=True)\ndef f(x):\n    return x\n")
    assert "new_kernels" in kernel_cache.kernel_modules(package)
    assert kernel_cache.refresh(package)


def test_a_kernel_module_in_a_subpackage_is_covered_and_its_cache_cleared(tmp_path):
    """A kernel moved into a subpackage caches in that subpackage's ``__pycache__``: an edit to it, or to a module
    it calls, must clear that cache too."""
    package = _package_copy(tmp_path)
    sub = package / "kernels"
    (sub / "__pycache__").mkdir(parents=True)
    (sub / "__init__.py").write_text("")
    (sub / "moved.py").write_text("import numba\n\n\n@numba.njit(cache=True)\ndef f(x):\n    return x\n")
    assert "kernels/moved" in kernel_cache.kernel_modules(package)
    cached = sub / "__pycache__" / "moved.f-4.py311.nbi"
    cached.write_bytes(b"index")
    assert kernel_cache.refresh(package) and not cached.exists()  # no stamp yet: cleared
    cached.write_bytes(b"index")
    assert not kernel_cache.refresh(package) and cached.exists()  # unchanged: kept
    (package / "physics.py").write_text((package / "physics.py").read_text() + "\n# an edit\n")
    assert kernel_cache.refresh(package) and not cached.exists()  # a top-level callee changed: cleared
    cached.write_bytes(b"index")
    (sub / "moved.py").write_text((sub / "moved.py").read_text() + "\n# an edit\n")
    assert kernel_cache.refresh(package) and not cached.exists()  # the subpackage's module changed: cleared
