"""A full disk is a clear error, never a SIGBUS or a torn file: collection, checkpoints, the card, CSV logs.

The full disk is a real one: a small tmpfs mounted for the test (needs root; skipped with the reason otherwise).
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from clip_windows import COMPLEX, SUBSKILLS, TINY_TRAIN_ARGS, clip_episode

from svae_torchrl.checkpoint import load_checkpoint, save_checkpoint
from svae_torchrl.cvae.batches import CompositionBatches, EpisodeWindows
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.training import train
from svae_torchrl.rl.collect import collect_skill
from svae_torchrl.rl.data import load_skill
from svae_torchrl.safe_files import DiskFullError, atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
CONFIG = {"expert": "tracking", "root_assist": False, "noise_std": 0.0, "rsi": True, "time_limit": 0.5,
          "seed": 0, "episodes": 3}


def _mount(path: Path, size: str) -> None:
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], check=True,
                   capture_output=True)


@pytest.fixture
def small_disk(tmp_path) -> Iterator[Path]:
    disk = tmp_path / "disk"
    disk.mkdir()
    try:
        _mount(disk, "128k")
    except (OSError, subprocess.CalledProcessError) as err:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {getattr(err, 'stderr', err)}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def _fill(disk: Path, leave: int) -> None:
    """Fill ``disk`` up to ``leave`` free bytes."""
    free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
    with open(disk / "filler", "wb") as f:
        f.write(b"\0" * max(free - leave, 0))


@pytest.mark.slow
def test_collection_on_a_full_disk_fails_cleanly_and_resumes_after_space_is_freed(small_disk, tmp_path):
    args = ["--skills", "kick", "--episodes", "3", "--time_limit", "0.5", "--seed", "0"]
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "svae_torchrl.rl.collect", "--out", str(small_disk / "demos"), *args]
    full = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env, timeout=120)
    assert full.returncode == 1, (full.returncode, full.stderr[-2000:])  # not -7 / 135 (SIGBUS)
    assert "no space left on the device writing" in full.stderr and "Traceback" not in full.stderr
    kept = sorted(p.name for p in (small_disk / "demos" / ".partial" / "kick").glob("episode_*"))
    subprocess.run(["mount", "-o", "remount,size=2m", str(small_disk)], check=True)
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env, timeout=120)
    assert again.returncode == 0, again.stderr[-2000:]
    collect_skill(tmp_path / "reference", "kick", CONFIG)
    resumed, reference = load_skill(small_disk / "demos", "kick")[0], load_skill(tmp_path / "reference", "kick")[0]
    for key in reference.keys(True, True):
        assert torch.equal(resumed[key], reference[key]), key
    assert kept  # some episodes had been saved before the disk filled, and were kept


def test_a_checkpoint_or_card_that_does_not_fit_leaves_the_previous_one(small_disk):
    path = small_disk / "checkpoint.pt"
    save_checkpoint(path, {"step": 1, "w": torch.zeros(10)})
    atomic_write_json(small_disk / "card.json", {"skills": {}})
    _fill(small_disk, leave=4096)
    with pytest.raises(DiskFullError, match=r"no space left writing .*checkpoint.pt .* checkpoint is intact"):
        save_checkpoint(path, {"step": 2, "w": torch.zeros(100_000)})
    assert load_checkpoint(path)["step"] == 1
    with pytest.raises(DiskFullError, match=r"no space left on the device writing .*card.json"):
        atomic_write_json(small_disk / "card.json", {"skills": {"x": "y" * 100_000}})
    assert (small_disk / "card.json").read_text() == '{\n "skills": {}\n}'
    assert sorted(p.name for p in small_disk.iterdir()) == ["card.json", "checkpoint.pt", "filler"]


def test_a_resume_drops_a_csv_line_cut_by_a_full_disk(tmp_path):
    tiny = [*TINY_TRAIN_ARGS, "--log_interval", "1", "--checkpoint_interval", "2", "--steps", "4"]

    def batches() -> CompositionBatches:
        sources = [EpisodeWindows([clip_episode(n)], w, skill=n, seed=i)
                   for i, (n, w) in enumerate(zip((COMPLEX, *SUBSKILLS), (6, *[5] * len(SUBSKILLS)), strict=True))]
        return CompositionBatches(sources[0], sources[1:])

    full = train(TrainConfig.from_args([*tiny, "--out_dir", str(tmp_path / "full")]), batches())
    config = TrainConfig.from_args([*tiny, "--out_dir", str(tmp_path / "cut")])
    train(config, batches(), stop_after=3)
    csv = tmp_path / "cut" / "logs" / "scalars" / "train" / "loss.csv"
    text = csv.read_text()
    csv.write_text(text[: text.index("\n3,") - 3])  # step 3's row gone and step 2's cut mid-number
    train(dataclasses.replace(config, resume=True), batches())
    rows = [line.split(",") for line in csv.read_text().splitlines()]
    assert all(len(r) == 2 for r in rows) and [int(r[0]) for r in rows] == [1, 3, 4]
    assert {int(s): float(v) for s, v in rows[1:]} == {s: full.losses[s] for s in (3, 4)}
