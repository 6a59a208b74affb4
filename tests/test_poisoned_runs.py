"""Damaged checkpoints, fine-tuned weights and clips are refused with a clear error instead of trained or acted on.

The attack files are built here: one byte flipped inside a tensor of a real training checkpoint, a checkpoint
re-saved with step -5 or beyond --steps, fine-tuned weights with a NaN, clips with 1e308 root positions or
durations.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from clip_windows import COMPLEX, SUBSKILLS, TINY_TRAIN_ARGS, clip_episode

from mjhumanoid.experts.deepmimic_policy import DeepMimicPolicy
from mjhumanoid.experts.zoo import load_finetuned
from mjhumanoid.motion import Clip, MotionFormatError, clip_path
from svae_torchrl.checkpoint import load_checkpoint, save_checkpoint
from svae_torchrl.cvae.batches import CompositionBatches, EpisodeWindows
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.training import load_trained, train
from svae_torchrl.safe_files import CorruptFileError

TINY = [*TINY_TRAIN_ARGS, "--steps", "3"]
ROOT = Path(__file__).resolve().parents[1]


def _batches(config: TrainConfig) -> CompositionBatches:
    sources = [EpisodeWindows([clip_episode(name)], window, skill=name, seed=i)
               for i, (name, window) in enumerate(zip((COMPLEX, *SUBSKILLS),
                                                      (6, *[5] * len(SUBSKILLS)), strict=True))]
    return CompositionBatches(sources[0], sources[1:])


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[TrainConfig, Path]:
    out = tmp_path_factory.mktemp("run")
    config = TrainConfig.from_args([*TINY, "--out_dir", str(out)])
    return config, train(config, _batches(config)).checkpoint


def _resume(config: TrainConfig, checkpoint: Path, tmp_path: Path) -> None:
    copy = tmp_path / "run"
    copy.mkdir()
    (copy / "checkpoint.pt").write_bytes(checkpoint.read_bytes())
    resumed = dataclasses.replace(config, out_dir=str(copy), resume=True, steps=5)
    train(resumed, _batches(resumed))


def test_a_flipped_byte_inside_a_tensor_is_refused_on_resume(trained, tmp_path):
    config, checkpoint = trained
    raw = bytearray(checkpoint.read_bytes())
    weight = load_checkpoint(checkpoint)["model"]
    # the bytes of one stored tensor: find a run of its float32 bytes in the file and flip one bit inside
    tensor = next(v for v in weight.values() if v.numel() >= 64)
    needle = tensor.reshape(-1)[:16].numpy().tobytes()
    at = raw.find(needle)
    assert at > 0
    raw[at + 5] ^= 0x01
    bad = tmp_path / "bad" / "checkpoint.pt"
    bad.parent.mkdir()
    bad.write_bytes(bytes(raw))
    assert torch.load(bad, weights_only=True)["step"] == 3  # torch itself reads the damaged file without a word
    with pytest.raises(CorruptFileError, match="fails its sha256 check"):
        _resume(config, bad, tmp_path)
    with pytest.raises(CorruptFileError, match="fails its sha256 check"):
        load_trained(bad, 42, 36)


@pytest.mark.parametrize("step", [-5, 99, 2.5])
def test_a_step_outside_the_run_is_refused(trained, tmp_path, step):
    config, checkpoint = trained
    state = load_checkpoint(checkpoint)
    forged = tmp_path / "forged.pt"
    save_checkpoint(forged, {**{k: v for k, v in state.items() if k != "sha256"}, "step": step})
    with pytest.raises(ValueError, match="a resumable step is an integer in 0..--steps 5"):
        _resume(config, forged, tmp_path)


def test_non_finite_weights_are_refused(trained, tmp_path):
    config, checkpoint = trained
    state = load_checkpoint(checkpoint)
    name = next(iter(state["model"]))
    state["model"][name] = torch.full_like(state["model"][name], float("nan"))
    forged = tmp_path / "nan.pt"
    save_checkpoint(forged, {k: v for k, v in state.items() if k != "sha256"})
    with pytest.raises(CorruptFileError, match=f"{name} holds non-finite"):
        _resume(config, forged, tmp_path)


def test_init_from_refuses_what_resume_refuses(trained, tmp_path):
    """A checkpoint with a valid digest but an inf LSTM weight, or with no digest, does not start a run."""
    config, checkpoint = trained
    state = load_checkpoint(checkpoint)
    name = next(k for k in state["model"] if "lstm" in k and "weight" in k)
    state["model"][name][0, 0] = float("inf")
    forged = tmp_path / "inf.pt"
    save_checkpoint(forged, {k: v for k, v in state.items() if k != "sha256"})
    assert torch.isinf(load_checkpoint(forged)["model"][name]).any()  # its digest is valid
    legacy = tmp_path / "legacy.pt"
    torch.save({k: v for k, v in load_checkpoint(checkpoint).items() if k != "sha256"}, legacy)
    for bad, message in ((forged, f"--init_from {forged}: {name} holds non-finite"),
                         (legacy, "carries no sha256 digest")):
        fresh = dataclasses.replace(config, out_dir=str(tmp_path / bad.stem), init_from=str(bad))
        with pytest.raises(CorruptFileError, match=message):
            train(fresh, _batches(fresh))
        assert not (tmp_path / bad.stem / "checkpoint.pt").exists()
    cmd = [sys.executable, "-m", "svae_torchrl.cvae.training", *TINY, "--out_dir", str(tmp_path / "cli"),
           "--init_from", str(forged)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.stderr.strip().splitlines()[-1].startswith(f"train: --init_from {forged}: {name} holds non-finite")
    assert sorted(p.name for p in (tmp_path / "cli").iterdir()) == [".lock"]


def test_a_checkpoint_without_a_digest_is_refused(trained, tmp_path):
    _, checkpoint = trained
    legacy = tmp_path / "legacy.pt"
    torch.save({k: v for k, v in load_checkpoint(checkpoint).items() if k != "sha256"}, legacy)
    with pytest.raises(CorruptFileError, match="carries no sha256 digest"):
        load_checkpoint(legacy)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(checkpoint.read_bytes()[:1000])
    with pytest.raises(CorruptFileError, match="cannot be read as a checkpoint"):
        load_checkpoint(cut)


def test_finetuned_weights_with_nan_are_refused(tmp_path):
    state = DeepMimicPolicy.from_skill("walk").state_dict()
    state["hidden0.weight"][3, 7] = float("nan")
    path = tmp_path / "walk.pt"
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"\['hidden0.weight'\] hold NaN or inf"):
        load_finetuned("walk", path=path)


@pytest.mark.parametrize("column, value, message", [(1, 1e308, "root positions"), (0, 1e308, "plausible frame"),
                                                    (0, 1e-9, "plausible frame")])
def test_clips_with_implausible_values_are_refused(layout, tmp_path, column, value, message):
    data = json.loads(clip_path("walk").read_text())
    data["Frames"][3][column] = value
    path = tmp_path / "humanoid3d_walk.txt"
    path.write_text(json.dumps(data))
    with pytest.raises(MotionFormatError, match=message):
        Clip.load(path, layout)
