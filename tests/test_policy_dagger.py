"""The policy decoder fitted for closed loop (DART labels, DAgger rounds), the closed-loop stage's tables, and the
learning-speed stage that starts PPO from it: on a tiny spinkick run trained on real collected demos (the paper
protocol: subskills only), with the shipped experts labelling."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mjhumanoid.catalogue import load_catalogue
from svae_torchrl.cvae.batches import episode_windows
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.evaluate import encode
from svae_torchrl.cvae.training import train
from svae_torchrl.reproduce.closed_loop import (
    closed_loop_record,
    closed_loop_seeds,
    composed_latent,
    demo_seeds,
    expert_labeller,
    load_run,
    main,
    run_split,
)
from svae_torchrl.reproduce.closed_loop_stage import _job, closed_loop_results
from svae_torchrl.reproduce.learning_speed import (
    LatentPolicy,
    frames_to,
    fresh_critic,
    starting_policies,
)
from svae_torchrl.reproduce.policy_dagger import (
    DAGGER_STREAM,
    DaggerConfig,
    finetune_policy,
    held_out_seeds,
    training_skills,
)
from svae_torchrl.reproduce.policy_dagger import main as dagger_main
from svae_torchrl.reproduce.presets import ClosedLoopSpec, Preset, default_expert, parse_expert
from svae_torchrl.rl.collect import collect_skill
from svae_torchrl.rl.data import read_card
from svae_torchrl.rl.ppo import FinetuneConfig, finetune

TINY = ["--latent_dim", "3", "--encoder_hidden", "8", "--attention_size", "8", "--wavenet_channels", "8",
        "--wavenet_dilations", "1,2", "--policy_hidden", "32", "--batch_size", "4", "--complex_window", "6",
        "--subskill_window", "5", "--eval_windows", "4", "--progress", "false"]
SECONDS = 1.0


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Demos of spinkick and its subskills from their default experts (3 episodes of 1 s, noisy actions; spin's
    tracker held up by the root assist) and a tiny paper-protocol run (subskills reconstructed) trained 4 steps."""
    root = tmp_path_factory.mktemp("dagger")
    demos = root / "demos"
    for skill in ("spinkick", "kick", "spin", "jump", "roll"):
        expert, assist = parse_expert(default_expert(skill))
        collect_skill(demos, skill, {"expert": expert, "root_assist": assist, "noise_std": 0.02,
                                     "noise_scale": "a_norm", "rsi": True, "time_limit": SECONDS, "seed": 0,
                                     "episodes": 3})
    train(TrainConfig.from_args([*TINY, "--data", str(demos), "--out_dir", str(root / "run"), "--steps", "4",
                                 "--eval_interval", "2", "--physics_eval", "false", "--control_subskills", "roll",
                                 "--reconstruct", "subskills", "--tau_source", "complex_posterior"]))
    return root / "run", demos


def test_the_policy_is_fitted_on_the_skills_its_run_reconstructed():
    config = TrainConfig()
    assert training_skills(config) == ("spinkick", "kick", "spin", "jump")
    assert training_skills(dataclasses.replace(config, reconstruct=("subskills",))) == ("kick", "spin", "jump")
    assert training_skills(dataclasses.replace(config, train_on_complex=False)) == ("kick", "spin", "jump")
    with pytest.raises(ValueError, match="rounds >= 0"):
        DaggerConfig(rounds=-1)


def test_dagger_starts_come_from_their_own_stream_away_from_the_demos_and_the_evaluation(run):
    card = read_card(run[1])
    held = held_out_seeds(card, ["jump"])["jump"]
    assert set(demo_seeds(card, "jump")) <= set(held) and set(closed_loop_seeds("jump", 20)) <= set(held)
    drawn = closed_loop_seeds("jump", 32, 1, held, stream=DAGGER_STREAM)
    assert len(drawn) == 32 and not set(drawn) & set(held)


@pytest.mark.slow
def test_dart_and_dagger_fit_only_the_policy_on_expert_labels_and_keep_it_up_longer(run):
    loss, config, _ = load_run(run[0])
    config = dataclasses.replace(config, data=str(run[1]))
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    card = read_card(run[1])
    dagger = DaggerConfig(rounds=1, starts=6, seconds=SECONDS, steps=400, batch_size=128)
    tuned, record = finetune_policy(loss, config, ["jump"], dagger, exclude_seeds=held_out_seeds(card, ["jump"]))
    assert all(torch.equal(v, loss.state_dict()[k]) for k, v in before.items())  # the run's model is untouched
    changed = {k for k, v in tuned.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("policy_network.") for k in changed)  # encoder, decoder, normaliser kept
    rounds = record["rounds"]
    assert [r["round"] for r in rounds] == [0, 1] and rounds[1]["transitions"] > rounds[0]["transitions"]
    assert 0.0 <= rounds[1]["rollout_success"]["jump"] <= 1.0
    # the fitted policy reproduces the expert's clean action at the demos' states far better than the run's
    windows = torch.stack([w for e in run_split(config, "jump", config.subskill_window).train
                           for w in episode_windows(e, config.subskill_window)])
    states = windows["state"].reshape(-1, 197)
    clean = torch.as_tensor(expert_labeller("jump")[1](states.double().numpy(), np.zeros(len(states))))
    z = encode(loss, windows).repeat_interleave(config.subskill_window, 0)
    with torch.no_grad():
        error = {name: (model.policy_network.module(states, z)[0].double() - clean).pow(2).mean().item()
                 for name, model in (("run", loss), ("tuned", tuned))}
    assert error["tuned"] < 0.5 * error["run"], error
    up = {name: closed_loop_record(model, config, run[1], "jump", starts=6, seconds=SECONDS, sources=("mean_z",),
                                   card=card)["sources"]["mean_z"]["time_up"] for name, model in
          (("run", loss), ("tuned", tuned))}
    assert up["tuned"] > up["run"], up


@pytest.mark.slow
def test_the_zfree_baseline_is_a_fresh_network_fitted_with_z_at_zero(run):
    loss, config, _ = load_run(run[0])
    config = dataclasses.replace(config, data=str(run[1]))
    zfree, record = finetune_policy(loss, config, ["kick"], DaggerConfig(rounds=0, steps=5), zfree=True)
    assert record["zfree"] and len(record["rounds"]) == 1
    first = "policy_network.module.net.0.weight"
    assert not torch.equal(zfree.state_dict()[first], loss.state_dict()[first])
    torch.manual_seed(123)  # the fresh network is the seed's, whatever the global generator holds
    again, _ = finetune_policy(loss, config, ["kick"], DaggerConfig(rounds=0, steps=5), zfree=True)
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in zfree.state_dict().items())


@pytest.mark.slow
def test_the_commands_write_a_fitted_policy_the_closed_loop_command_reads(run, tmp_path, capsys):
    tuned, zfree = tmp_path / "tuned.pt", tmp_path / "zfree.pt"
    common = ["--data", str(run[1]), "--skills", "kick", "--rounds", "0", "--steps", "5", "--progress", "false"]
    dagger_main([str(run[0]), *common, "--out", str(tuned)])
    dagger_main([str(run[0]), *common, "--out", str(zfree), "--zfree", "true"])
    assert "round 0:" in capsys.readouterr().out
    main([str(tuned), "--data", str(run[1]), "--skill", "kick", "--starts", "2", "--seconds", "0.3",
          "--sources", "mean_z", "--zfree_bc", str(zfree), "--progress", "false"])
    printed = capsys.readouterr().out
    assert "| mean_z |" in printed and "| zfree_bc |" in printed and "not recorded" not in printed
    with pytest.raises(SystemExit) as missing:
        dagger_main([str(run[0]), "--data", str(run[1]), "--skills", "punch", "--out", str(tmp_path / "x.pt")])
    assert missing.value.code == 2 or "punch" in str(missing.value.code)


@pytest.mark.slow
def test_the_stage_job_fills_results_tables_for_the_task_and_each_subskill(run, physics):
    spec = ClosedLoopSpec(starts=2, seconds=0.4, rounds=1, dagger_starts=2, steps=5)
    job = {"task": "spinkick", "seed": 0, "spec": dataclasses.asdict(spec), "key": {},
           "runs": {"cvae": str(run[0])}, "demos": str(run[1]), "video_objective": "cvae"}
    record = _job(job)
    traces = record.pop("traces")
    assert set(traces) == {"expert", "own_z", "composed"}
    assert all(t.shape[1] == physics.model.nq for t in traces.values())
    preset = Preset("t", tasks=("spinkick",), objectives=("cvae",), seeds=(0,), protocols=("paper",),
                    paper_objectives=("cvae",), closed_loop=spec)
    tasks, skills = closed_loop_results({"spinkick_seed0": record}, preset)
    tracking = tasks["spinkick"]["closed_loop"]
    assert (tracking["starts"], tracking["horizon_s"], tracking["seeds"]) == (2, 0.4, ["0"])
    assert tracking["policy_fitted_on"] == ["spinkick"]
    assert set(tracking["objectives"]["cvae"]) == {"own_z", "mean_z", "composed", "wrong_set"}
    for row in (*tracking["objectives"]["cvae"].values(), tracking["zfree_bc"]):
        assert 0.0 <= row["success"] <= 1.0 and row["reward_ratio"] == pytest.approx(
            row["reward"] / tracking["expert"]["reward"])
    composition = tasks["spinkick"]["closed_loop_composition"]
    assert composition["policy_fitted_on"] == ["kick", "spin", "jump"]
    assert set(skills) == set(load_catalogue()["spinkick"].subskills)
    assert "composed" not in skills["kick"]["closed_loop"]["objectives"]["cvae"]  # kick has no subskills
    assert skills["jump"]["closed_loop"]["seeds"] == ["spinkick/0"]


def test_latent_policy_is_the_decoders_mean_action_at_its_z(run):
    loss, config, _ = load_run(run[0])
    config = dataclasses.replace(config, data=str(run[1]))
    z = composed_latent(loss, config, read_card(run[1]), "spinkick")
    assert z.shape == (3,)
    actor = LatentPolicy(loss, z, torch.ones(36))
    states = torch.stack([e["state"][0] for e in run_split(config, "kick", 5).train])
    with torch.no_grad():
        assert torch.equal(actor(states), loss.policy_network.module(states, z.expand(len(states), -1))[0])
    assert all(p.requires_grad for p in actor.parameters())  # PPO moves it; the run's model stays frozen
    with pytest.raises(ValueError, match="z must be"):
        LatentPolicy(loss, torch.zeros(4), torch.ones(36))


def test_every_contender_gets_the_same_fresh_critic_with_the_tasks_normalisation():
    first, again = fresh_critic("spinkick", 3), fresh_critic("spinkick", 3)
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in first.state_dict().items())
    assert not torch.equal(first.hidden0.weight, fresh_critic("spinkick", 4).hidden0.weight)
    assert first.hidden0.out_features == 256 and float(first.value_std) > 1.0  # DeepMimic's value scale, not 1
    assert frames_to([(0, 0.1), (10, 0.5), (20, 0.4)], 0.45) == 10 and frames_to([(0, 0.1)], 0.45) is None


def test_finetune_refuses_given_networks_beside_init_options(tmp_path, run):
    loss, _, _ = load_run(run[0])
    actor = LatentPolicy(loss, torch.zeros(3), torch.ones(36))
    config = FinetuneConfig(skill="spinkick", init_from="deepmimic:walk", out_dir=str(tmp_path), progress=False)
    with pytest.raises(ValueError, match="leave init_from"):
        finetune(config, networks=(actor, fresh_critic("spinkick", 0)))


def test_a_run_that_saw_the_complex_skill_is_no_start_for_learning_it(run):
    loss, config, _ = load_run(run[0])
    config = dataclasses.replace(config, data=str(run[1]), reconstruct=("complex", "subskills"))
    with pytest.raises(ValueError, match="subskill-only"):
        starting_policies({"cvae": (loss, config)}, read_card(run[1]), "spinkick", DaggerConfig(rounds=0, steps=1),
                          torch.ones(36), 0)
