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
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from clip_windows import COMPLEX, SUBSKILLS, TINY_TRAIN_ARGS, clip_episode

from svae_torchrl.checkpoint import load_checkpoint
from svae_torchrl.config_cli import write_config_file
from svae_torchrl.cvae.batches import CompositionBatches, EpisodeWindows
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.run_folder import CHECKPOINT, FINAL_EVAL, RUN_OUTPUT, SELECTED
from svae_torchrl.cvae.training import train
from svae_torchrl.folder_lock import FolderLockedError, UnusableFolderError, lock_folder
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
from svae_torchrl.safe_files import DiskFullError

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


def _files(folder: Path) -> dict[Path, bytes]:
    """Every regular file under ``folder`` but the lock (the one file a refused run may write) with its bytes."""
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file() and not p.is_symlink() and p.name != ".lock"}


@pytest.mark.parametrize("plant, kind", [("symlink", "a symlink"), ("hardlink", "a hard link to another file"),
                                         ("directory", "a directory")])
def test_a_lock_planted_as_a_link_or_a_directory_is_refused_and_the_users_file_is_untouched(tmp_path, plant, kind):
    """Training and collection both lock through lock_folder: neither writes its JSON through a planted .lock."""
    precious = tmp_path / "precious.txt"
    precious.write_text("the user's own words\n")
    out = tmp_path / "run"
    out.mkdir()
    {"symlink": lambda lock: lock.symlink_to(precious), "hardlink": lambda lock: os.link(precious, lock),
     "directory": lambda lock: lock.mkdir()}[plant](out / ".lock")
    config = TrainConfig.from_args([*TINY, "--steps", "1", "--out_dir", str(out)])
    with pytest.raises(UnusableFolderError, match=rf"{out / '.lock'} is {kind}; .*remove"):
        train(config, _clip_batches(config))
    with pytest.raises(UnusableFolderError, match=rf"{out / '.lock'} is {kind}"):
        collect_skill(out, "kick", {**DEMOS, "seed": 0})
    assert precious.read_text() == "the user's own words\n"
    assert sorted(p.name for p in out.iterdir()) == [".lock"]  # nothing trained, logged or collected


def test_a_run_writes_exactly_its_run_output_and_a_fresh_run_refuses_over_any_of_it(tmp_path):
    config = TrainConfig.from_args([*TINY, "--steps", "2", "--eval_interval", "2", "--eval_windows", "2",
                                    "--out_dir", str(tmp_path / "run")])
    train(config, _clip_batches(config))
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == sorted([".lock", *RUN_OUTPUT])
    partial = tmp_path / "partial"  # what is left of a run whose checkpoint and logs were moved away
    partial.mkdir()
    for name in (SELECTED, FINAL_EVAL):
        shutil.copy(tmp_path / "run" / name, partial / name)
    kept = _files(partial)
    fresh = dataclasses.replace(config, out_dir=str(partial))
    with pytest.raises(ValueError, match=r"holds an earlier run \(selected.pt, final_eval.json\); pass --resume"):
        train(fresh, _clip_batches(fresh))
    assert _files(partial) == kept and not (partial / "logs").exists()


def test_overwrite_deletes_only_the_files_a_run_wrote(tmp_path):
    config = TrainConfig.from_args([*TINY, "--steps", "2", "--eval_interval", "2", "--eval_windows", "2",
                                    "--out_dir", str(tmp_path)])
    first = train(config, _clip_batches(config))
    loss_csv = tmp_path / "logs" / "scalars" / "train" / "loss.csv"
    before = loss_csv.read_text()
    mine = {tmp_path / "logs" / "notes.txt": b"what I tried\n", tmp_path / "logs" / "scalars" / "mine.csv": b"1,2\n",
            tmp_path / "logs" / "plots" / "loss.png": b"\x89PNG", tmp_path / "README": b"my run\n"}
    for path, data in mine.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    stale = tmp_path / "logs" / "scalars" / "train" / "stale_term.csv"  # a term only the earlier run logged
    stale.write_text("1,0.5\n")
    (tmp_path / "logs" / "empty_by_design").mkdir()
    again = train(dataclasses.replace(config, overwrite=True), _clip_batches(config))
    assert again.losses == first.losses
    assert {p: p.read_bytes() for p in mine} == mine  # the user's files, in logs/ or beside it, stay as they were
    assert loss_csv.read_text() == before and not stale.exists()  # the run's own logs were rewritten, not appended
    assert (tmp_path / "logs" / "empty_by_design").is_dir()


@pytest.fixture
def small_disk(tmp_path) -> Iterator[Path]:
    """A 256 KiB tmpfs: a real full disk (needs root; skipped with the reason otherwise)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)], capture_output=True,
                           text=True, check=False)
    if mount.returncode:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {mount.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_a_first_checkpoint_that_does_not_fit_says_there_is_none_to_resume(small_disk):
    out = small_disk / "run"
    config = TrainConfig.from_args([*TINY, "--steps", "2", "--log_interval", "0", "--out_dir", str(out)])
    stat = os.statvfs(small_disk)
    with open(small_disk / "filler", "wb") as f:  # leave one page for the lock, not enough for the checkpoint
        f.write(b"\0" * (stat.f_bavail * stat.f_frsize - 8192))
    with pytest.raises(DiskFullError) as err:
        train(config, _clip_batches(config))
    message = str(err.value)
    assert f"no space left writing {out / CHECKPOINT}" in message
    assert "no checkpoint had been saved there yet, so there is nothing to resume" in message
    assert "intact" not in message and "rerun with --resume" not in message
    assert not any(p.name.startswith(f".{CHECKPOINT}") or p.name == CHECKPOINT for p in out.iterdir())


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


#: Ordinary mistakes on the training command line: argv (after TINY, --steps 1, --out_dir {tmp}/run), exit code
#: (2: a bad argument, 1: a file that cannot be used) and what the one error line says.
CLI_MISTAKES = {
    "data_missing": (["--data", "{tmp}/nowhere"], 2, "--data {tmp}/nowhere is missing; pass a dataset folder"),
    "data_empty_folder": (["--data", "{tmp}/empty"], 2, "--data {tmp}/empty holds no dataset card"),
    "data_a_file": (["--data", "{tmp}/file.txt"], 2, "--data {tmp}/file.txt is a file; pass a dataset folder"),
    "skill_not_in_card": (["--data", "{demos}", "--complex_skill", "kick", "--subskills", "spin,jump"], 2,
                          "--data {demos} has no demonstrations of jump (it holds kick, spin); collect them"),
    "init_from_missing": (["--init_from", "{tmp}/none.pt"], 2, "--init_from {tmp}/none.pt is missing"),
    "init_from_other_size": (["--data", "{demos}", "--complex_skill", "kick", "--subskills", "spin",
                              "--latent_dim", "4", "--init_from", "{tmp}/small/checkpoint.pt"], 1,
                             "--init_from {tmp}/small/checkpoint.pt holds another model than this config builds"),
    "resume_without_checkpoint": (["--resume"], 2, "--resume: there is no {tmp}/run/checkpoint.pt to continue"),
    "out_dir_a_file": (["--out_dir", "{tmp}/file.txt"], 2, "--out_dir {tmp}/file.txt: {tmp}/file.txt is a file"),
    "lock_a_directory": ([], 1, "{tmp}/run/.lock is a directory; it is not this program's lock: remove"),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", CLI_MISTAKES)
def test_a_training_mistake_is_one_error_line_naming_the_path_or_flag_and_changes_no_file(two_datasets, tmp_path,
                                                                                          case):
    argv, code, message = CLI_MISTAKES[case]
    demos = two_datasets[0] / "demos"
    (tmp_path / "empty").mkdir()
    (tmp_path / "file.txt").write_text("a user's file\n")
    if case == "lock_a_directory":
        (tmp_path / "run" / ".lock").mkdir(parents=True)
    if case == "init_from_other_size":  # a latent_dim 3 checkpoint on the same data
        train(TrainConfig.from_args([*TINY, "--steps", "1", "--data", str(demos), "--complex_skill", "kick",
                                     "--subskills", "spin", "--out_dir", str(tmp_path / "small")]))
    kept, kept_demos = _files(tmp_path), _files(demos)
    fill = {"tmp": str(tmp_path), "demos": str(demos)}
    cmd = [sys.executable, "-m", "svae_torchrl.cvae.training", *TINY, "--steps", "1", "--out_dir",
           str(tmp_path / "run"), *(a.format(**fill) for a in argv)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == code, (proc.returncode, proc.stderr[-3000:])
    last = proc.stderr.strip().splitlines()[-1]
    assert "Traceback" not in proc.stderr and message.format(**fill) in last, proc.stderr[-3000:]
    assert last.startswith("python -m svae_torchrl.cvae.training: error: " if code == 2 else "train: ")
    assert _files(tmp_path) == kept and _files(demos) == kept_demos  # nothing written, nothing replaced
    assert not any((tmp_path / "run" / name).exists() for name in RUN_OUTPUT)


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


def test_a_runs_log_planted_as_a_link_is_refused_and_the_users_file_is_untouched(tmp_path):
    """The reproduction appends a run's train.log only to a file of its own: a link there fails that run, by name."""
    spec = {s.id: s for s in plan_runs(PRESETS["smoke"], tmp_path, tmp_path / "demos")}["backflip/cvae/seed0"]
    spec.out_dir.mkdir(parents=True)
    user = tmp_path / "diary.txt"
    user.write_text("dear diary")
    (spec.out_dir / "train.log").symlink_to(user)
    [result] = run_all([spec], 1, {**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.status == "failed" and "train.log is a symlink" in result.tail
    assert user.read_text() == "dear diary" and not (spec.out_dir / CHECKPOINT).exists()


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
