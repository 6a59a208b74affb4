"""The MJCF converter: regenerates the committed model; masses, inertias and kinematics equal pybullet's."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from shared_data import requires_deepmimic

from mjhumanoid.character import CharacterFormatError, load_character
from mjhumanoid.converter import ASSETS, character_to_mjcf, default_sources
from mjhumanoid.frames import vec_to_deepmimic
from mjhumanoid.motion import clip_path
from pybullet_reference import PybulletDeepMimic


@pytest.fixture(scope="module")
def pybullet_walk():
    with PybulletDeepMimic(str(clip_path("walk"))) as pb:
        yield pb


@requires_deepmimic
def test_committed_mjcf_is_regenerated_exactly():
    generated = character_to_mjcf(load_character(*default_sources()))
    assert generated == (ASSETS / "humanoid3d.xml").read_text()


def test_structure_matches_deepmimic(physics, layout):
    m = physics.model
    assert layout.names[:3] == ("root", "chest", "neck")
    assert layout.kinds.count("ball") == 8 and layout.kinds.count("hinge") == 4 and layout.kinds.count("fixed") == 2
    assert m.nq == 43 and m.nv == 34 and layout.action_size == 36
    # One motor per actuated dof (3 per ball joint, 1 per hinge), clipped at DeepMimic's TorqueLim.
    assert m.nu == 28 and np.all(m.jnt_stiffness == 0) and np.all(m.dof_damping == 0)
    for i in layout.actuated:
        name = layout.names[i]
        motors = [f"{name}_{a}" for a in "xyz"] if layout.kinds[i] == "ball" else [name]
        for motor in motors:
            assert np.allclose(m.actuator_ctrlrange[m.name2id(motor, "actuator")], [-layout.torque_limit[i],
                                                                                    layout.torque_limit[i]])
    for name in layout.names:  # every element named after DeepMimic's link
        assert mujoco.mj_name2id(m.ptr, mujoco.mjtObj.mjOBJ_BODY, name) >= 0
        assert mujoco.mj_name2id(m.ptr, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0
    np.testing.assert_allclose(physics.model.geom_friction[physics.model.name2id("floor", "geom"), 0], 0.9)


def test_masses_and_inertias_equal_pybullet(physics, layout, pybullet_walk):
    pb_inertia, pb_mass = pybullet_walk.inertias()
    ours = physics.model.body_inertia[layout.body_id]  # MuJoCo axes: (x, -z, y) of DeepMimic's
    ours_dm = ours[:, [0, 2, 1]]
    np.testing.assert_allclose(physics.model.body_mass[layout.body_id], pb_mass, rtol=1e-9)
    np.testing.assert_allclose(ours_dm, pb_inertia, rtol=1e-5)  # pybullet reports float32-rounded values
    assert physics.model.body_mass[layout.body_id].sum() == pytest.approx(45.0)


def test_link_frames_and_centres_of_mass_equal_pybullet(physics, layout, pybullet_walk):
    """Forward kinematics of the same pose in both: link lengths and COM offsets agree."""
    from tests.pybullet_bridge import mujoco_state

    pybullet_walk.set_time(0.4)
    qpos, qvel = mujoco_state(pybullet_walk.physical_state(), layout)
    physics.set_clip_state(qpos, qvel)
    links = pybullet_walk.link_states()
    np.testing.assert_allclose(vec_to_deepmimic(physics.link_com()), links[:, 0:3], atol=1e-5)


@requires_deepmimic
def test_bad_character_file_fails_clearly(tmp_path):
    character, controller = default_sources()
    bad = tmp_path / "bad.txt"
    bad.write_text(character.read_text().replace('"Mass": 6.0', '"Mass": -6.0', 1))
    with pytest.raises(CharacterFormatError, match="bad.txt body 0"):
        load_character(bad, controller)
    bad.write_text("{ not json")
    with pytest.raises(CharacterFormatError, match="not valid JSON"):
        load_character(bad, controller)


@pytest.mark.parametrize("clip", ["walk", "getup_facedown"])
def test_islands_off_leaves_trajectories_bit_identical(clip):
    """The model disables constraint islands for speed (one character is one island): stepping with them on
    gives the same trajectory, bit for bit, standing (walk) and lying on the floor (getup_facedown)."""
    import mjhumanoid

    island = int(mujoco.mjtDisableBit.mjDSBL_ISLAND)
    runs = []
    for islands_on in (False, True):
        env = mjhumanoid.load(clip, task_kwargs={"random": 1})
        opt = env.physics.model.opt
        assert opt.disableflags & island  # off in the model
        if islands_on:
            opt.disableflags &= ~island
        env.reset()
        rng = np.random.default_rng(0)
        qpos = []
        for _ in range(45):
            phys = env.physics
            action = env.task.clip_pose_action(phys)
            if env.step(action + 0.2 * rng.standard_normal(action.shape)).last():
                env.reset()
            qpos.append(phys.data.qpos.copy())
        runs.append(np.array(qpos))
    np.testing.assert_array_equal(runs[0], runs[1])
