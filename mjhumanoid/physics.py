"""dm_control Physics for humanoid3d: DeepMimic's 197-D state, stable-PD targets, fall contacts, divergence."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from functools import cached_property
from pathlib import Path

import mujoco
import numba
import numpy as np
from dm_control import mujoco as dm_mujoco
from numba.experimental import structref

from mjhumanoid import mujoco_c as mjc
from mjhumanoid.compiled_record import compiled_record
from mjhumanoid.layout import Layout
from mjhumanoid.stable_pd import StablePD, advance_kernel

__all__ = ["Physics", "PhysicsRecord", "SCENE_XML", "STATE_SIZE", "ACTION_SIZE", "act_kernel", "set_targets_kernel",
           "deepmimic_state_kernel", "diverged_kernel", "fall_contact_kernel"]

SCENE_XML = Path(__file__).resolve().parent / "assets" / "scene.xml"
STATE_SIZE = 197  # phase (1) + root height (1) + 15 links x (pos 3 + quat 4) + 15 links x (lin 3 + ang 3)
ACTION_SIZE = 36  # 8 spherical joints x angle-axis (4) + 4 revolute joints x angle (1)
#: MuJoCo warnings that mean the simulation has blown up.
#: DeepMimic's fall_contact_bodies for humanoid3d: every link but the ankles (5 and 11).
DEFAULT_FALL_CONTACT_BODIES = (0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 12, 13, 14)
_DIVERGENCE_WARNINGS = np.array([mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                                 mujoco.mjtWarning.mjWARN_BADQVEL], dtype=np.int64)


class PhysicsRecord(structref.StructRefProxy):
    """A humanoid3d ``mjData`` (its DataViews, ``sim``) with the index tables compiled code reads it with (see
    :meth:`Physics.kernel_record`)."""


_PHYSICS_FIELDS = ("sim", "body_id", "body_rootid", "divergence_warnings", "floor", "geom_body", "fall_body")
compiled_record(PhysicsRecord, _PHYSICS_FIELDS)


@numba.njit(cache=True)
def _new_physics_record(*fields):  # pragma: no cover - compiled
    return PhysicsRecord(*fields)


@numba.njit(cache=True)
def deepmimic_state_kernel(phase, rec, out):  # pragma: no cover - compiled
    """Fill ``out`` (197) with DeepMimic's state of the PhysicsRecord ``rec``, see :meth:`Physics.deepmimic_state`."""
    sim = rec.sim
    xpos, xmat, xipos, xquat, cvel, subtree_com = sim.xpos, sim.xmat, sim.xipos, sim.xquat, sim.cvel, sim.subtree_com
    ids, rootid = rec.body_id, rec.body_rootid
    root = ids[0]
    heading = math.atan2(xmat[root, 3], xmat[root, 0])  # angle of the root's forward (+x) axis about z
    c, s = math.cos(heading), math.sin(heading)
    ch, sh = math.cos(0.5 * heading), -math.sin(0.5 * heading)  # inverse heading quaternion (ch, 0, 0, sh)
    out[0] = phase
    out[1] = xpos[root, 2]
    for k in range(ids.shape[0]):
        b = ids[k]
        # Undo the heading (rotate by -heading about z), then z-up -> y-up: (x, y, z) -> (x, z, -y).
        dx, dy, dz = xipos[b, 0] - xpos[root, 0], xipos[b, 1] - xpos[root, 1], xipos[b, 2] - xpos[root, 2]
        p = 2 + 7 * k
        out[p] = c * dx + s * dy
        out[p + 1] = dz
        out[p + 2] = s * dx - c * dy
        qw, qx, qy, qz = xquat[b, 0], xquat[b, 1], xquat[b, 2], xquat[b, 3]
        w = ch * qw - sh * qz
        x = ch * qx - sh * qy
        y = ch * qy + sh * qx
        z = ch * qz + sh * qw
        sign = -1.0 if w < 0.0 else 1.0
        out[p + 3] = sign * w
        out[p + 4] = sign * x
        out[p + 5] = sign * z  # y-up quaternion vector part: (x, z, -y)
        out[p + 6] = -sign * y
        # Linear velocity of the com: cvel is [angular, linear at the tree's subtree com], world orientation.
        r = rootid[b]
        ax, ay, az = cvel[b, 0], cvel[b, 1], cvel[b, 2]
        ox, oy, oz = xipos[b, 0] - subtree_com[r, 0], xipos[b, 1] - subtree_com[r, 1], xipos[b, 2] - subtree_com[r, 2]
        lx = cvel[b, 3] + ay * oz - az * oy
        ly = cvel[b, 4] + az * ox - ax * oz
        lz = cvel[b, 5] + ax * oy - ay * ox
        v = 107 + 6 * k
        out[v] = c * lx + s * ly
        out[v + 1] = lz
        out[v + 2] = s * lx - c * ly
        out[v + 3] = c * ax + s * ay
        out[v + 4] = az
        out[v + 5] = s * ax - c * ay


@numba.njit(cache=True)
def _targets_kernel(action, ball_action, hinge_action, target_quat, target_angle):  # pragma: no cover - compiled
    """DeepMimic's action -> MuJoCo PD targets: per ball joint, angle and DeepMimic-frame axis -> quaternion
    (the axis normalised; a zero axis gives identity; y-up axis (x, y, z) -> z-up (x, -z, y)); hinge angles.
    Returns False, writing nothing, if the action holds a non-finite number."""
    for x in action:
        if not math.isfinite(x):
            return False
    for j in range(ball_action.shape[0]):
        angle = action[ball_action[j, 0]]
        x, y, z = action[ball_action[j, 1]], action[ball_action[j, 2]], action[ball_action[j, 3]]
        norm = math.sqrt(x * x + y * y + z * z)
        if norm > 1e-12:
            s = math.sin(0.5 * angle) / norm
            target_quat[j, 0] = math.cos(0.5 * angle)
            target_quat[j, 1], target_quat[j, 2], target_quat[j, 3] = s * x, -s * z, s * y
        else:
            target_quat[j, 0], target_quat[j, 1], target_quat[j, 2], target_quat[j, 3] = 1.0, 0.0, 0.0, 0.0
    for j in range(hinge_action.shape[0]):
        target_angle[j] = action[hinge_action[j]]
    return True


@numba.njit(cache=True)
def _action_kernel(qpos, ball_qadr, hinge_qadr, ball_action, hinge_action, action):  # pragma: no cover - compiled
    """The inverse of ``_targets_kernel``: joint rotations in ``qpos`` -> DeepMimic angle-axis (angle in
    [0, pi], the axis in DeepMimic's y-up frame; axis (1, 0, 0) for no rotation) and hinge angles."""
    for j in range(ball_action.shape[0]):
        a = ball_qadr[j]
        w = qpos[a]
        x, y, z = qpos[a + 1], qpos[a + 3], -qpos[a + 2]  # vector part, z-up (x, y, z) -> y-up (x, z, -y)
        if w < 0.0:
            w, x, y, z = -w, -x, -y, -z
        s = math.sqrt(x * x + y * y + z * z)
        scale = 2.0 if s < 1e-12 else 2.0 * math.atan2(s, w) / s
        x, y, z = scale * x, scale * y, scale * z
        angle = math.sqrt(x * x + y * y + z * z)
        if angle > 1e-12:
            x, y, z = x / angle, y / angle, z / angle
        else:
            x, y, z = 1.0, 0.0, 0.0
        action[ball_action[j, 0]] = angle
        action[ball_action[j, 1]], action[ball_action[j, 2]], action[ball_action[j, 3]] = x, y, z
    for j in range(hinge_action.shape[0]):
        action[hinge_action[j]] = qpos[hinge_qadr[j]]


@numba.njit(cache=True)
def fall_contact_kernel(rec):  # pragma: no cover - compiled
    """Whether any contact of the PhysicsRecord ``rec``'s data pairs the floor with a geom of a fall-contact body."""
    floor, geom_body, fall_body = rec.floor, rec.geom_body, rec.fall_body
    contact_geoms = rec.sim.contact_geom
    for i in range(rec.sim.ncon[0]):
        a, b = contact_geoms[i, 0], contact_geoms[i, 1]
        other = b if a == floor else (a if b == floor else -1)
        if other >= 0 and fall_body[geom_body[other]]:
            return True
    return False


@numba.njit(cache=True)
def diverged_kernel(rec):  # pragma: no cover - compiled
    """Whether a divergence warning was raised or the state (of the PhysicsRecord ``rec``) is not finite."""
    sim = rec.sim
    for w in rec.divergence_warnings:
        if sim.warning_number[w] > 0:
            return True
    for x in sim.qpos:
        if not math.isfinite(x):
            return True
    for x in sim.qvel:
        if not math.isfinite(x):
            return True
    return False


class _ActRecord(structref.StructRefProxy):
    """The action's index tables and the stable-PD controller's record (whose targets they fill), for
    :func:`act_kernel`."""


compiled_record(_ActRecord, ("ball_action", "hinge_action", "pd"))


@numba.njit(cache=True)
def _new_act_record(*fields):  # pragma: no cover - compiled
    return _ActRecord(*fields)


@numba.njit(cache=True)
def set_targets_kernel(action, rec):  # pragma: no cover - compiled
    """The action as the PD targets of the _ActRecord ``rec``; False (and nothing set) for an action that is not
    finite."""
    pd = rec.pd
    return _targets_kernel(action, rec.ball_action, rec.hinge_action, pd.target_quat, pd.target_angle)


@numba.njit(cache=True)
def act_kernel(action, nstep, rec):  # pragma: no cover - compiled
    """The action as PD targets, then ``nstep`` stable-PD physics steps; False (and nothing done) for an action
    that is not finite."""
    if not set_targets_kernel(action, rec):
        return False
    advance_kernel(nstep, rec.pd)
    return True


class Physics(dm_mujoco.Physics):
    """humanoid3d physics with DeepMimic's conventions. Arrays are in DeepMimic joint order.

    ``root_wrench``, when set, is called before every physics step and its (6,) result (world force, torque)
    is applied to the root body: how dm_control's own step runs the labelled root assist
    (:mod:`mjhumanoid.root_assist`), which the compiled control step runs without it.
    """

    root_wrench: Callable[[Physics], np.ndarray] | None = None
    _record: tuple[mujoco.MjData, PhysicsRecord] | None = None  # (the mjData, its record), see kernel_record
    _act: tuple[mujoco.MjData, mujoco.MjOption, float, _ActRecord] | None = None  # see act_record

    @property
    def kernel_record(self) -> PhysicsRecord:
        """The current ``mjData`` as compiled kernels read it (its DataViews, ``sim``) with the index tables they
        read it with: each link's body id and tree root (the state), the divergence warnings, the floor geom,
        each geom's body and the fall-contact body mask. Rebuilt if dm_control replaced the data; in Python,
        ``views`` is its DataViews. (A property: it checks the data on every access.)"""
        data = self.data.ptr
        if self._record is None or self._record[0] is not data:
            model, ix = self.model.ptr, self._index
            views = mjc.data_views(model, data)
            ids = [np.asarray(a, dtype=np.int64) for a in (self.layout.body_id, model.body_rootid, model.geom_bodyid)]
            record = _new_physics_record(views, ids[0], ids[1], _DIVERGENCE_WARNINGS, int(ix["floor"]), ids[2],
                                         ix["fall_body"])
            record.views = views  # the same DataViews, for Python callers
            self._record = (data, record)
        return self._record[1]

    @classmethod
    def from_scene(cls, timestep: float | None = None) -> Physics:
        """Load ``assets/scene.xml``; ``timestep`` overrides the physics step (default 1/240 s)."""
        physics = cls.from_xml_path(str(SCENE_XML))
        if timestep is not None:
            if not timestep > 0:
                raise ValueError(f"timestep must be positive, got {timestep}")
            physics.model.opt.timestep = timestep
        return physics

    @cached_property
    def layout(self) -> Layout:
        return Layout.from_model(self.model.ptr)

    @cached_property
    def _index(self) -> dict[str, np.ndarray]:
        """Flat index arrays for vectorised reads and writes, built once."""
        L = self.layout
        ball, hinge = L.of_kind("ball"), L.of_kind("hinge")
        action = L.action
        floor = self.model.name2id("floor", "geom")
        fall = np.zeros(self.model.nbody, dtype=bool)
        fall[L.body_id[list(DEFAULT_FALL_CONTACT_BODIES)]] = True
        return {
            "ball_qpos": np.stack([L.qpos_index(i) for i in ball]),
            "hinge_qpos": np.array([L.qpos_adr[i] for i in hinge]),
            "ball_action": np.stack([action[int(i)] for i in ball]),
            "hinge_action": np.array([action[int(i)][0] for i in hinge]),
            "floor": np.array(floor),
            "fall_body": fall,
        }

    @cached_property
    def stable_pd(self) -> StablePD:
        """DeepMimic's stable-PD controller; its targets are set by :meth:`set_pd_targets`."""
        return StablePD(self.model.ptr, self.layout)

    # ---- DeepMimic action -> PD targets --------------------------------------------------------------------
    @staticmethod
    def as_action(action: np.ndarray) -> np.ndarray:
        """``action`` as a float64 array of DeepMimic's 36-D action shape (else ValueError)."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_SIZE,):
            raise ValueError(f"action must have shape ({ACTION_SIZE},), got {action.shape}")
        return action

    def set_pd_targets(self, action: np.ndarray) -> None:
        """Write DeepMimic's 36-D action (angle-axis per spherical joint, angle per revolute) as PD targets."""
        action = self.as_action(action)
        ix = self._index
        pd = self.stable_pd
        if not _targets_kernel(action, ix["ball_action"], ix["hinge_action"], pd.target_quat, pd.target_angle):
            raise ValueError(f"action holds non-finite values: {action}")

    def act(self, action: np.ndarray, nstep: int) -> None:
        """``set_pd_targets(action)`` then ``step(nstep)``: one compiled call (the env's hot path) unless a root
        wrench is set."""
        if self.root_wrench is not None:
            self.set_pd_targets(action)
            self.step(nstep)
            return
        action = self.as_action(action)
        if not act_kernel(action, int(nstep), self.act_record):
            raise ValueError(f"action holds non-finite values: {action}")

    @property
    def act_record(self) -> _ActRecord:
        """What :func:`act_kernel` takes: the action's index tables and the controller's current record, rebuilt
        for a new mjData or timestep. (Checked on every control step, so it keeps the model's option struct to
        read the timestep from, cheaper than through the properties: docs/code-notes.md#physics.)"""
        act, data = self._act, self.data.ptr
        if act is None or act[0] is not data or act[1].timestep != act[2]:
            pd = self.stable_pd.record_for(self.kernel_record.views)
            ix, opt = self._index, self.model.ptr.opt
            self._act = act = (data, opt, opt.timestep, _new_act_record(ix["ball_action"], ix["hinge_action"], pd))
        return act[3]

    def pd_targets_as_action(self, qpos: np.ndarray) -> np.ndarray:
        """The 36-D action whose PD targets are the joint positions in a MuJoCo ``qpos`` (e.g. a clip pose)."""
        qpos = np.asarray(qpos, dtype=np.float64)
        if qpos.shape != (self.model.nq,):
            raise ValueError(f"qpos must have shape ({self.model.nq},), got {qpos.shape}")
        ix = self._index
        action = np.empty(ACTION_SIZE)
        _action_kernel(qpos, ix["ball_qpos"][:, 0], ix["hinge_qpos"], ix["ball_action"], ix["hinge_action"], action)
        return action

    # ---- named quantities, DeepMimic order, world frame (z-up) ------------------------------------------------
    def link_com(self) -> np.ndarray:
        """(15, 3) centre of mass of each link."""
        return self.data.xipos[self.layout.body_id].copy()

    def link_quat(self) -> np.ndarray:
        """(15, 4) orientation of each link frame (w, x, y, z)."""
        return self.data.xquat[self.layout.body_id].copy()

    def link_com_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """(15, 3) linear velocity of each link's centre of mass and (15, 3) angular velocity, world frame."""
        ids = self.layout.body_id
        cvel = self.data.cvel[ids]  # [angular, linear at the tree's subtree com], world orientation
        ref = self.data.subtree_com[self.model.body_rootid[ids]]
        ang = cvel[:, :3]
        lin = cvel[:, 3:] + np.cross(ang, self.data.xipos[ids] - ref)
        return lin, ang.copy()

    def root_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Root joint position and orientation."""
        b = self.layout.body_id[0]
        return self.data.xpos[b].copy(), self.data.xquat[b].copy()

    # ---- DeepMimic's 197-D state ----------------------------------------------------------------------------
    def deepmimic_state(self, phase: float) -> np.ndarray:
        """DeepMimic's state of the current physics state (as ``getState()`` in pybullet's port).

        Phase, root height, then per link the centre of mass relative to the root and the orientation
        (w >= 0), then per link linear and angular velocity; everything in the root's heading frame, y-up.
        This is the hot path of every control step, so it is one compiled kernel.
        """
        state = np.empty(STATE_SIZE)
        deepmimic_state_kernel(float(phase), self.kernel_record, state)
        return state

    # ---- contacts and divergence ------------------------------------------------------------------------------
    def set_fall_contact_bodies(self, links: tuple[int, ...]) -> None:
        """DeepMimic link ids whose contact with the floor is a fall."""
        L = self.layout
        if any(not 0 <= i < len(L.names) for i in links):
            raise ValueError(f"fall contact bodies must be link ids in [0, {len(L.names)}), got {links}")
        mask = np.zeros(self.model.nbody, dtype=bool)
        mask[L.body_id[list(links)]] = True
        self._index["fall_body"][:] = mask  # in place: the kernel record holds this array

    def fall_contact(self) -> bool:
        """Whether the floor touches a fall-contact link (by default any link but the ankles)."""
        return fall_contact_kernel(self.kernel_record)

    def diverged(self) -> bool:
        """Whether MuJoCo flagged an unstable simulation or the state holds non-finite numbers."""
        return diverged_kernel(self.kernel_record)

    def step(self, nstep: int = 1) -> None:
        """Advance ``nstep`` physics steps under stable PD, then refresh positions, velocities and contacts.

        Each step recomputes the PD torques from its own state, as pybullet does every update, in one compiled
        call (:meth:`StablePD.advance`). Like dm_control's ``Physics.step``, this relies on the state being
        forwarded (every step ends with ``mj_step1``; resets and :meth:`set_clip_state` forward). Instability is
        not raised: MuJoCo resets the state and records a warning, which ``diverged`` reports.
        """
        views = self.kernel_record.views
        if self.root_wrench is None:
            self.stable_pd.advance(views, nstep)
            return
        root = self.layout.body_id[0]
        for _ in range(nstep):
            self.data.xfrc_applied[root] = self.root_wrench(self)
            self.stable_pd.advance(views, 1)

    # ---- pickling and copies: dm_control carries only mjData, so the DeepMimic settings travel alongside ------
    def _settings(self) -> dict:
        pd = self.stable_pd
        return {"fall_body": self._index["fall_body"].copy(), "target_quat": pd.target_quat.copy(),
                "target_angle": pd.target_angle.copy(), "root_wrench": self.root_wrench}

    def _restore(self, settings: dict) -> None:
        self._index["fall_body"][:] = settings["fall_body"]
        self.stable_pd.target_quat[:] = settings["target_quat"]
        self.stable_pd.target_angle[:] = settings["target_angle"]
        self.root_wrench = settings["root_wrench"]

    def __getstate__(self) -> dict:
        return {"data": super().__getstate__(), "settings": self._settings()}

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state["data"])
        self._restore(state["settings"])

    def copy(self, share_model: bool = False) -> Physics:
        """dm_control's copy, with the fall-contact bodies, PD targets and root-wrench hook carried over."""
        duplicate = super().copy(share_model=share_model)
        duplicate._restore(self._settings())
        return duplicate

    @contextlib.contextmanager
    def reset_context(self) -> Iterator[Physics]:
        """dm_control's ``reset_context`` less its forward pass on entry: ``mj_resetData`` (qpos0, zero
        velocity), the block sets the episode's state, and ``after_reset`` forwards it on exit. The state after
        the block is the same as with dm_control's, bit for bit (``tests/test_tasks.py``), and a reset is cheaper
        (measured: docs/code-notes.md#physics). Inside the block, derived quantities (``xpos``, contacts) are zeros
        rather than those of qpos0, and ``reset()`` is not called."""
        mujoco.mj_resetData(self.model.ptr, self.data.ptr)
        yield self
        self.after_reset()

    def set_clip_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put the character in a pose and velocity (MuJoCo layout) and recompute derived quantities."""
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        mujoco.mj_forward(self.model.ptr, self.data.ptr)


