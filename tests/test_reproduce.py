"""svae-reproduce end to end on the smoke preset: real demonstrations, training, figure, videos, report.

One run with a deliberately broken third objective (an override naming an unknown subskill: it parses, and the
run's config refuses it), then a rerun into
the same folder, which must skip what finished.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from html import escape
from pathlib import Path

import cv2
import pytest
import torch
from matplotlib.image import imread

from mjhumanoid.experts import DeepMimicPolicy
from mjhumanoid.experts.zoo import load_finetuned
from svae_torchrl.checkpoint import load_checkpoint
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.reproduce.demos import check_windows
from svae_torchrl.reproduce.presets import PRESETS
from svae_torchrl.reproduce.results_json import verdict_text

pytestmark = pytest.mark.slow  # every test reads the smoke reproduction of the module fixture (minutes)

ROOT = Path(__file__).resolve().parents[1]
SMOKE = PRESETS["smoke"]
BROKEN = "backflip/nonvariational_mi/seed0"
ARGS = ["--preset", "smoke", "--objectives", "cvae", "composition_kl", "nonvariational_mi",
        "--override", "*/nonvariational_mi/*", "subskills=bogus", "--noise_std", "0.015", "--noise_scale", "a_norm"]
STAGES = {"demos", "train", "closed_loop", "learning_speed", "figure", "render", "report"}


def _reproduce(out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    return subprocess.run([sys.executable, "-m", "svae_torchrl.reproduce", *ARGS, "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=600)


@pytest.fixture(scope="module")
def first(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("smoke")
    return out, _reproduce(out)


def _frames(path: Path) -> tuple[int, int]:
    cap = cv2.VideoCapture(str(path))
    count, width = 0, 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        count, width = count + 1, frame.shape[1]
    cap.release()
    return count, width


def test_every_stage_writes_a_valid_output(first):
    out, proc = first
    assert proc.returncode == 1, proc.stderr[-3000:]  # 1: a run crashed, everything else done
    for name in ("paper_figure3.png", "figure3.png"):  # the paper protocol's Figure 3, then the extensions'
        figure = imread(out / name)
        assert figure.ndim == 3 and figure.shape[0] > 100 and figure.shape[1] > 100
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    width, _ = SMOKE.video_size
    comparison = next((out / "videos").glob("backflip_composition_kl.*"))
    assert _frames(comparison) == (SMOKE.video_steps, 3 * width)  # demo | generated | zero-shot
    interpolation = next((out / "videos").glob("backflip_interpolation_composition_kl.*"))
    assert _frames(interpolation) == (SMOKE.video_steps, SMOKE.interpolation_points * (width // 2))

    timings = json.loads((out / "timings.json").read_text())
    assert set(timings["stages"]) == STAGES and all(t >= 0 for t in timings["stages"].values())
    policy_video = next((out / "videos").glob("backflip_policy_seed0.*"))  # expert | own z | composed z
    policy_frames, policy_width = _frames(policy_video)
    assert policy_width == 3 * width and 1 <= policy_frames <= round(SMOKE.closed_loop.seconds * 15) + 2
    assert timings["render"]["render_fps"] > 0 and timings["render"]["frames"] > 5 * SMOKE.video_steps
    assert timings["total_s"] >= sum(timings["stages"].values())
    trained = [v for v in timings["runs"].values() if v["status"] == "done"]
    assert trained and all(0 < v["train_s"] <= v["wall_s"] for v in trained)  # the training process's own clock

    report = (out / "report.html").read_text()
    assert report.count("<video") == 3 and report.count("data:image/png;base64,") == 3  # with learning_speed.png
    assert "the policy decoder acting in physics" in report and "closed loop (policy fitted on the task)" in report
    jump = DeepMimicPolicy.from_skill("jump").weights_sha256()[:12]
    assert f"jump: expert deepmimic, weights sha256 {jump} without root assist" in report
    assert "action noise 0.015 x DeepMimic&#x27;s action-normaliser std per entry (stored: the noisy" in report
    roll = load_finetuned("roll").weights_sha256()[:12]  # shipped: no assist holds it up
    assert f"roll: expert deepmimic_finetuned, weights sha256 {roll} without root assist" in report
    assert "Stage wall times of this invocation: demos" in report and "frames/s" in report
    assert f"core-hours over the {len(trained)} of {len(trained)} finished runs whose every start was timed" in report
    assert "Seed means against cvae" in report and "<td>composition_kl</td>" in report
    summary = (out / "summary.md").read_text()
    assert "| backflip | cvae | 1 |" in summary and "| backflip | composition_kl | 1 |" in summary
    # The verdict, computed from paired statistics, is in the report and the summary alike. Neither objective
    # is judged, and the line says why: composition_kl has no zero-shot form, and the broken objective's runs
    # all crashed (it is listed, not dropped).
    verdict = verdict_text(json.loads((out / "results.json").read_text()))
    assert verdict.startswith("Verdict on the paper's claim, better and faster than eq. 1 (paper protocol") and (
        "nonvariational_mi: not judged (no finished paper-protocol runs of nonvariational_mi and cvae)" in verdict)
    assert verdict.endswith(": composition_kl: not judged: no zero-shot form (its term needs complex demos); "
                            "nonvariational_mi: not judged: no finished zero-shot or bootstrap runs of it and of "
                            "cvae")
    assert verdict in summary and escape(verdict) in report

    run = out / "runs" / "backflip" / "composition_kl" / "seed0"  # its config.json is the record of the run
    recorded = TrainConfig.from_args(["--config", str(run / "config.json")])
    trained = TrainConfig.from_dict(load_checkpoint(run / "checkpoint.pt")["config"])
    assert dataclasses.replace(trained, overwrite=False) == recorded and recorded.steps == SMOKE.steps
    command = f"-m svae_torchrl.cvae.training --config {run / 'config.json'} --overwrite"
    assert command in (run / "train.log").read_text()


def test_results_json_holds_the_held_out_protocol(first):
    """results.json: baselines, held-out generation MSE per seed, z-sensitivity, zero-shot and its controls,
    iterations to threshold, the split (disjoint episode ids) and the grad-share entry with its note."""
    out, _ = first
    results = json.loads((out / "results.json").read_text())
    task = results["tasks"]["backflip"]
    assert task["held_out"] and task["horizon"] == 8 and task["test_windows"] >= 1
    assert task["baselines"]["hold_still"] > 0 and task["baselines"]["dataset_mean"] > 0
    for skill, data in task["data"].items():
        ids = data["episode_ids"]
        assert not set(ids["test"]) & set(ids["train"]) and not set(ids["validation"]) & set(ids["train"]), skill
    cvae = task["objectives"]["cvae"]
    assert cvae["generation_mse"]["per_seed"]["0"] == cvae["z_sensitivity"]["own"]["per_seed"]["0"] > 0
    assert cvae["z_sensitivity"]["zero"]["mean"] > 0 and cvae["zero_shot_mse"]["mean"] > 0
    assert cvae["zero_shot_controls"]["own_z"]["mean"] > 0
    assert set(cvae["iterations_to_threshold"]) == {"bootstrap", "scratch"}
    assert set(cvae["bootstrap_curve_mse"]["per_seed"]) == {"0"} and cvae["bootstrap_curve_mse"]["mean"] > 0
    assert "grad_share" in cvae and cvae["grad_share_note"]
    assert task["objectives"]["composition_kl"]["zero_shot_mse"] is None  # no subskill-only form
    assert results["targets"]["backflip"]["best_objective"] in ("cvae", "composition_kl")
    final = json.loads((out / "runs" / "backflip" / "cvae" / "seed0" / "final_eval.json").read_text())
    assert final["selected_step"] in (0, 3, 6) and final["test"]["generation_mse_normalized"] > 0


def test_results_json_holds_the_paper_protocols_figure_3_and_the_estimator_check(first):
    """The paper protocol (section 4): trained on the subskills, the complex demos only through tau~ from their
    posterior, each seed its own split; Figure 3's held-out curve per seed, its final and area, the diagnostics
    logged over training, and the MI estimators against a known mutual information."""
    out, _ = first
    results = json.loads((out / "results.json").read_text())
    run = out / "runs" / "backflip" / "paper" / "cvae" / "seed0"
    config = TrainConfig.from_args(["--config", str(run / "config.json")])
    assert config.reconstruct == ("subskills",) and config.tau_source == "complex_posterior"
    assert config.split_seed == config.seed == 0 and config.train_on_complex
    paper = results["tasks"]["backflip"]["objectives"]["cvae"]["paper_figure3"]
    final = json.loads((run / "final_eval.json").read_text())["test"]["generation_mse_normalized"]
    assert paper["seeds"] == ["0"] and [row[0] for row in paper["curve"]] == [0, 3, 6]
    assert all(row[1] == row[2] > 0 for row in paper["curve"]) and paper["final"]["per_seed"] == {"0": final}
    assert paper["auc"]["mean"] == pytest.approx((paper["curve"][1][1] + paper["curve"][2][1]) / 2)
    assert paper["mi_bound"]["per_seed"] == {"0": None} and paper["diagnostics"]["mi_bound"] == []  # eq. 1: none
    assert [row[0] for row in paper["diagnostics"]["z_scale"]] == [2, 4, 6]  # logged every log_interval
    assert results["tasks"]["backflip"]["paper_baselines"]["hold_still"] > 0
    check = results["mi_estimator_check"]
    assert check["true_mi"] > 0 and abs(check["variational_mi"] - check["true_mi"]) < 5 * check["variational_mi_se"]
    assert check["counterexample"]["true_mi"] == 0 and check["counterexample"]["nonvariational_mi"] > 0.5


def test_results_json_holds_the_closed_loop_tables(first):
    """tasks.<task>.closed_loop (policy fitted on the task) and closed_loop_composition,
    skills.<subskill>.closed_loop: every finished main run's objective with each latent source, the z-free
    baseline and the expert, from the same held-out starts; the crashed objective is named in a note."""
    out, _ = first
    results = json.loads((out / "results.json").read_text())
    spec = SMOKE.closed_loop
    for key, fitted in (("closed_loop", ["backflip"]), ("closed_loop_composition", ["backflip", "jump", "roll"])):
        table = results["tasks"]["backflip"][key]
        assert (table["starts"], table["horizon_s"], table["seeds"]) == (spec.starts, spec.seconds, ["0"])
        assert table["policy_fitted_on"] == fitted and set(table["objectives"]) == {"cvae", "composition_kl"}
        assert set(table["objectives"]["cvae"]) == {"own_z", "mean_z", "composed", "wrong_set"} - (
            {"wrong_set"} if not SMOKE.control_subskills("backflip") else set())
        for row in (table["expert"], table["zfree_bc"], *table["objectives"]["cvae"].values()):
            assert 0 <= row["success"] <= 1 and 0 < row["time_up_min"] <= row["time_up"] <= spec.seconds + 1e-9
    assert set(results["skills"]) == {"jump", "roll"}
    assert set(results["skills"]["roll"]["closed_loop"]["objectives"]["cvae"]) >= {"own_z", "mean_z"}
    report = (out / "report.html").read_text()
    assert "Closed loop backflip seed 0: no finished run of nonvariational_mi" in report


def test_results_json_holds_the_learning_speed_table(first):
    """tasks.<task>.learning_speed: PPO on the complex skill from each paper-protocol run's subskill-fitted policy
    and the two baselines, for the preset's budget, from the same evaluation starts; the crashed objective named."""
    out, _ = first
    spec = SMOKE.learning_speed
    table = json.loads((out / "results.json").read_text())["tasks"]["backflip"]["learning_speed"]
    record = json.loads((out / "learning_speed" / "backflip_seed0.json").read_text())
    assert table["budget_frames"] == spec.iterations() * spec.frames_per_batch and table["seeds"] == ["0"]
    assert list(record["contenders"]) == ["cvae", "zfree_bc", "scratch"] and set(table["contenders"]) == {
        "cvae", "zfree_bc", "scratch"}
    expert = table["expert"]["score_per_seed"]["0"]
    versus = table["paired"]["cvae"]["vs_scratch"]
    assert expert > 0 and versus["smallest_possible_p"] == 0.5 and versus["p_above"] in (0.5, 1.0, None)
    folder = out / "learning_speed" / "backflip_seed0"
    starts = {json.dumps(json.loads((folder / name / "card.json").read_text())["eval_starts"])
              for name in table["contenders"]}
    assert len(starts) == 1  # paired: every contender from the same starts
    for name, contender in record["contenders"].items():
        assert [f for f, _ in contender["curve"]] == [i * spec.frames_per_batch for i in range(spec.iterations() + 1)]
        assert contender["start_ratio"] == pytest.approx(contender["curve"][0][1] / expert)
        assert table["contenders"][name]["frames_to_target"] == {"0": contender["frames_to_target"]}
        state = load_checkpoint(folder / name / "checkpoint.pt")
        moved = [k for k, v in state["policy"].items() if not torch.equal(v, state["pretrained"][k])]
        assert moved, name  # PPO moved the actor after the critic's warm-up
    assert record["contenders"]["zfree_bc"]["curve"][0] != record["contenders"]["scratch"]["curve"][0]
    cvae, scratch = (table["contenders"][n]["mean_ratio"]["mean"] for n in ("cvae", "scratch"))
    assert table["paired"]["cvae"]["vs_scratch"]["mean"] == pytest.approx(cvae - scratch)
    assert imread(out / "learning_speed.png").shape[0] > 100
    report = (out / "report.html").read_text()
    assert "backflip, learning speed" in report
    assert "Learning speed backflip seed 0: no finished paper-protocol run of nonvariational_mi" in report


def test_a_crashed_run_is_reported_and_the_others_finish(first):
    out, proc = first
    timings = json.loads((out / "timings.json").read_text())
    assert {k: v["status"] for k, v in timings["runs"].items()} == {
        "backflip/cvae/seed0": "done", "backflip/composition_kl/seed0": "done", BROKEN: "failed",
        "backflip/zeroshot/cvae/seed0": "done", "backflip/bootstrap/cvae/seed0": "done",
        "backflip/zeroshot/nonvariational_mi/seed0": "failed", "backflip/bootstrap/nonvariational_mi/seed0": "failed",
        "backflip/paper/cvae/seed0": "done", "backflip/paper/nonvariational_mi/seed0": "failed"}
    assert f"[train] FAILED {BROKEN}" in proc.stdout + proc.stderr
    # A bootstrap run whose zero-shot run failed never starts, from whatever weights that run may have left.
    assert ("not started: its zero-shot run backflip/zeroshot/nonvariational_mi/seed0 did not finish"
            in proc.stdout + proc.stderr)
    assert "subskills [&#x27;bogus&#x27;] are not in the catalogue" in (out / "report.html").read_text()
    assert not (out / "runs" / BROKEN).exists()  # refused while planning: never started, nothing written
    assert f"CRASHED RUN {BROKEN}" in (out / "report.html").read_text()
    for objective in ("cvae", "composition_kl"):
        assert (out / "runs" / "backflip" / objective / "seed0" / "done.json").is_file()


def test_a_bootstrap_run_is_finished_only_from_the_weights_it_started_from(first):
    """done.json records the SHA-256 of a bootstrap run's init_from weights: retraining its zero-shot run
    (other selected weights) retrains it on the next invocation."""
    from svae_torchrl.reproduce import runs

    out, _ = first
    boot = next(s for s in runs.plan_runs(SMOKE, out, out / "demos") if s.id == "backflip/bootstrap/cvae/seed0")
    parent = Path(boot.config.init_from)
    assert runs._finished_before(boot) is not None  # as trained: finished
    original = parent.read_bytes()
    try:
        parent.write_bytes(original + b"\0")  # the zero-shot run retrained: its selected weights differ
        assert runs._finished_before(boot) is None
    finally:
        parent.write_bytes(original)
    assert runs._finished_before(boot) is not None


def test_windows_longer_than_every_episode_are_a_clear_error(first):
    out, _ = first
    with pytest.raises(ValueError, match="shorter than the 1000-step training window"):
        check_windows(out / "demos", "backflip", 1000, 8)


def test_a_rerun_skips_what_finished(first):
    out, _ = first
    proc = _reproduce(out)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 1, log[-3000:]  # the broken run is retried, and fails again
    assert "[demos] skip" in log and "[videos] skip backflip_composition_kl" in log
    assert "[closed loop] skip backflip_seed0.json" in log and "[learning speed] skip backflip_seed0.json" in log
    assert "[train] skip backflip/cvae/seed0" in log and "[train] skip backflip/composition_kl/seed0" in log
    runs = json.loads((out / "timings.json").read_text())["runs"]
    assert [k for k, v in runs.items() if v["skipped"]] == [
        "backflip/paper/cvae/seed0", "backflip/cvae/seed0", "backflip/composition_kl/seed0",
        "backflip/zeroshot/cvae/seed0", "backflip/bootstrap/cvae/seed0"]
    assert runs[BROKEN]["status"] == "failed"
    assert all(v["train_s"] == json.loads((out / "runs" / k / "done.json").read_text())["train_s"] > 0
               for k, v in runs.items() if v["skipped"])  # a skipped run keeps the time it was trained in
    assert (out / "report.html").is_file()


def test_presets_fit_the_question():
    """Kick (a non-looping clip) ends with its clip; the paper preset has >= 32 episodes and one-cycle windows;
    the sweep has >= 4 lambdas; zero-shot runs see no complex demo and bootstrap runs start from them."""
    from svae_torchrl.reproduce.presets import clip_timing, cycle_steps
    from svae_torchrl.reproduce.runs import plan_runs

    assert clip_timing("kick")[0] == "none" and PRESETS["quick"].demos.time_limit_of("kick") == pytest.approx(
        clip_timing("kick")[1])
    assert PRESETS["quick"].demos.time_limit_of("spin") == PRESETS["quick"].demos.time_limit
    paper = PRESETS["paper"]
    assert paper.demos.episodes >= 32 and dict(paper.windows) == {"spinkick": 39, "backflip": 53}
    assert cycle_steps("backflip") == 53 and len(PRESETS["sweep"].lambdas) >= 4
    quick = plan_runs(PRESETS["quick"], Path("o"), Path("d"))  # the paper's experiment: 3 objectives x 5 seeds
    assert len(quick) == 30 and {s.protocol for s in quick} == {"paper"} and len(PRESETS["quick"].seeds) >= 5
    assert all(s.config.reconstruct == ("subskills",) and s.config.tau_source == "complex_posterior"
               and s.config.split_seed == s.seed for s in quick)  # each seed its own split
    specs = {s.id: s for s in plan_runs(PRESETS["extensions"], Path("o"), Path("d"))}
    zeroshot, boot = specs["spinkick/zeroshot/cvae/seed1"], specs["spinkick/bootstrap/cvae/seed1"]
    assert not zeroshot.config.train_on_complex and zeroshot.config.steps == PRESETS["extensions"].protocol_steps
    assert boot.config.init_from == str(Path("o/runs/spinkick/zeroshot/cvae/seed1/selected.pt").absolute())
    assert specs["spinkick/cvae/seed0"].config.control_subskills == ("roll",)  # the wrong-subskill control set
    assert specs["spinkick/cvae/seed0"].config.complex_window == 32  # the preset's train fields
    assert not any("zeroshot/composition_kl" in i for i in specs)
    lmbda = {(s.protocol, s.objective): s.config.lmbda for s in specs.values()}  # per-objective lambda
    assert lmbda["main", "nonvariational_mi"] == lmbda["bootstrap", "nonvariational_mi"] == 0.15
    assert lmbda["main", "variational_mi"] == lmbda["zeroshot", "variational_mi"] == lmbda["main", "composition_kl"]
    assert lmbda["main", "variational_mi"] == 0.3 != TrainConfig().lmbda
    sweep = {s.id for s in plan_runs(PRESETS["sweep"], Path("o"), Path("d"))}
    assert {f"backflip/composition_kl@lmbda{v:g}/seed0" for v in PRESETS["sweep"].lambdas} <= sweep


def test_the_full_presets_collect_noisy_demos_and_their_decoders_do_not_read_the_phase():
    """quick, paper, extensions and sweep: demos with noise in the executed action, 0.02 x DeepMimic's per-entry
    action std (docs/reproduce.md), and every run's state decoder blind to the phase entry."""
    from svae_torchrl.reproduce.runs import plan_runs

    for name, noise in (("quick", 0.02), ("paper", 0.02), ("extensions", 0.02), ("sweep", 0.02)):
        preset = PRESETS[name]
        assert (preset.demos.noise_std, preset.demos.noise_scale, preset.demos.stored_action) == (
            noise, "a_norm", "executed")
        assert preset.demos.collect_config("spinkick")["noise_scale"] == "a_norm"
        specs = plan_runs(preset, Path("o"), Path("d"))
        assert specs and all(not s.config.decoder_reads_phase for s in specs)
        assert all(s.config.wavenet_config().unread_inputs == (0,) for s in specs)
    assert PRESETS["smoke"].demos.noise_std == 0 and TrainConfig().decoder_reads_phase


def test_a_rerun_spelled_relative_from_the_parent_keeps_every_finished_run(first):
    """``--out /abs/dir`` then ``--out dir`` from its parent: the same runs, skipped, none deleted or crashed."""
    out, _ = first
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "svae_torchrl.reproduce", *ARGS, "--out", out.name],
                          cwd=out.parent, capture_output=True, text=True, env=env, timeout=600)
    log = proc.stdout + proc.stderr
    assert "[train] skip backflip/cvae/seed0" in log and "[train] skip backflip/composition_kl/seed0" in log, log
    assert "[videos] skip backflip_composition_kl" in log
    for objective in ("cvae", "composition_kl"):
        assert (out / "runs" / "backflip" / objective / "seed0" / "done.json").is_file()
    assert "| backflip | cvae | 1 |" in (out / "summary.md").read_text()


def test_a_second_writer_on_the_same_out_is_refused(first):
    from svae_torchrl.folder_lock import lock_folder

    out, _ = first
    with lock_folder(out):
        proc = _reproduce(out)
    assert proc.returncode == 2 and f"pid {os.getpid()}" in proc.stderr and "is in use by" in proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
