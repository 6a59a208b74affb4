"""Every script refuses a bad argument at parse time: a usage error (exit 2) naming the option, nothing written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CASES = [
    (["scripts/collect_demos.py", "--out", "{tmp}/demos", "--skills", "kick", "--time-limit", "-1"],
     "--time-limit: expected a number > 0"),
    (["scripts/collect_demos.py", "--out", "{tmp}/demos", "--skills", "bogus"], "unknown skill 'bogus'; choose from"),
    (["scripts/collect_demos.py", "--out", "{tmp}/demos", "--episodes", "0"], "--episodes: expected an integer >= 1"),
    (["scripts/transfer_policies.py", "--seconds", "-1"], "--seconds: expected a number > 0"),
    (["scripts/transfer_policies.py", "--rsi", "-1"], "--rsi: expected an integer >= 0"),
    (["scripts/transfer_policies.py", "--phases", "1"], "--phases: expected a number in [0, 1)"),
    (["scripts/play_clips.py", "--seconds", "-1"], "--seconds: expected a number > 0"),
    (["scripts/play_clips.py", "--seconds", "nan"], "not finite"),
    (["scripts/bench_collector.py", "--frames", "-5"], "--frames: expected an integer >= 1"),
    (["scripts/bench_batched.py", "--num-envs", "-5"], "--num-envs: expected an integer >= 1"),
    (["scripts/bench_ppo.py", "--baseline", ".", "--iterations", "0"], "--iterations: expected an integer >= 1"),
    (["scripts/bench_ppo.py", "--baseline", ".", "--contender", "c1", "--critic_epochs 0"],
     "--contender c1: argument --critic_epochs: expected an integer >= 1"),
    (["scripts/probe_decoder.py", "--data", "x", "--window", "0"], "--window: expected an integer >= 1"),
    (["scripts/finetune_policy.py", "--progress", "maybe"], "--progress: expected true or false, got 'maybe'"),
    (["scripts/sweep_physics_rate.py", "--rates", "0"], "--rates: expected a number > 0"),
    (["scripts/bench_env.py", "--steps", "-10"], "--steps: expected an integer >= 1"),
    (["scripts/bench_train.py", "--steps", "-1"], "--steps: expected an integer >= 1"),
    (["scripts/reproduce.py", "--out", "{tmp}/r", "--seeds", "0"], "--seeds: expected an integer >= 1"),
    (["scripts/reproduce.py", "--out", "{tmp}/r", "--noise-std", "-0.1"], "--noise-std: expected a number >= 0"),
    (["scripts/reproduce.py", "--out", "{tmp}/r", "--noise-scale", "radians"], "--noise-scale: invalid choice"),
    (["scripts/probe_action_noise.py", "--episodes", "0"], "--episodes: expected an integer >= 1"),
    (["scripts/reproduce.py", "--out", "{tmp}/r", "--backend", "process", "--ray-address", "auto"],
     "--ray-address needs --backend ray"),
    (["scripts/finetune_policy.py", "--backend", "slurm"], "--backend: unknown backend 'slurm'; choose from"),
    (["scripts/bench_scaleout.py", "--episodes", "0"], "--episodes: expected an integer >= 1"),
    (["scripts/train.py", "--steps", "-10", "--out_dir", "{tmp}/run"], "--steps: expected an integer >= 1"),
    (["-m", "svae_torchrl.training", "--config", "{tmp}/none.json"], "none.json: no such config file"),
    (["scripts/collect_demos.py", "--out", "{tmp}/demos", "--stored-action", "noisy"],
     "--stored-action: unknown stored action 'noisy'; choose from executed, expert"),
    (["-m", "mjhumanoid.experts.evaluate", "--all", "--starts", "0"], "--starts: expected an integer >= 1"),
    (["-m", "mjhumanoid.experts.evaluate", "--all", "--seconds", "nan"], "--seconds: expected a number > 0"),
    (["-m", "mjhumanoid.experts.evaluate", "--skill", "kick"], "--skill needs --expert"),
]


@pytest.mark.parametrize("argv, message", CASES, ids=[" ".join(c[0][:1] + c[0][-2:]) for c in CASES])
def test_a_bad_argument_is_a_usage_error(tmp_path, argv, message):
    argv = [a.format(tmp=tmp_path) for a in argv]
    out = subprocess.run([sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert message in out.stderr and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert not any(tmp_path.iterdir())  # nothing written: the corrected rerun starts clean


def test_a_failed_collection_leaves_nothing_that_blocks_the_corrected_rerun(tmp_path):
    """A .partial/ whose settings were recorded by a call that saved no episode does not block another call."""
    from svae_torchrl.collect import PARTIAL, _claim_partial

    partial = tmp_path / PARTIAL / "kick"
    _claim_partial(partial, {"time_limit": -1.0})
    _claim_partial(partial, {"time_limit": 0.5})  # nothing saved yet: replaced
    (partial / "episode_000000").mkdir()
    with pytest.raises(ValueError, match="holds episodes collected with"):
        _claim_partial(partial, {"time_limit": 1.0})
