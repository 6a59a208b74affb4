"""Closed-loop evaluation of the CVAE's policy decoder in physics: the pose-error helper, the starts and the latent
sources' phase lookup, and a tiny run trained on collected demos evaluated end to end (library and command line)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from mjhumanoid.motion import Clip
from mjhumanoid.quaternion import from_axis_angle, mul
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.training import train
from svae_torchrl.reproduce.closed_loop import (
    SOURCES,
    Latents,
    PoseError,
    closed_loop_seeds,
    evaluate_closed_loop,
    main,
)
from svae_torchrl.rl.collect import collect_skill

TINY = ["--latent_dim", "3", "--encoder_hidden", "8", "--attention_size", "8", "--wavenet_channels", "8",
        "--wavenet_dilations", "1,2", "--policy_hidden", "16", "--batch_size", "4", "--complex_window", "6",
        "--subskill_window", "5", "--eval_windows", "4", "--progress", "false"]
SKILLS = ("spinkick", "kick", "spin", "jump", "roll")  # the run's skills and its control set (roll)
SECONDS = 0.5


def test_the_pose_error_is_zero_on_the_reference_and_known_for_known_offsets(physics):
    pose = PoseError(physics)
    layout = physics.layout
    reference = Clip.load("walk", layout).qpos(0.4)
    assert pose(reference, reference) == pytest.approx((0.0, 0.0), abs=1e-12)

    shifted = reference.copy()
    shifted[0] += 0.1  # the whole body 10 cm along x, no joint turned
    assert pose(shifted, reference) == pytest.approx((10.0, 0.0), abs=1e-9)

    knee = reference.copy()
    knee[layout.qpos_adr[layout.names.index("right_knee")]] += 0.2
    cm, deg = pose(knee, reference)
    assert cm > 0 and deg == pytest.approx(math.degrees(0.2) / 12)  # one of 12 actuated joints, by 0.2 rad

    chest = reference.copy()
    at = layout.qpos_index(layout.names.index("chest"))
    chest[at] = mul(chest[at], from_axis_angle(np.array([0.0, 1.0, 1.0]), np.array(0.3)))
    assert pose(chest, reference)[1] == pytest.approx(math.degrees(0.3) / 12)


def test_starts_are_seeded_and_skip_the_datasets_episode_seeds():
    seeds = closed_loop_seeds("jump", 5, seed=0)
    assert seeds == closed_loop_seeds("jump", 5, seed=0) and len(set(seeds)) == 5
    assert seeds != closed_loop_seeds("jump", 5, seed=1) and seeds != closed_loop_seeds("walk", 5, seed=0)
    assert closed_loop_seeds("jump", 4, seed=0, exclude=seeds[:2]) == closed_loop_seeds("jump", 6, seed=0)[2:]


def test_tracking_latents_take_the_window_nearest_in_phase_wrapping_only_for_a_looping_clip():
    z = torch.arange(3.0)[:, None]
    phases = np.array([0.05, 0.5, 0.9])
    assert Latents(z, phases, loops=True)(np.array([0.999, 0.6, 0.8])).flatten().tolist() == [0.0, 1.0, 2.0]
    assert Latents(z, phases, loops=False)(np.array([0.999, 0.6, 0.8])).flatten().tolist() == [2.0, 1.0, 2.0]
    assert Latents(z[1])(np.zeros(4)).shape == (4, 1)  # one z for every env


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Real demos (the tracker held up by the root assist, 3 episodes of 0.5 s per skill, so every split is held
    out) and a tiny spinkick run trained 4 steps on them, with roll as its control set."""
    root = tmp_path_factory.mktemp("closed_loop")
    demos = root / "demos"
    config = {"expert": "tracking", "root_assist": True, "noise_std": 0.0, "rsi": True, "time_limit": SECONDS,
              "seed": 0, "episodes": 3}
    for skill in SKILLS:
        collect_skill(demos, skill, config)
    train(TrainConfig.from_args([*TINY, "--data", str(demos), "--out_dir", str(root / "run"), "--steps", "4",
                                 "--eval_interval", "2", "--physics_eval", "false", "--control_subskills", "roll"]))
    return root / "run", demos


@pytest.fixture(scope="module")
def spinkick(run):
    return evaluate_closed_loop(run[0], run[1], "spinkick", starts=3, seconds=SECONDS, seed=0)


def _check_ranges(summary: dict, horizon: float) -> None:
    assert 0.0 <= summary["success"] <= 1.0
    assert 0.0 < summary["time_up_min"] <= summary["time_up"] <= horizon + 1e-9
    assert 0.0 <= summary["reward"] <= 1.0
    assert all(math.isfinite(summary[k]) and summary[k] >= 0 for k in ("pose_error_cm", "pose_error_deg"))


@pytest.mark.slow
def test_every_source_runs_from_the_same_starts_as_the_expert_within_range(spinkick, run):
    assert (spinkick["skill"], spinkick["starts"], spinkick["horizon_s"]) == ("spinkick", 3, SECONDS)
    assert spinkick["run"].endswith("selected.pt") and spinkick["window"] == 6
    assert len(set(spinkick["seeds"])) == 3 and len(spinkick["start_times"]) == 3
    assert set(spinkick["sources"]) == set(SOURCES) and spinkick["notes"] == []
    assert spinkick["expert"]["name"] == "deepmimic_finetuned"
    _check_ranges(spinkick["expert"], SECONDS)
    for summary in spinkick["sources"].values():
        _check_ranges(summary, SECONDS)
        assert summary["reward_ratio"] == pytest.approx(summary["reward"] / spinkick["expert"]["reward"])
    again = evaluate_closed_loop(run[0], run[1], "spinkick", starts=3, seconds=SECONDS, seed=0,
                                 sources=("own_z",))
    assert again["sources"]["own_z"] == spinkick["sources"]["own_z"]  # deterministic, whatever else ran


@pytest.mark.slow
def test_the_shipped_expert_stands_and_a_skill_without_subskills_skips_composition(run):
    jump = evaluate_closed_loop(run[0], run[1], "jump", starts=2, seconds=SECONDS, seed=0,
                                sources=("mean_z", "composed", "wrong_set"))
    assert jump["expert"]["name"] == "deepmimic" and jump["expert"]["success"] == 1.0
    assert jump["expert"]["time_up"] == pytest.approx(SECONDS)
    assert set(jump["sources"]) == {"mean_z", "wrong_set"} and jump["window"] == 5
    assert jump["notes"] == ["composed: jump has no subskills in the catalogue"]


@pytest.mark.slow
def test_the_command_line_writes_the_record_and_refuses_bad_paths_in_one_line(run, tmp_path, capsys):
    out = tmp_path / "cl.json"
    main([str(run[0]), "--data", str(run[1]), "--skill", "kick", "--starts", "1", "--seconds", "0.2", "--sources",
          "mean_z", "--progress", "false", "--json", str(out)])
    record = json.loads(out.read_text())
    assert set(record["sources"]) == {"mean_z"} and record["horizon_s"] == 0.2
    assert "| mean_z |" in capsys.readouterr().out
    for args in ([str(tmp_path / "nothing"), "--data", str(run[1])], [str(run[0]), "--data", str(tmp_path)]):
        with pytest.raises(SystemExit) as exit_:
            main([*args, "--skill", "kick", "--starts", "1", "--progress", "false"])
        assert str(exit_.value.code).startswith("svae-closed-loop: ") and "\n" not in str(exit_.value.code)
    with pytest.raises(SystemExit) as usage:
        main([str(run[0]), "--data", str(run[1]), "--skill", "kick", "--starts", "0"])
    assert usage.value.code == 2
