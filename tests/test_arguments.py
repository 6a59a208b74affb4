"""Every script refuses a bad argument at parse time: a usage error (exit 2) naming the option, nothing written."""

from __future__ import annotations

import runpy
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

CASES = [
    (["-m", "svae_torchrl.rl.collect", "--out", "{tmp}/demos", "--skills", "kick", "--time_limit", "-1"],
     "--time_limit: expected a number > 0"),
    (["-m", "svae_torchrl.rl.collect", "--out", "{tmp}/demos", "--skills", "bogus"],
     "unknown skill 'bogus'; choose from"),
    (["-m", "svae_torchrl.rl.collect", "--out", "{tmp}/demos", "--episodes", "0"],
     "--episodes: expected an integer >= 1"),
    (["tools/transfer_policies.py", "--seconds", "-1"], "--seconds: expected a number > 0"),
    (["tools/transfer_policies.py", "--rsi", "-1"], "--rsi: expected an integer >= 0"),
    (["tools/transfer_policies.py", "--phases", "1"], "--phases: expected a number in [0, 1)"),
    (["tools/play_clips.py", "--seconds", "-1"], "--seconds: expected a number > 0"),
    (["tools/play_clips.py", "--seconds", "nan"], "not finite"),
    (["benchmarks/collector.py", "--frames", "-5"], "--frames: expected an integer >= 1"),
    (["benchmarks/batched_env.py", "--num_envs", "-5"], "--num_envs: expected an integer >= 1"),
    (["benchmarks/ppo.py", "--baseline", ".", "--iterations", "0"], "--iterations: expected an integer >= 1"),
    (["benchmarks/ppo.py", "--baseline", ".", "--contender", "c1", "--critic_epochs 0"],
     "--contender c1: argument --critic_epochs: expected an integer >= 1"),
    (["tools/decoder_z_probe.py", "--data", "x", "--window", "0"], "--window: expected an integer >= 1"),
    (["-m", "svae_torchrl.rl.ppo", "--progress", "maybe"], "--progress: expected true or false, got 'maybe'"),
    (["tools/physics_rate_sweep.py", "--rates", "0"], "--rates: expected a number > 0"),
    (["benchmarks/env_step.py", "--steps", "-10"], "--steps: expected an integer >= 1"),
    (["benchmarks/train_step.py", "--steps", "-1"], "--steps: expected an integer >= 1"),
    (["-m", "svae_torchrl.reproduce", "--out", "{tmp}/r", "--seeds", "0"], "--seeds: expected an integer >= 1"),
    (["-m", "svae_torchrl.reproduce", "--out", "{tmp}/r", "--noise_std", "-0.1"],
     "--noise_std: expected a number >= 0"),
    (["-m", "svae_torchrl.reproduce", "--out", "{tmp}/r", "--noise_scale", "radians"],
     "--noise_scale: invalid choice"),
    (["-m", "svae_torchrl.reproduce", "--out", "{tmp}/r", "--train", "objective=bogus"],
     "objective: unknown objective 'bogus'; choose from"),
    (["-m", "svae_torchrl.reproduce", "--out", "{tmp}/r", "--override", "*", "lr"], "expected KEY=VALUE, got 'lr'"),
    (["-m", "svae_torchrl.reproduce", "--out", "{tmp}/r", "--train", "lerning_rate=1"],
     "unknown config key lerning_rate"),
    (["tools/action_noise_determinism.py", "--episodes", "0"],
     "--episodes: expected an integer >= 1"),
    (["-m", "svae_torchrl.reproduce", "--out", "{tmp}/r", "--backend", "process", "--ray_address", "auto"],
     "--ray_address needs --backend ray"),
    (["-m", "svae_torchrl.rl.ppo", "--backend", "slurm"], "--backend: unknown backend 'slurm'; choose from"),
    (["benchmarks/scaleout.py", "--episodes", "0"],
     "--episodes: expected an integer >= 1"),
    (["-m", "svae_torchrl.cvae.training", "--steps", "-10", "--out_dir", "{tmp}/run"],
     "--steps: expected an integer >= 1"),
    (["-m", "svae_torchrl.cvae.training", "--config", "{tmp}/none.json"], "none.json: no such config file"),
    (["-m", "svae_torchrl.rl.collect", "--out", "{tmp}/demos", "--stored_action", "noisy"],
     "--stored_action: unknown stored action 'noisy'; choose from executed, expert"),
    (["-m", "mjhumanoid.experts.evaluate", "--all", "--starts", "0"], "--starts: expected an integer >= 1"),
    (["-m", "mjhumanoid.experts.evaluate", "--all", "--seconds", "nan"], "--seconds: expected a number > 0"),
    (["-m", "mjhumanoid.experts.evaluate", "--skill", "kick"], "--skill needs --expert"),
    # ceilings: a count or a duration beyond them is a usage error, not a hang or an allocation of exabytes
    (["-m", "mjhumanoid.render", "walk", "--out", "{tmp}/v.mp4", "--seconds", "inf"],
     "--seconds: must be a finite number > 0 and <= 3600, got inf"),
    (["-m", "mjhumanoid.render", "walk", "--out", "{tmp}/v.mp4", "--width", "1e20"],
     "--width: expected an integer, got '1e20'"),
    (["-m", "mjhumanoid.render", "walk", "--out", "{tmp}/v.mp4", "--width", "30000", "--height", "30000"],
     "--width: must be a finite number > 15 and <= 4096, got 30000"),
    (["-m", "mjhumanoid.render", "walk", "--out", "{tmp}/v.mp4", "--seconds", "3600", "--width", "4096"],
     "GiB of frames, beyond the 8 GiB ceiling"),
    (["-m", "svae_torchrl.rl.collect", "--out", "{tmp}/demos", "--episodes", "99999999999999999999"],
     "--episodes: expected an integer <= 1000000 (the ceiling of this count)"),
    (["-m", "svae_torchrl.rl.collect", "--out", "{tmp}/demos", "--time_limit", "1e300"],
     "--time_limit: expected a number <= 3600 (the ceiling of this duration)"),
    (["-m", "svae_torchrl.rl.collect", "--out", "{tmp}/demos", "--workers", "100000000000000000000"],
     "--workers: expected an integer <= 1024"),
    (["-m", "svae_torchrl.rl.collect", "--out", "{tmp}/demos", "--envs", "1e20"],
     "--envs: expected an integer >= 1, got '1e20'"),
    (["-m", "svae_torchrl.rl.collect", "--out", "{tmp}/demos", "--envs", "100000"],
     "--envs: expected an integer <= 4096"),
    (["-m", "svae_torchrl.reproduce", "--out", "{tmp}/r", "--seeds", "1e20"], "--seeds: expected an integer >= 1"),
    (["-m", "svae_torchrl.reproduce", "--out", "{tmp}/r", "--seeds", "100000000000000000000"],
     "--seeds: expected an integer <= 1000"),
    (["-m", "svae_torchrl.cvae.training", "--latent_dim", "100000000000000000000", "--out_dir", "{tmp}/run"],
     "--latent_dim: expected an integer <= 1000000000 (the ceiling of this count)"),
    (["-m", "svae_torchrl.cvae.training", "--batch_size", "100000000000000000000", "--out_dir", "{tmp}/run"],
     "--batch_size: expected an integer <= 1000000000"),
]


#: Cases also run as a real process (the interpreter's own exit status and stderr), one per kind of entry point;
#: every case runs in this process (each new process would import torch again: 8 s a case).
IN_A_PROCESS = {0, 3, next(i for i, (argv, _) in enumerate(CASES) if argv[:2] == ["-m", "mjhumanoid.render"])}


def _run_here(argv: list[str], monkeypatch, capsys) -> tuple[int, str]:
    """``python ARGV`` run in this process as ``__main__``: (exit status, stderr)."""
    module = argv[1] if argv[0] == "-m" else None
    args = argv[2:] if module else argv[1:]
    monkeypatch.setattr(sys, "argv", [module or argv[0], *args])
    monkeypatch.chdir(ROOT)
    code, threads = 0, torch.get_num_threads()  # a script may set it after parsing: this process keeps its own
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # runpy: the module is imported already
        try:
            if module:
                runpy.run_module(module, run_name="__main__", alter_sys=True)
            else:
                runpy.run_path(str(ROOT / argv[0]), run_name="__main__")
        except SystemExit as exit:
            code = exit.code if isinstance(exit.code, int) else 1  # sys.exit("message"): status 1
        finally:
            torch.set_num_threads(threads)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("argv, message", CASES, ids=[" ".join(c[0][:2] + c[0][-2:]) for c in CASES])
def test_a_bad_argument_is_a_usage_error(tmp_path, argv, message, monkeypatch, capsys):
    """Exit 2 with the message on stderr, no exception past the entry point, nothing written."""
    code, err = _run_here([a.format(tmp=tmp_path) for a in argv], monkeypatch, capsys)
    assert code == 2 and message in err, (code, err[-2000:])
    assert not any(tmp_path.iterdir())  # nothing written: the corrected rerun starts clean


@pytest.mark.parametrize("index", sorted(IN_A_PROCESS))
@pytest.mark.slow
def test_a_bad_argument_in_a_real_process_exits_2_without_a_traceback(tmp_path, index):
    argv, message = CASES[index]
    argv = [a.format(tmp=tmp_path) for a in argv]
    out = subprocess.run([sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert message in out.stderr and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert not any(tmp_path.iterdir())


def test_a_failed_collection_leaves_nothing_that_blocks_the_corrected_rerun(tmp_path):
    """A .partial/ whose settings were recorded by a call that saved no episode does not block another call."""
    from svae_torchrl.rl.collect import PARTIAL, _claim_partial

    partial = tmp_path / PARTIAL / "kick"
    _claim_partial(partial, {"time_limit": -1.0})
    _claim_partial(partial, {"time_limit": 0.5})  # nothing saved yet: replaced
    (partial / "episode_000000").mkdir()
    with pytest.raises(ValueError, match="holds episodes collected with"):
        _claim_partial(partial, {"time_limit": 1.0})
