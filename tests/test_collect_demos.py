"""scripts/collect_demos.py: resumable, reproducible collection through TorchRL collectors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from svae_torchrl.collect import collect_skill
from svae_torchrl.data import load_skill

ROOT = Path(__file__).resolve().parents[1]

CONFIG = {"expert": "tracking", "root_assist": False, "noise_std": 0.05, "rsi": True, "time_limit": 0.5,
          "seed": 3, "episodes": 4}


def _storage(out: Path, skill: str) -> TensorDict:
    return load_skill(out, skill)[0]


def _assert_identical(a: TensorDict, b: TensorDict) -> None:
    assert a.batch_size == b.batch_size and set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


def test_interrupted_run_resumes_to_the_same_dataset(tmp_path):
    whole = collect_skill(tmp_path / "whole", "kick", CONFIG)

    def interrupt(episode: int) -> None:
        if episode == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        collect_skill(tmp_path / "cut", "kick", CONFIG, on_episode=interrupt)
    kept = sorted(p.name for p in (tmp_path / "cut" / ".partial" / "kick").glob("episode_*"))
    assert kept == ["episode_000000", "episode_000001"]
    resumed = collect_skill(tmp_path / "cut", "kick", CONFIG)
    _assert_identical(_storage(tmp_path / "whole", "kick"), _storage(tmp_path / "cut", "kick"))
    assert resumed == whole
    assert not (tmp_path / "cut" / ".partial" / "kick").exists()

    data = _storage(tmp_path / "whole", "kick")
    assert data["state"].dtype == torch.float32 and data["state"].shape[-1] == 197
    assert data["action"].dtype == torch.float32 and data["action"].shape[-1] == 36
    assert data["episode_id"].tolist() == sorted(data["episode_id"].tolist())
    assert whole["lengths"] == [15, 15, 15, 15] and whole["num_steps"] == 60 and whole["seed"] == 3
    assert whole["mean_root_assist_force_N"] == 0.0 and whole["root_assist_gains"] is None

    with pytest.raises(ValueError, match="use another --out"):
        collect_skill(tmp_path / "whole", "kick", {**CONFIG, "seed": 4})


def test_cli_with_two_workers_matches_one_worker_and_writes_the_card(tmp_path):
    config = {**CONFIG, "root_assist": True, "noise_std": 0.0, "time_limit": 0.3, "seed": 1, "episodes": 3}
    collect_skill(tmp_path / "one", "jump", config)
    args = ["--skills", "jump", "--episodes", "3", "--time-limit", "0.3", "--root-assist", "--seed", "1"]
    out = subprocess.run([sys.executable, "scripts/collect_demos.py", "--out", str(tmp_path / "two"), *args,
                          "--workers", "2"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert "jump" in out.stdout and "collected 1 skill(s)" in out.stdout
    _assert_identical(_storage(tmp_path / "one", "jump"), _storage(tmp_path / "two", "jump"))
    card = json.loads((tmp_path / "one" / "card.json").read_text())["skills"]["jump"]
    assert card["root_assist"] and card["mean_root_assist_force_N"] > 10 and card["episodes"] == 3
    assert card["expert"] == "tracking" and card["falls"] == 0 and 0 < card["mean_reward"] <= 1
