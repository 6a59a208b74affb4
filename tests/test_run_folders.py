"""Run folders: one writer at a time (a dead one's lock recovers), a used folder needs --resume or --overwrite,
moved folders and other spellings of a path still resume or skip, and nothing is deleted before a rerun is valid."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from clip_windows import COMPLEX, SUBSKILLS, TINY_TRAIN_ARGS, clip_episode

from svae_torchrl.checkpoint import load_checkpoint
from svae_torchrl.config_cli import write_config_file
from svae_torchrl.cvae.batches import CompositionBatches, EpisodeWindows
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.run_folder import CHECKPOINT
from svae_torchrl.cvae.training import train
from svae_torchrl.folder_lock import FolderLockedError, lock_folder
from svae_torchrl.reproduce.presets import PRESETS
from svae_torchrl.reproduce.runs import (
    CONFIG,
    DONE,
    RunSpec,
    _finished_before,
    _train_s,
    execute,
    plan_runs,
    run_all,
)
from svae_torchrl.rl.collect import collect_skill

ROOT = Path(__file__).resolve().parents[1]
TINY = [*TINY_TRAIN_ARGS, "--log_interval", "1", "--checkpoint_interval", "2"]
DEMOS = {"expert": "tracking", "root_assist": True, "noise_std": 0.0, "rsi": True, "time_limit": 0.5, "episodes": 2}


def _clip_batches(config: TrainConfig) -> CompositionBatches:
    sources = [EpisodeWindows([clip_episode(name)], window, skill=name, seed=config.seed + i)
               for i, (name, window) in enumerate(zip((COMPLEX, *SUBSKILLS), (6, *[5] * len(SUBSKILLS)),
                                                      strict=True))]
    return CompositionBatches(sources[0], sources[1:])


def _holder(folder: Path) -> subprocess.Popen:
    """Another process holding ``folder``'s lock until killed."""
    code = ("import sys, time; from svae_torchrl.folder_lock import lock_folder\n"
            f"with lock_folder({str(folder)!r}):\n    print('held', flush=True); time.sleep(120)")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_writer_is_refused_naming_the_holder_and_a_dead_holder_releases(tmp_path):
    holder = _holder(tmp_path)
    try:
        with pytest.raises(FolderLockedError, match=rf"in use by pid {holder.pid} on host \S+ since"):
            with lock_folder(tmp_path):
                pass
        config = TrainConfig.from_args([*TINY, "--steps", "1", "--out_dir", str(tmp_path)])
        with pytest.raises(FolderLockedError, match=f"pid {holder.pid}"):
            train(config, _clip_batches(config))
        assert not (tmp_path / "logs").exists()  # refused before writing anything
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with lock_folder(tmp_path):  # the lock of a process killed with -9 is free again
        assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()


@pytest.mark.slow
def test_a_used_out_dir_needs_resume_or_overwrite(tmp_path):
    config = TrainConfig.from_args([*TINY, "--steps", "2", "--out_dir", str(tmp_path)])
    first = train(config, _clip_batches(config))
    before = (tmp_path / "logs" / "scalars" / "train" / "loss.csv").read_text()
    with pytest.raises(ValueError, match=r"holds an earlier run \(checkpoint.pt, logs\); pass --resume"):
        train(config, _clip_batches(config))
    assert (tmp_path / "logs" / "scalars" / "train" / "loss.csv").read_text() == before  # nothing appended
    again = train(dataclasses.replace(config, overwrite=True), _clip_batches(config))
    assert again.losses == first.losses
    assert (tmp_path / "logs" / "scalars" / "train" / "loss.csv").read_text() == before  # rewritten, not doubled


@pytest.fixture(scope="module")
def two_datasets(tmp_path_factory) -> tuple[Path, Path]:
    roots = tmp_path_factory.mktemp("a"), tmp_path_factory.mktemp("b")
    for seed, root in enumerate(roots):
        for skill in ("kick", "spin"):
            collect_skill(root / "demos", skill, {**DEMOS, "seed": seed})
    return roots


def test_a_moved_run_and_dataset_resume_and_another_dataset_is_refused(two_datasets, tmp_path, monkeypatch):
    a, b = two_datasets
    args = [*TINY, "--complex_skill", "kick", "--subskills", "spin"]
    whole = train(TrainConfig.from_args([*args, "--steps", "4", "--data", str(a / "demos"),
                                         "--out_dir", str(tmp_path / "whole")]))
    config = TrainConfig.from_args([*args, "--steps", "4", "--data", str(a / "demos"),
                                    "--out_dir", str(tmp_path / "old" / "run")])
    train(config, stop_after=3)  # checkpoint at 2
    moved = tmp_path / "new"
    shutil.copytree(a / "demos", moved / "demos")
    shutil.move(tmp_path / "old" / "run", moved / "run")
    monkeypatch.chdir(moved)
    resumed = train(dataclasses.replace(config, data="demos", out_dir="run", resume=True))
    assert resumed.losses == {s: whole.losses[s] for s in (3, 4)}
    other = dataclasses.replace(config, data=str(b / "demos"), out_dir="run", resume=True, steps=5)
    with pytest.raises(ValueError, match="trained on another dataset"):
        train(other)


def test_done_records_compare_paths_relative_to_the_run(tmp_path, monkeypatch):
    run = tmp_path / "out" / "runs" / "kick" / "cvae" / "seed0"
    run.mkdir(parents=True)
    config = TrainConfig(complex_skill="kick", subskills=("spin",), data=str(tmp_path / "out" / "demos"),
                         out_dir=str(run))
    (run / DONE).write_text(json.dumps({"config": RunSpec("kick", "cvae", 0, run, config).record(), "wall_s": 1.5}))
    monkeypatch.chdir(tmp_path)
    relative = RunSpec("kick", "cvae", 0, Path("out/runs/kick/cvae/seed0"),
                       dataclasses.replace(config, data="out/demos", out_dir="out/runs/kick/cvae/seed0"))
    assert _finished_before(relative)["wall_s"] == 1.5
    for changed in ({"data": "elsewhere"}, {"lr": 0.01}):
        assert _finished_before(dataclasses.replace(relative, config=dataclasses.replace(config, **changed))) is None
    # Records written before runs had config files hold the train.py arguments: relative to the run, or absolute.
    for data, out_dir in (("../../../../demos", "."), (str(tmp_path / "out" / "demos"), str(run))):
        args = ["--complex_skill", "kick", "--subskills", "spin", "--data", data, "--out_dir", out_dir]
        (run / DONE).write_text(json.dumps({"args": args, "wall_s": 2.5}))
        assert _finished_before(relative)["wall_s"] == 2.5
    (run / DONE).write_text(json.dumps({"args": ["--data", "../../../../demos", "--out_dir", ".", "--lr", "0.5"],
                                        "wall_s": 2.5}))
    assert _finished_before(relative) is None


def test_a_rerun_with_an_invalid_override_is_refused_before_it_starts_and_deletes_nothing(tmp_path):
    """A finished run whose new config is invalid is recorded as failed with the reason; its done.json,
    config.json, checkpoint and logs stay as they were."""
    overrides = [("*/cvae/*", {"steps": -3})]
    specs = {s.id: s for s in plan_runs(PRESETS["smoke"], tmp_path, tmp_path / "demos", overrides)}
    spec, valid = specs["backflip/cvae/seed0"], specs["backflip/composition_kl/seed0"]
    assert spec.config is None and "steps: expected an integer >= 1, got '-3'" in spec.error
    assert valid.config.steps == PRESETS["smoke"].steps and valid.config.out_dir == str(valid.out_dir.absolute())
    config = TrainConfig.from_args([*TINY, "--steps", "2", "--out_dir", str(spec.out_dir)])
    train(config, _clip_batches(config))
    write_config_file(config, spec.out_dir / CONFIG)
    (spec.out_dir / DONE).write_text(json.dumps({"config": config.to_dict(), "wall_s": 1.0}))
    kept = {p: p.read_bytes() for p in spec.out_dir.rglob("*") if p.is_file()}
    result = execute(spec, {**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.status == "failed" and "expected an integer >= 1" in result.tail
    assert "not started" in result.where
    assert {p: p.read_bytes() for p in spec.out_dir.rglob("*") if p.is_file()} == kept


def _assert_same(got, want, where: str) -> None:
    """Nested dicts / lists of tensors and plain values, equal bit for bit."""
    if isinstance(want, dict):
        assert got.keys() == want.keys(), where
        for key in want:
            _assert_same(got[key], want[key], f"{where}.{key}")
    elif isinstance(want, (list, tuple)):
        assert len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            _assert_same(g, w, f"{where}[{i}]")
    elif isinstance(want, torch.Tensor):
        assert torch.equal(got, want), where
    else:
        assert got == want, where


@pytest.mark.slow
def test_a_run_as_a_ray_task_trains_what_it_trains_inline(two_datasets, tmp_path, local_ray):
    """The reproduction's training stage given a Ray (here a local one on 127.0.0.1) runs each run as a Ray task:
    the same seeded run ends with the same checkpoint and the same logged metrics as one started inline."""
    pytest.importorskip("ray")
    from svae_torchrl.rl.ray_backend import ray_init_config

    def spec(where: str) -> RunSpec:
        run = tmp_path / where / "runs" / "kick" / "cvae" / "seed0"
        config = TrainConfig.from_args([*TINY, "--complex_skill", "kick", "--subskills", "spin", "--steps", "4",
                                        "--data", str(two_datasets[0] / "demos"), "--out_dir", str(run)])
        return RunSpec("kick", "cvae", 0, run, config)

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    (inline,) = run_all([spec("inline")], 1, env)
    (remote,) = run_all([spec("ray")], 1, env, ray_init=ray_init_config(num_cpus=1))
    assert inline.status == remote.status == "done", (inline.tail, remote.tail)
    assert remote.spec.out_dir == tmp_path / "ray" / "runs" / "kick" / "cvae" / "seed0"
    want, got = (load_checkpoint(r.spec.out_dir / CHECKPOINT) for r in (inline, remote))
    assert want["step"] == got["step"] == 4
    for name in ("model", "optimiser", "rng", "sampler"):
        _assert_same(got[name], want[name], name)
    metrics = sorted(p.relative_to(inline.spec.out_dir) for p in (inline.spec.out_dir / "logs").rglob("*.csv"))
    assert metrics
    for path in metrics:
        assert (remote.spec.out_dir / path).read_text() == (inline.spec.out_dir / path).read_text(), path


def test_a_runs_training_time_counts_every_start_or_is_unknown():
    """done.json from before train_s: one start's wall time is the whole run's, a resumed run's is unknown."""
    assert _train_s({"wall_s": 12.0, "resumed": False}) == 12.0
    assert _train_s({"wall_s": 12.0, "resumed": True}) is None
    assert _train_s({"wall_s": 12.0, "resumed": True, "train_s": 30.5}) == 30.5  # its checkpoints' record
    assert _train_s({"wall_s": 12.0, "resumed": True, "train_s": None}) is None  # resumed from an untimed one
