"""The config, the training loop, checkpoints and exact resumption, and the svae-train console script end to end."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from clip_windows import COMPLEX, SUBSKILLS, clip_episode

from svae_torchrl.checkpoint import load_checkpoint, save_checkpoint
from svae_torchrl.config_cli import write_config_file
from svae_torchrl.cvae.batches import CompositionBatches, EpisodeWindows
from svae_torchrl.cvae.config import OBJECTIVES, TrainConfig
from svae_torchrl.cvae.training import make_batches, train
from svae_torchrl.rl.collect import collect_skill

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--latent_dim", "3", "--encoder_hidden", "8", "--attention_size", "8", "--wavenet_channels", "8",
        "--wavenet_dilations", "1,2", "--policy_hidden", "16", "--batch_size", "4", "--complex_window", "6",
        "--subskill_window", "5", "--eval_windows", "4", "--progress", "false"]


def tiny(tmp_path: Path, *overrides: str) -> TrainConfig:
    return TrainConfig.from_args([*TINY, "--out_dir", str(tmp_path), *overrides])


CLIP = ["--valid_states", "false"]  # the clips' 42-D stand-in states are not DeepMimic's 197-D layout


def clip_batches(config: TrainConfig) -> CompositionBatches:
    """Composition batches over the spin-kick clip and its subskills' clips (42-D stand-in states)."""
    windows = (config.complex_window, *[config.subskill_window] * len(SUBSKILLS))
    sources = [EpisodeWindows([clip_episode(name)], window, skill=name, seed=config.seed + i)
               for i, (name, window) in enumerate(zip((COMPLEX, *SUBSKILLS), windows, strict=True))]
    return CompositionBatches(sources[0], sources[1:])


def csv_rows(out_dir: Path, name: str) -> dict[int, float]:
    lines = (out_dir / "logs" / "scalars" / f"{name}.csv").read_text().splitlines()
    steps = [int(line.split(",")[0]) for line in lines]
    assert len(steps) == len(set(steps)), f"duplicate steps in {name}: {steps}"
    return {int(s): float(v) for s, v in (line.split(",") for line in lines)}


def test_overrides_are_typed_and_unknown_keys_are_rejected():
    config = TrainConfig.from_args(["--objective", "variational_mi", "--lmbda=0.5", "--subskills", "kick,spin",
                                    "--wavenet_dilations", "1,2,4", "--resume"])
    assert (config.objective, config.lmbda, config.subskills, config.wavenet_dilations, config.resume) == (
        "variational_mi", 0.5, ("kick", "spin"), (1, 2, 4), True)
    assert TrainConfig().subskills == ("kick", "spin", "jump")  # from motions/catalogue.json
    assert TrainConfig(complex_skill="backflip").subskills == ("jump", "roll")
    assert TrainConfig.from_args(["--complex_skill", "backflip"]).subskills == ("jump", "roll")
    assert TrainConfig.from_args(["--complex_skill", "backflip", "--subskills", "roll"]).subskills == ("roll",)
    assert TrainConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="unknown config key --stpes; did you mean --steps"):
        TrainConfig.from_args(["--stpes", "3"])
    with pytest.raises(ValueError, match="--steps: expected an integer >= 1, got 'many'"):
        TrainConfig.from_args(["--steps", "many"])
    with pytest.raises(ValueError, match="unknown objective 'elbo'; choose from cvae"):
        TrainConfig.from_args(["--objective", "elbo"])
    with pytest.raises(ValueError, match="no subskills in the catalogue"):
        TrainConfig(complex_skill="walk")
    with pytest.raises(ValueError, match="--steps: expected one argument"):
        TrainConfig.from_args(["--steps"])


@pytest.mark.parametrize("objective", OBJECTIVES)
@pytest.mark.slow
def test_a_resumed_run_repeats_the_uninterrupted_one_exactly(objective, tmp_path):
    """Train 6 steps; separately train, 'die' after step 4 (checkpoint at 3, step 4 already logged), resume to 6.
    The resumed losses, evaluations and CSV rows equal the uninterrupted run's bit for bit."""
    common = ["--objective", objective, "--steps", "6", "--eval_interval", "3", "--log_interval", "1",
              "--checkpoint_interval", "3"]
    common += CLIP
    full_config = tiny(tmp_path / "full", *common)
    full = train(full_config, clip_batches(full_config))
    assert len(full.losses) == 6 and sorted(full.evaluations) == [0, 3, 6]
    # Six steps on fresh windows are too few for the loss to fall reliably at per-entry scales (learning is
    # tested in test_objectives); here the run must only be finite and moving.
    assert all(torch.isfinite(torch.tensor(v)) for v in full.losses.values()) and len(set(full.losses.values())) > 1

    killed_config = tiny(tmp_path / "killed", *common)
    killed = train(killed_config, clip_batches(killed_config), stop_after=4)
    assert sorted(killed.losses) == [1, 2, 3, 4] and load_checkpoint(killed.checkpoint)["step"] == 3
    resumed_config = dataclasses.replace(killed_config, resume=True)
    resumed = train(resumed_config, clip_batches(resumed_config))

    assert resumed.losses == {s: full.losses[s] for s in (4, 5, 6)}
    assert resumed.evaluations[6] == full.evaluations[6]
    assert csv_rows(tmp_path / "killed", "train/loss") == csv_rows(tmp_path / "full", "train/loss")
    assert csv_rows(tmp_path / "killed", "eval/generation_mse") == csv_rows(tmp_path / "full", "eval/generation_mse")


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    """A real collected dataset: the tracking expert with root assist, 2 episodes of 15 steps per skill."""
    root = tmp_path_factory.mktemp("demos")
    config = {"expert": "tracking", "root_assist": True, "noise_std": 0.0, "rsi": True, "time_limit": 0.5,
              "seed": 0, "episodes": 2}
    for skill in TrainConfig().skills():
        collect_skill(root, skill, config)
    return root


@pytest.mark.slow
def test_a_resumed_run_on_collected_demos_repeats_the_uninterrupted_one_exactly(demos, tmp_path):
    """--data: the DemoWindows samplers' generators are checkpointed, so resuming draws the same windows; the
    normaliser fitted to the demos is saved with the model."""
    common = ["--data", str(demos), "--objective", "composition_kl", "--steps", "4", "--eval_interval", "2",
              "--log_interval", "1", "--checkpoint_interval", "2", "--physics_eval", "false"]
    full = train(tiny(tmp_path / "full", *common))
    killed_config = tiny(tmp_path / "killed", *common)
    killed = train(killed_config, stop_after=3)
    before = load_checkpoint(killed.checkpoint)
    shutil.copytree(tmp_path / "killed", tmp_path / "untimed")
    resumed = train(dataclasses.replace(killed_config, resume=True))
    assert sorted(killed.losses) == [1, 2, 3] and resumed.losses == {s: full.losses[s] for s in (3, 4)}
    # The training time counts every start: the resumed run's total includes the seconds before its checkpoint.
    assert load_checkpoint(resumed.checkpoint)["train_s"] > before["train_s"] > 0
    # A checkpoint from before the time was recorded: the total is unknown, not the last start's alone.
    del before["train_s"]
    save_checkpoint(tmp_path / "untimed" / "checkpoint.pt", before)
    untimed = train(dataclasses.replace(killed_config, out_dir=str(tmp_path / "untimed"), resume=True))
    assert load_checkpoint(untimed.checkpoint)["train_s"] is None
    assert resumed.evaluations[4] == full.evaluations[4]
    state = load_checkpoint(resumed.checkpoint)
    assert len(state["sampler"]) == 4  # one generator per skill
    scale = state["model"]["state_decoder_network.module.normalizer.scale"]
    assert scale.shape == (197,) and not torch.equal(scale, torch.ones(197))


@pytest.mark.slow
def test_zero_shot_trains_without_complex_demos_and_bootstrap_starts_from_its_selection(demos, tmp_path):
    """train_on_complex false: the complex slot samples pooled subskill windows; the selected weights (lowest
    validation generation MSE) and final_eval.json are written; init_from starts a run from them."""
    common = ["--data", str(demos), "--steps", "2", "--eval_interval", "1", "--physics_eval", "false"]
    config = tiny(tmp_path / "zeroshot", *common, "--train_on_complex", "false")
    batches = make_batches(config)
    pooled = batches.complex_source.episodes()
    subskill_states = torch.cat([e["state"] for s in config.subskills for e in batches.splits[s].train])
    assert batches.complex_source.skill.startswith("pooled") and torch.equal(
        torch.cat([e["state"] for e in pooled]), subskill_states)
    result = train(config)
    final = json.loads((tmp_path / "zeroshot" / "final_eval.json").read_text())
    scores = csv_rows(tmp_path / "zeroshot", "validation/generation_mse_normalized")
    assert final["selected_step"] == min(scores, key=scores.get) and not final["train_on_complex"]
    assert final["selected_on"] == "subskills"  # no complex demo in its selection either
    assert final["validation_mse_normalized"] == pytest.approx(min(scores.values()))
    assert not final["held_out"]  # 2 episodes per skill cannot be split three ways: said, not hidden
    assert set(final["test"]) >= {"generation_mse_normalized", "hold_still_mse_normalized", "z_zero_mse"}
    boot = tiny(tmp_path / "boot", *common, "--init_from", str(tmp_path / "zeroshot" / "selected.pt"),
                "--steps", "1")
    started = train(boot).evaluations[0]["generation_mse"]  # step 0 = the zero-shot run's selected weights
    assert started == pytest.approx(result.evaluations[final["selected_step"]]["generation_mse"])
    assert started == pytest.approx(final["test"]["generation_mse"])


@pytest.mark.parametrize("objective", ["variational_mi", "nonvariational_mi", "composition_kl"])
def test_every_loss_term_logs_its_share_of_the_encoder_gradient(objective, demos, tmp_path):
    """train/grad_share/<term> every grad_share_interval (and not between): each term's ||d term / d encoder||
    over their sum, so the shares of one step sum to 1 and the shaping term's is positive."""
    train(tiny(tmp_path, "--data", str(demos), "--objective", objective, "--steps", "3", "--log_interval", "1",
               "--grad_share_interval", "2", "--eval_interval", "0"))
    shaping = "composition" if objective == "composition_kl" else "mi"
    terms = ("state", "action", "kl", "rollout", shaping)
    shares = {t: csv_rows(tmp_path, f"train/grad_share/{t}") for t in terms}
    assert all(sorted(shares[t]) == [2] for t in terms) and sorted(csv_rows(tmp_path, "train/loss")) == [1, 2, 3]
    assert sum(shares[t][2] for t in terms) == pytest.approx(1.0)
    assert all(0 < shares[t][2] < 1 for t in terms), {t: shares[t][2] for t in terms}
    state = load_checkpoint(tmp_path / "checkpoint.pt")["model"]
    deltas = state["state_decoder_network.module.delta_normalizer.scale"]  # fitted to the demos' deltas, saved
    assert deltas.shape == (197,) and not torch.equal(deltas, torch.ones(197))


def test_valid_states_need_deepmimic_states(tmp_path):
    config = tiny(tmp_path, "--steps", "1", "--eval_interval", "0")
    with pytest.raises(ValueError, match="valid_states false"):
        train(config, clip_batches(config))


def test_checkpoints_are_plain_and_resuming_with_another_config_fails(tmp_path):
    config = tiny(tmp_path, "--steps", "2", "--eval_interval", "0", *CLIP)
    train(config, clip_batches(config))
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["step"] == 2 and TrainConfig.from_dict(state["config"]) == config
    assert set(state) == {"step", "config", "model", "optimiser", "rng", "sampler", "data_fingerprint", "train_s",
                          "sha256"}
    assert not list(tmp_path.glob(".checkpoint.pt.*"))  # no temporary file left behind
    changed = dataclasses.replace(config, lr=1e-2, resume=True)
    with pytest.raises(ValueError, match=r"different config: \['lr'\] differ"):
        train(changed, clip_batches(changed))


@pytest.mark.slow
def test_train_script_runs_on_physics_rollouts_and_resumes(tmp_path):
    """svae-train (the installed console script) on its default data (clip-tracking rollouts in mjhumanoid,
    197-D), with the physics evaluation: 2 steps; then ``python -m svae_torchrl.cvae.training --config`` of that run
    with ``--steps 3 --resume`` on top; the result equals an uninterrupted in-process run."""
    args = [*TINY, "--out_dir", str(tmp_path / "script"), "--objective", "composition_kl", "--tracking_episodes",
            "1", "--tracking_steps", "20", "--eval_interval", "1", "--log_interval", "1"]
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": str(ROOT)}
    config = write_config_file(TrainConfig.from_args([*args, "--steps", "2"]), tmp_path / "config.json")
    for command in ([str(Path(sys.executable).parent / "svae-train"), *args, "--steps", "2"],
                    ["-m", "svae_torchrl.cvae.training", "--config", str(config), "--steps", "3", "--resume"]):
        argv = [sys.executable, *command] if command[0] == "-m" else command
        run = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr[-2000:]
    reference = train(TrainConfig.from_args([*args, "--out_dir", str(tmp_path / "reference"), "--steps", "3"]))
    assert csv_rows(tmp_path / "script", "train/loss") == reference.losses
    physics = csv_rows(tmp_path / "script", "eval/physics_time_up")
    assert sorted(physics) == [0, 1, 2, 3] and all(0 < t <= 20 / 30 + 1e-9 for t in physics.values())
    assert "loss" in run.stdout


def test_a_run_with_torchrl_logging_and_physics_evaluation_warns_nothing_from_our_code(tmp_path):
    """Future and deprecation warnings attributed to our own files (torchrl's warnings about how it is called
    land on the calling line): none in a short run on physics rollouts with its CSV logs and physics evaluation."""
    config = tiny(tmp_path, "--steps", "2", "--tracking_episodes", "1", "--tracking_steps", "20", "--eval_interval",
                  "2", "--log_interval", "1")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train(config)
    ours = [f"{w.filename}:{w.lineno}: {w.category.__name__}: {w.message}" for w in caught
            if issubclass(w.category, (FutureWarning, DeprecationWarning))
            and Path(w.filename).resolve().is_relative_to(ROOT) and ".venv" not in Path(w.filename).parts]
    assert not ours, ours
    assert sorted(csv_rows(tmp_path, "train/loss")) == [1, 2]
    assert sorted(csv_rows(tmp_path, "eval/physics_time_up")) == [0, 2]


def test_missing_data_module_or_folder_fails_clearly(tmp_path):
    config = tiny(tmp_path, "--data", str(tmp_path / "nowhere"))
    with pytest.raises((RuntimeError, FileNotFoundError, ValueError), match="DemoWindows|nowhere"):
        train(config)


@pytest.mark.slow
def test_probe_decoder_script_scores_a_checkpoint_on_demos(demos, tmp_path):
    """tools/decoder_z_probe.py end to end: teacher-forced and free-running MSE, z variants, baselines."""
    train(tiny(tmp_path, "--data", str(demos), "--steps", "1", "--eval_interval", "0"))
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, str(ROOT / "tools" / "decoder_z_probe.py"), "--data", str(demos),
                          "--window", "4", str(tmp_path / "checkpoint.pt")], env=env, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    for row in ("teacher-forced", "free own z @4", "free other z @4", "max |quat norm - 1|", "hold first state"):
        assert row in run.stdout
    assert float(run.stdout.split("max |quat norm - 1|")[1].split()[0]) < 1e-5  # rollouts keep states valid
