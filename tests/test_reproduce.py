"""scripts/reproduce.py end to end on the smoke preset: real demonstrations, training, figure, videos, report.

One run with a deliberately broken third objective (an override naming an unknown objective), then a rerun into
the same folder, which must skip what finished.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
from matplotlib.image import imread

from svae_torchrl.presets import PRESETS
from svae_torchrl.reproduce.demos import check_windows

ROOT = Path(__file__).resolve().parents[1]
SMOKE = PRESETS["smoke"]
BROKEN = "backflip/nonvariational_mi/seed0"
ARGS = ["--preset", "smoke", "--objectives", "cvae", "composition_kl", "nonvariational_mi",
        "--override", "*/nonvariational_mi/*", "--objective bogus"]
STAGES = {"demos", "train", "figure", "render", "report"}


def _reproduce(out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce.py"), *ARGS, "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=120)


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
    figure = imread(out / "figure3.png")
    assert figure.ndim == 3 and figure.shape[0] > 100 and figure.shape[1] > 100
    assert (out / "figure3.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    width, _ = SMOKE.video_size
    comparison = next((out / "videos").glob("backflip_composition_kl.*"))
    assert _frames(comparison) == (SMOKE.video_steps, 3 * width)  # demo | generated | zero-shot
    interpolation = next((out / "videos").glob("backflip_interpolation_composition_kl.*"))
    assert _frames(interpolation) == (SMOKE.video_steps, SMOKE.interpolation_points * (width // 2))

    timings = json.loads((out / "timings.json").read_text())
    assert set(timings["stages"]) == STAGES and all(t >= 0 for t in timings["stages"].values())
    assert timings["render"]["render_fps"] > 0 and timings["render"]["frames"] == 5 * SMOKE.video_steps
    assert timings["total_s"] >= sum(timings["stages"].values())

    report = (out / "report.html").read_text()
    assert report.count("<video") == 2 and "data:image/png;base64," in report
    assert "jump: expert deepmimic without root assist" in report
    assert "roll: expert tracking with the labelled root-assist wrench" in report
    assert "Stage wall times of this invocation: demos" in report and "frames/s" in report
    assert "The paper&#x27;s claim" in report and "<td>composition_kl</td>" in report
    summary = (out / "summary.md").read_text()
    assert "| backflip | cvae | 1 |" in summary and "| backflip | composition_kl | 1 |" in summary


def test_a_crashed_run_is_reported_and_the_others_finish(first):
    out, proc = first
    timings = json.loads((out / "timings.json").read_text())
    assert {k: v["status"] for k, v in timings["runs"].items()} == {
        "backflip/cvae/seed0": "done", "backflip/composition_kl/seed0": "done", BROKEN: "failed"}
    assert f"[train] FAILED {BROKEN}" in proc.stdout + proc.stderr
    assert "got &#x27;bogus&#x27;" in (out / "report.html").read_text()
    assert f"CRASHED RUN {BROKEN}" in (out / "report.html").read_text()
    for objective in ("cvae", "composition_kl"):
        assert (out / "runs" / "backflip" / objective / "seed0" / "done.json").is_file()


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
    assert "[train] skip backflip/cvae/seed0" in log and "[train] skip backflip/composition_kl/seed0" in log
    runs = json.loads((out / "timings.json").read_text())["runs"]
    assert [k for k, v in runs.items() if v["skipped"]] == ["backflip/cvae/seed0", "backflip/composition_kl/seed0"]
    assert runs[BROKEN]["status"] == "failed"
    assert (out / "report.html").is_file()


def test_a_rerun_spelled_relative_from_the_parent_keeps_every_finished_run(first):
    """``--out /abs/dir`` then ``--out dir`` from its parent: the same runs, skipped, none deleted or crashed."""
    out, _ = first
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce.py"), *ARGS, "--out", out.name],
                          cwd=out.parent, capture_output=True, text=True, env=env, timeout=120)
    log = proc.stdout + proc.stderr
    assert "[train] skip backflip/cvae/seed0" in log and "[train] skip backflip/composition_kl/seed0" in log, log
    assert "[videos] skip backflip_composition_kl" in log
    for objective in ("cvae", "composition_kl"):
        assert (out / "runs" / "backflip" / objective / "seed0" / "done.json").is_file()
    assert "| backflip | cvae | 1 |" in (out / "summary.md").read_text()


def test_a_second_writer_on_the_same_out_is_refused(first):
    from svae_torchrl.run_folder import lock_folder

    out, _ = first
    with lock_folder(out):
        proc = _reproduce(out)
    assert proc.returncode == 2 and f"pid {os.getpid()}" in proc.stderr and "is in use by" in proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
