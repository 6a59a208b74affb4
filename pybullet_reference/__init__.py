"""pybullet's DeepMimic humanoid3d env, the reference implementation, driven headless and directly.

Installed with the project (pyproject's package list) for the parity tests, ``tools/`` and ``benchmarks/``; the
simulator never imports it.

The dynamics, state, reward and termination are pybullet's own code (``PyBulletDeepMimicEnv.update``,
``set_action``, ``calc_reward``, ``need_new_action`` and ``HumanoidStablePD``); this module only builds the
scene as ``PyBulletDeepMimicEnv.reset()`` does, but on a ``pybullet.DIRECT`` client, and imports those modules
without running ``pybullet_envs/__init__.py`` (which needs gym).

pybullet's world is y-up (gravity -y) and its quaternions are x, y, z, w.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import importlib.util
import io
import math
import os
import sys
import types
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import numpy as np

__all__ = ["FALL_CONTACT_BODIES", "ReferenceModules", "load_reference_modules", "PybulletDeepMimic"]

#: ``--fall_contact_bodies`` of DeepMimic's humanoid3d args (run_humanoid3d_walk_args.txt and most others):
#: every link but the ankles (5, 11) ends the episode when it touches the ground.
FALL_CONTACT_BODIES: tuple[int, ...] = (0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 12, 13, 14)
#: DeepMimic's control period: ``PyBulletDeepMimicEnv.need_new_action`` asks for an action every 1/30 s.
CONTROL_PERIOD = 1.0 / 30.0
NUM_LINKS = 15


class ReferenceModules(NamedTuple):
    """pybullet and its DeepMimic port, imported without gym."""

    pybullet: types.ModuleType
    pybullet_data: types.ModuleType
    bullet_client: types.ModuleType
    env: types.ModuleType  # pybullet_deep_mimic_env
    humanoid_stable_pd: types.ModuleType
    humanoid_pose_interpolator: types.ModuleType
    motion_capture_data: types.ModuleType


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence stdout and stderr, Python prints and pybullet's C-level chatter alike (exceptions still raise)."""
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        libc.fflush(None)
        for fd, copy in zip((1, 2), saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


def load_reference_modules() -> ReferenceModules:
    """Import pybullet's DeepMimic env modules without executing ``pybullet_envs/__init__.py``.

    If ``pybullet_envs`` is not imported yet, bare package objects with the right ``__path__`` stand in for
    ``pybullet_envs`` (the deep_mimic package ``__init__`` files are empty and import normally).
    """
    if "pybullet_envs" not in sys.modules:
        spec = importlib.util.find_spec("pybullet_envs")
        if spec is None or spec.submodule_search_locations is None:
            raise ImportError("pybullet_envs is not installed")
        package = types.ModuleType("pybullet_envs")
        package.__path__ = list(spec.submodule_search_locations)
        package.__package__ = "pybullet_envs"
        sys.modules["pybullet_envs"] = package
    with _quiet():
        pybullet = importlib.import_module("pybullet")
        prefix = "pybullet_envs.deep_mimic.env."
        return ReferenceModules(
            pybullet=pybullet,
            pybullet_data=importlib.import_module("pybullet_data"),
            bullet_client=importlib.import_module("pybullet_utils.bullet_client"),
            env=importlib.import_module(prefix + "pybullet_deep_mimic_env"),
            humanoid_stable_pd=importlib.import_module(prefix + "humanoid_stable_pd"),
            humanoid_pose_interpolator=importlib.import_module(prefix + "humanoid_pose_interpolator"),
            motion_capture_data=importlib.import_module(prefix + "motion_capture_data"),
        )


class _Args:
    """The one argument ``HumanoidStablePD`` reads from DeepMimic's ArgParser."""

    def __init__(self, fall_contact_bodies: Sequence[int]) -> None:
        self._fall_contact_bodies = [int(b) for b in fall_contact_bodies]

    def parse_ints(self, key: str) -> list[int]:
        if key != "fall_contact_bodies":
            raise KeyError(key)
        return list(self._fall_contact_bodies)


class PybulletDeepMimic:
    """pybullet's DeepMimic humanoid3d env (the reference implementation), driven directly.

    ``env`` is a ``PyBulletDeepMimicEnv`` whose scene was built here; ``humanoid`` its ``HumanoidStablePD``;
    ``client`` the DIRECT bullet client. The clock starts at t = 0 (``set_time(0)``).
    """

    def __init__(
        self,
        motion_file: str | os.PathLike[str],
        time_step: float = 1.0 / 240.0,
        fall_contact_bodies: Sequence[int] = FALL_CONTACT_BODIES,
    ) -> None:
        mods = load_reference_modules()
        self._pb = mods.pybullet
        self.time_step = float(time_step)
        with _quiet():
            client = mods.bullet_client.BulletClient(connection_mode=mods.pybullet.DIRECT)
            client.setAdditionalSearchPath(mods.pybullet_data.getDataPath())
            z2y = client.getQuaternionFromEuler([-math.pi * 0.5, 0, 0])
            plane = client.loadURDF("plane_implicit.urdf", [0, 0, 0], z2y, useMaximalCoordinates=True)
            client.setGravity(0, -9.8, 0)
            client.setPhysicsEngineParameter(numSolverIterations=10)
            client.changeDynamics(plane, linkIndex=-1, lateralFriction=0.9)
            mocap = mods.motion_capture_data.MotionCaptureData()
            mocap.Load(os.fspath(motion_file))
            humanoid = mods.humanoid_stable_pd.HumanoidStablePD(
                client, mocap, self.time_step, False, _Args(fall_contact_bodies)
            )
            client.setTimeStep(self.time_step)
            client.setPhysicsEngineParameter(numSubSteps=1)
        env_cls = mods.env.PyBulletDeepMimicEnv
        env = env_cls.__new__(env_cls)  # its __init__ would connect through SHARED_MEMORY first
        env.enable_draw = False
        env._num_agents = 1
        env._pybullet_client = client
        env._planeId = plane
        env._mocapData = mocap
        env._humanoid = humanoid
        env._useStablePD = True
        env._isInitialized = True
        env.timeStep = self.time_step
        self.client: Any = client
        self.env: Any = env
        self.humanoid: Any = humanoid
        self._joints: list[int] = list(humanoid._jointIndicesAll)
        self._pos_sizes: list[int] = list(humanoid._jointDofCounts)
        self._vel_sizes: list[int] = [3 if n == 4 else 1 for n in self._pos_sizes]
        self.last_num_updates = 0  # updates the last step() ran
        self.set_time(0.0)

    # -- clock -----------------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """The env's sim time ``PyBulletDeepMimicEnv.t``."""
        return float(self.env.t)

    @property
    def cycle_time(self) -> float:
        """Clip period: first frame's duration x (frames - 1), as pybullet computes it."""
        return float(self.humanoid.getCycleTime())

    def set_time(self, t: float) -> None:
        """``PyBulletDeepMimicEnv.reset()`` with startTime = t, then the agent's first action request.

        Like reset(), sim and kin models take the clip's pose and velocity at t. Unlike reset(), which leaves
        the kin model's base wherever it was (``resetPose`` passes ``initBase=False`` for it), the kin base is
        also posed, as ``update()`` would, so that ``reward()`` before the first ``step()`` compares against
        the reference at t. DeepMimic's loop never reads that reward, and the kin model has no collisions, so
        nothing it consumes changes.
        """
        env, humanoid = self.env, self.humanoid
        env.t = float(t)
        humanoid.setSimTime(env.t)
        humanoid.resetPose()
        humanoid.resetPose()
        env.needs_update_time = env.t - 1
        humanoid.initializePose(humanoid._poseInterpolator, humanoid._kin_model, initBase=True)
        env.need_new_action(0)  # the first decision: starts the env's 30 Hz clock at t

    # -- RL interface ----------------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """(197,) ``HumanoidStablePD.getState()``: phase, root height, 15 x (pos 3, quat wxyz 4), 15 x 6 vel."""
        return np.asarray(self.env.record_state(0), dtype=np.float64)

    def reward(self) -> float:
        """``calc_reward()``: kin pose re-interpolated at the current sim time, then ``getReward``.

        The kin model sleeps from the first ``stepSimulation`` on, so after any update its joint velocities
        read 0 and the velocity term penalises the sim's joint velocities themselves; only the root angular
        velocity is compared with the reference (the interpolator's). Right after ``set_time`` the kin joint
        velocities are the reference's.
        """
        return float(self.env.calc_reward(0))

    def terminated(self) -> bool:
        """``HumanoidStablePD.terminates()``: a fall-contact body touches anything but itself."""
        return bool(self.humanoid.terminates())

    def step(self, action: np.ndarray, n_updates: int | None = None,
             stop_at_contact: bool = True) -> tuple[np.ndarray, float, bool]:
        """One control step as pybullet's DeepMimic RL loop runs it; returns (state, reward, terminated).

        ``set_action(action)`` (36-D angle-axis/angle targets), then ``update(time_step)`` until the env's
        ``need_new_action`` fires again: that is 8 updates only when t accumulates exactly; at 1/240 the
        summed time mostly falls just short of ``decision + 1/30`` and 9 updates run. Pass ``n_updates`` to
        run exactly that many instead (the env's clock then restarts at the end). As ``testrl.update_world``
        does, ``terminates()`` is checked after every update and the step stops at the first contact; with
        ``stop_at_contact=False`` it is checked once, after the last update, as pybullet's gym env
        (``HumanoidDeepBulletEnv.step``) and mjhumanoid do. State and reward are read at the end, when the agent
        would read them for its next decision.
        """
        if n_updates is not None and n_updates < 1:
            raise ValueError(f"n_updates must be >= 1, got {n_updates}")
        env = self.env
        env.set_action(0, [float(a) for a in action])
        done = False
        count = 0
        while True:
            env.update(self.time_step)
            count += 1
            if stop_at_contact and self.terminated():
                done = True
                break
            if n_updates is None:
                if env.need_new_action(0):
                    break
            elif count >= n_updates:
                env.needs_update_time = env.t + CONTROL_PERIOD
                break
        if not stop_at_contact:
            done = self.terminated()
        self.last_num_updates = count
        return self.state(), self.reward(), done

    # -- physical state --------------------------------------------------------------------------------
    def physical_state(self) -> dict[str, np.ndarray]:
        """The sim model's state as pybullet reports it (world frame, y-up, quaternions xyzw).

        Keys: ``base_pos`` (3), ``base_orn`` (4), ``base_lin_vel`` (3), ``base_ang_vel`` (3), ``joint_pos``
        (36: per non-fixed joint in DeepMimic order chest, neck, r hip, r knee, r ankle, r shoulder, r elbow,
        l hip, l knee, l ankle, l shoulder, l elbow, a quaternion or an angle) and ``joint_vel`` (28: 3 or 1).
        """
        pb, sim = self._pb, self.humanoid._sim_model
        cid = self.client._client
        pos, orn = pb.getBasePositionAndOrientation(sim, physicsClientId=cid)
        lin, ang = pb.getBaseVelocity(sim, physicsClientId=cid)
        joints = pb.getJointStatesMultiDof(sim, self._joints, physicsClientId=cid)
        return {
            "base_pos": np.array(pos, dtype=np.float64),
            "base_orn": np.array(orn, dtype=np.float64),
            "base_lin_vel": np.array(lin, dtype=np.float64),
            "base_ang_vel": np.array(ang, dtype=np.float64),
            "joint_pos": np.array([x for j in joints for x in j[0]], dtype=np.float64),
            "joint_vel": np.array([x for j in joints for x in j[1]], dtype=np.float64),
        }

    def set_physical_state(self, ps: dict[str, np.ndarray]) -> None:
        """Put the sim model into ``ps`` (as ``physical_state()`` returns it); the clock and kin model stay."""
        pb, sim = self._pb, self.humanoid._sim_model
        cid = self.client._client
        pb.resetBasePositionAndOrientation(sim, _floats(ps["base_pos"]), _floats(ps["base_orn"]), physicsClientId=cid)
        pb.resetBaseVelocity(sim, _floats(ps["base_lin_vel"]), _floats(ps["base_ang_vel"]), physicsClientId=cid)
        pb.resetJointStatesMultiDof(
            sim,
            self._joints,
            targetValues=_split(ps["joint_pos"], self._pos_sizes),
            targetVelocities=_split(ps["joint_vel"], self._vel_sizes),
            physicsClientId=cid,
        )

    def link_states(self) -> np.ndarray:
        """(15, 13) per link: COM position, COM-frame orientation xyzw, linear and angular velocity (world)."""
        links = self._pb.getLinkStates(
            self.humanoid._sim_model,
            list(range(NUM_LINKS)),
            computeLinkVelocity=1,
            computeForwardKinematics=1,
            physicsClientId=self.client._client,
        )
        return np.array([[*ls[0], *ls[1], *ls[6], *ls[7]] for ls in links], dtype=np.float64)

    def inertias(self) -> tuple[np.ndarray, np.ndarray]:
        """((15, 3) local inertia diagonals, (15,) masses) of links 0-14 as pybullet simulates them.

        pybullet recomputes inertia from the collision shapes and masses (the URDF's 0.1 entries are unused).
        """
        infos = [
            self._pb.getDynamicsInfo(self.humanoid._sim_model, j, physicsClientId=self.client._client)
            for j in range(NUM_LINKS)
        ]
        return np.array([i[2] for i in infos], dtype=np.float64), np.array([i[0] for i in infos], dtype=np.float64)

    # -- lifetime --------------------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if self.client._client >= 0:
            self.client.disconnect()

    def __enter__(self) -> PybulletDeepMimic:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _floats(x: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(x).ravel()]


def _split(flat: np.ndarray, sizes: Sequence[int]) -> list[list[float]]:
    values = _floats(flat)
    if len(values) != sum(sizes):
        raise ValueError(f"expected {sum(sizes)} values, got {len(values)}")
    bounds = np.cumsum([0, *sizes])
    return [values[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
