"""Every script, end to end, with tiny settings."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from shared_data import requires_deepmimic

import mjhumanoid
from mjhumanoid.experts import DeepMimicPolicy
from mjhumanoid.experts.acting import dm_control_policy
from mjhumanoid.experts.tracking import TrackingExpert
from mjhumanoid.motion import Clip
from mjhumanoid.physics import Physics

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str) -> str:
    out = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Traceback" not in out.stderr
    return out.stdout


def test_play_clips_prints_the_table():
    out = _run("tools/play_clips.py", "--clips", "walk", "roll", "--seconds", "0.5")
    lines = [line for line in out.splitlines() if line.startswith(("walk", "roll"))]
    assert len(lines) == 2
    walk = lines[0].split()
    assert float(walk[1]) == pytest.approx(1.2666, rel=1e-3) and float(walk[2]) == 1.0


def test_bench_env_prints_ratios():
    out = _run("benchmarks/env_step.py", "--steps", "30", "--repeats", "2", "--chunk", "10")
    ratios = {line.split("x [")[0].rsplit(maxsplit=1)[0].strip(): float(line.split("x [")[0].split()[-1])
              for line in out.splitlines() if "x [" in line}
    assert set(ratios) == {"mjhumanoid / pybullet", "raw mj_step / pybullet", "raw + PD / pybullet",
                           "raw mj_step / mjhumanoid", "raw + PD / mjhumanoid"}
    assert ratios["mjhumanoid / pybullet"] > 1.0  # 6x in a full run: a margin no noisy machine erases


@pytest.mark.slow
def test_bench_batched_prints_ratios():
    out = _run("benchmarks/batched_env.py", "--num_envs", "2", "--steps", "20", "--repeats", "1", "--chunk", "10",
               "--policy")
    ratios = [line.split("x [")[0].rsplit(maxsplit=1)[0].strip() for line in out.splitlines() if "x [" in line]
    assert ratios == ["batched TorchRL / dm_control env", "vector env / dm_control env",
                      "single TorchRL / dm_control env", "batched TorchRL + actor / dm_control env",
                      "batched TorchRL + actor / dm_control + actor"]


@requires_deepmimic
def test_converter_cli_writes_the_committed_model(tmp_path):
    target = tmp_path / "humanoid3d.xml"
    _run("-m", "mjhumanoid.converter", "--out", str(target))
    assert target.read_text() == (ROOT / "mjhumanoid" / "assets" / "humanoid3d.xml").read_text()


def test_sweep_physics_rate_runs():
    out = _run("tools/physics_rate_sweep.py", "--rates", "240", "--clips", "walk", "kick", "--seconds", "0.3")
    rows = [line.split() for line in out.splitlines()[1:]]
    assert [r[1:3] for r in rows] == [["walk", "clip"], ["walk", "policy"], ["kick", "clip"]]


def test_compare_dynamics_prints_every_link():
    out = _run("tools/compare_dynamics.py", "--skill", "walk", "--updates", "1", "--clip_pd")
    assert "after 1 update(s)" in out
    assert sum(line.startswith(("root", "left_wrist")) for line in out.splitlines()) == 2


@pytest.mark.slow
def test_finetune_policy_refuses_to_ship_a_run_that_did_not_improve(tmp_path):
    (tmp_path / "card.json").write_text('{"skill": "walk", "best_iteration": 0}')
    out = subprocess.run([sys.executable, "-m", "svae_torchrl.rl.ppo", "--install_from", str(tmp_path)], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode != 0 and "nothing installed" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.slow
def test_transfer_policies_runs_the_finetuned_walk():
    out = _run("tools/transfer_policies.py", "--skills", "walk", "--seconds", "1", "--no_pybullet", "--finetuned")
    assert out.splitlines()[1].startswith("walk*") and "target met in 1 of 1 runs" in out


@pytest.mark.slow
def test_transfer_policies_maps_the_falls_of_candidate_weights(tmp_path):
    """A candidate state dict (here DeepMimic's backflip actor, saved as a run's best.pt) runs in place of the
    shipped one, and the summary lists the phases it fell from: the take-off (0.36), not the flight (0.42)."""
    weights = tmp_path / "best.pt"
    torch.save(DeepMimicPolicy.from_skill("backflip").state_dict(), weights)
    out = _run("tools/transfer_policies.py", "--skills", "backflip", "--phases", "0.36", "0.42", "--seconds", "3",
               "--no_pybullet", "--finetuned", "--weights", str(weights))
    assert [line.split()[0] for line in out.splitlines()[1:3]] == ["backflip*"] * 2, out
    assert "falls in mjhumanoid, backflip: 1 of 2 phases: 0.36" in out, out
    bad = subprocess.run([sys.executable, "tools/transfer_policies.py", "--weights", str(weights)], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--weights goes with --finetuned and one skill" in bad.stderr


@pytest.mark.slow
def test_backflip_starts_at_takeoff_fall_in_pybullet_as_in_mjhumanoid():
    """DeepMimic's backflip policy started at phase 0.36 (take-off, one foot on the floor) falls within a second
    in pybullet's DeepMimic env as in mjhumanoid; from phase 0.42 (in the air) it stays up in both."""
    pytest.importorskip("pybullet")
    out = _run("tools/transfer_policies.py", "--skills", "backflip", "--phases", "0.36", "0.42", "--seconds", "3")
    rows = [line.split() for line in out.splitlines() if line.startswith("backflip")]
    (_, _, mj_up, _, pb_up, *_), (_, _, mj_up2, _, pb_up2, *_) = rows
    assert float(mj_up) < 1.0 and float(pb_up) < 1.0, out
    assert float(mj_up2) >= 3.0 and float(pb_up2) >= 3.0, out  # up to the end (pybullet may run a step past)


@pytest.mark.slow
def test_probe_action_noise_finds_deterministic_experts_without_noise_and_divergence_with_it():
    out = _run("tools/action_noise_determinism.py", "--skills", "jump", "--noise", "0", "0.05", "--episodes", "2",
               "--steps", "4")
    lines = [line.split("rollouts ")[1].split()[0] for line in out.splitlines() if line.startswith("jump")]
    assert len(lines) == 2 and float(lines[0]) == 0.0 and float(lines[1]) > 0, out


@pytest.mark.slow
def test_bench_scaleout_prints_both_ratios():
    """Four contenders (1 and 2 processes, 1 and 2 Ray actors on a local Ray on 127.0.0.1) and the bare-physics
    ceiling, one short round."""
    pytest.importorskip("ray")
    out = _run("benchmarks/scaleout.py", "--quick", "--envs", "2")
    rates = out.split("median [range] over rounds:")[1]
    for contender in ("process x1", "process x2", "ray x1", "ray x2"):
        assert float(rates.split(f"{contender}: ")[1].split()[0]) > 0
    assert "2 processes / 1: " in rates and "Ray 2 / Ray 1: " in rates
    for ceiling in ("bare physics x1: ", "bare physics x2: ", "bare physics 2 / 1: "):  # the machine's own scaling
        assert float(rates.split(ceiling)[1].split()[0].rstrip("x")) > 0


def test_probe_start_states_marks_one_impact_on_backflip_at_its_landing_and_none_on_walk():
    out = _run("tools/start_state_impacts.py", "--clips", "backflip", "walk", "--samples", "4")
    impacts = [line.split() for line in out.splitlines() if line.endswith("impact")]
    # Interval 19 (phases 0.679-0.714): the pose has both feet in the floor, the velocity is the fall's, -3.13 m/s.
    assert [row[:2] for row in impacts] == [["19", "0.679-0.714"]]
    assert float(impacts[0][2]) == pytest.approx(-3.13, abs=0.01) and float(impacts[0][3]) > 1.0
    assert "walk: 0 impact intervals" in out and "backflip: 1 impact intervals, 3.6% of the cycle's starts" in out
    bad = subprocess.run([sys.executable, "tools/start_state_impacts.py", "--clips", "backflop"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "no clip named 'backflop'" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.slow
def test_probe_flight_finds_spin_s_flight_slower_than_gravity_and_the_simulated_flights_at_g():
    out = _run("tools/clip_flight.py", "--skills", "spin", "jump")
    accel = r"vertical acceleration ([-+][\d.]+) m/s\^2"
    clip = {line.split(":")[0]: line for line in out.split("\n\n") if line}
    spin, jump = (re.findall(r"  clip .*", clip[s]) for s in ("spin", "jump"))
    assert len(spin) == len(jump) == 1  # one flight each, 0.51 s and 0.42 s
    # Spin's centre of mass comes down at 6.1 m/s^2 (its 0.51 s in the air rise 15 cm, not 31); jump's at g.
    assert float(re.search(accel, spin[0])[1]) == pytest.approx(-6.1, abs=0.2)
    assert float(re.search(accel, jump[0])[1]) == pytest.approx(-9.81, abs=0.3)
    # The simulation's own flights (the tracker's fall on spin) do come down at g: the fit measures what it says.
    expert = re.findall(r"  expert .*", clip["spin"])[0]
    assert [float(a) for a in re.findall(accel, expert)] == [pytest.approx(-9.81, abs=0.3)]
    assert float(re.search(r"falls at phase ([\d.]+)", expert)[1]) < 0.481  # down before the clip lands
    assert "up to phase" in re.findall(r"  expert .*", clip["jump"])[0]  # DeepMimic's jump stays up


def test_retime_clip_writes_spin_at_30_fps_whose_flight_then_falls_at_g(tmp_path):
    from tools.clip_flight import clip_flights

    out = tmp_path / "spin_30fps.txt"
    printed = _run("scripts/retime_clip.py", "--clip", "spin", "--fps", "30", "--out", str(out))
    assert "cycle 4.417 s -> 3.533 s" in printed
    layout = Physics.from_scene().layout
    spin, fast = Clip.load("spin", layout), Clip.load(out, layout)
    frame_times = [np.concatenate([[0.0], np.cumsum(c.durations[:-2])]) for c in (fast, spin)]  # 106 intervals
    np.testing.assert_allclose(frame_times[0], np.arange(106) / 30.0)
    np.testing.assert_allclose(fast.qpos(frame_times[0]), spin.qpos(frame_times[1]), atol=1e-12)
    # The 24 fps file's one flight comes down at 6.1 m/s^2; played at 30 fps it falls at 9.5 (x 1.5625).
    [flight] = clip_flights(str(out), 0.05, 0.1)
    assert flight.accel == pytest.approx(-9.5, abs=0.2) and flight.airtime == pytest.approx(0.405, abs=0.01)
    env = mjhumanoid.load(str(out), task_kwargs={"random": 1})
    assert env.task.clip.cycle_time == pytest.approx(106 / 30)
    time_step, t = env.reset(), env.task.clip_time(env.physics)  # the tracker follows the file, not spin's clip
    np.testing.assert_array_equal(dm_control_policy("tracking", env)(time_step), TrackingExpert(str(out)).action(t))
    assert not np.allclose(TrackingExpert(str(out)).action(t), TrackingExpert("spin").action(t))
    bad = subprocess.run([sys.executable, "scripts/retime_clip.py", "--clip", "spin", "--fps", "0", "--out",
                          str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
