"""PPO fine-tuning of DeepMimic's policies in mjhumanoid: the critic, DeepMimic's exploration, real PPO steps."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mjhumanoid.experts import DeepMimicCritic, DeepMimicPolicy, read_checkpoint, skill_checkpoint
from mjhumanoid.experts.zoo import load_finetuned
from svae_torchrl.checkpoint import save_checkpoint
from svae_torchrl.config_cli import ConfigError, ConfigParser
from svae_torchrl.rl.ppo import (
    EXPLORATORY,
    ExplorationGate,
    FinetuneConfig,
    _collector,
    _normalise_advantage,
    _policy_lag,
    finetune,
    initial_networks,
    make_actor,
)
from svae_torchrl.rl.ppo import main as ppo_main
from svae_torchrl.safe_files import sha256_of

CRITIC = "agent/main/critic"
NORM = "agent/resource"


def test_critic_matches_independent_numpy_forward_pass():
    t = {k: v.astype(np.float64) for k, v in read_checkpoint(skill_checkpoint("walk")).items()}
    states = t[f"{NORM}/s_norm/mean"] + t[f"{NORM}/s_norm/std"] * np.random.default_rng(0).standard_normal((64, 197))
    x = (states - t[f"{NORM}/s_norm/mean"]) / t[f"{NORM}/s_norm/std"]
    h = np.maximum(x @ t[f"{CRITIC}/0/dense/kernel"] + t[f"{CRITIC}/0/dense/bias"], 0)
    h = np.maximum(h @ t[f"{CRITIC}/1/dense/kernel"] + t[f"{CRITIC}/1/dense/bias"], 0)
    want = (h @ t[f"{CRITIC}/dense/kernel"] + t[f"{CRITIC}/dense/bias"]) * t[f"{NORM}/val_norm/std"] \
        + t[f"{NORM}/val_norm/mean"]
    with torch.no_grad():
        got = DeepMimicCritic.from_skill("walk")(torch.as_tensor(states, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)


def test_critic_rejects_an_actor_only_checkpoint():
    tensors = {k: v for k, v in read_checkpoint(skill_checkpoint("walk")).items() if "critic" not in k}
    with pytest.raises(ValueError, match="missing tensors"):
        DeepMimicCritic.from_tensors(tensors)


def test_exploration_gate_explores_at_its_rate_and_takes_the_mean_otherwise():
    torch.manual_seed(0)
    loc, sampled = torch.zeros(20000, 36), torch.ones(20000, 36)
    action, explore = ExplorationGate(0.2)(loc, sampled)
    assert explore.shape == (20000, 1)
    assert explore.float().mean().item() == pytest.approx(0.2, abs=0.01)
    assert torch.equal(action, explore.float().expand(-1, 36))


def test_advantage_is_normalised_over_exploratory_steps_and_clipped():
    adv = torch.cat([torch.randn(1000, 1) * 3 + 5, torch.full((10, 1), 1e3)])
    explored = torch.ones(1010, 1, dtype=torch.bool)
    explored[1000:] = False
    batch = TensorDict({"advantage": adv, EXPLORATORY: explored}, batch_size=[1010])
    _normalise_advantage(batch, clip=4.0)
    assert batch["advantage"][:1000].mean().item() == pytest.approx(0.0, abs=0.01)
    assert batch["advantage"][:1000].std().item() == pytest.approx(1.0, abs=0.05)
    assert torch.all(batch["advantage"][1000:] == 4.0)


def test_missing_finetuned_weights_say_how_to_make_them(tmp_path):
    with pytest.raises(FileNotFoundError, match="svae-finetune"):
        load_finetuned("jump", path=tmp_path / "jump.pt")


@pytest.mark.parametrize("flag, value", [
    ("gamma", "-1"), ("gamma", "1.5"), ("lmbda", "-0.1"), ("lmbda", "1e20"), ("clip_epsilon", "0"),
    ("clip_epsilon", "1"), ("clip_epsilon", "-0.2"), ("advantage_clip", "0"), ("advantage_clip", "-4"),
    ("advantage_clip", "1e20"), ("exploration_rate", "0"), ("exploration_rate", "1.5"), ("actor_lr", "1e20"),
    ("critic_lr", "-1"), ("noise", "1e20"), ("time_limit", "1e20"), ("eval_seconds", "1e20"),
])
def test_ppo_settings_outside_their_range_are_refused_as_usage_errors_naming_the_flag(tmp_path, capsys, flag, value):
    """From a flag (exit 2 before any file is written), a config file or Python, with the same bound named."""
    run = tmp_path / "run"
    with pytest.raises(SystemExit) as exited:
        ppo_main([f"--{flag}", value, "--out_dir", str(run)])
    err = capsys.readouterr().err
    assert exited.value.code == 2 and f"argument --{flag}: expected a number" in err and repr(value) in err
    assert not run.exists()
    config_file = tmp_path / "config.json"
    config_file.write_text(json.dumps({flag: float(value), "out_dir": str(run)}))
    with pytest.raises(SystemExit) as exited:
        ppo_main(["--config", str(config_file)])
    assert exited.value.code == 2 and f"{flag}: expected a number" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=rf"^{flag}: expected a number"):
        FinetuneConfig(**{flag: float(value)})
    assert not run.exists()


def test_ppo_config_accepts_the_edges_of_each_range():
    parsed, _ = ConfigParser(FinetuneConfig).parse(["--gamma", "0", "--lmbda", "1", "--clip_epsilon", "0.999",
                                                    "--advantage_clip", "1000", "--exploration_rate", "1",
                                                    "--actor_lr", "0", "--noise", "10", "--eval_seconds", "3600"])
    assert (parsed.gamma, parsed.lmbda, parsed.clip_epsilon, parsed.advantage_clip, parsed.exploration_rate,
            parsed.actor_lr, parsed.noise, parsed.eval_seconds) == (0.0, 1.0, 0.999, 1000.0, 1.0, 0.0, 10.0, 3600.0)
    assert FinetuneConfig(gamma=1, lmbda=0).gamma == 1.0


@pytest.mark.slow
def test_ppo_iterations_on_real_episodes_move_the_actor_and_its_workers(tmp_path):
    config = FinetuneConfig(skill="walk", iterations=3, frames_per_batch=256, workers=2, envs_per_worker=4, epochs=1,
                            critic_epochs=2, minibatch=64,
                            critic_warmup=1, actor_lr=1e-4, eval_interval=1, eval_seconds=0.5, eval_random_starts=1,
                            out_dir=str(tmp_path), progress=False)
    result = finetune(config)
    assert sorted(result.evaluations) == [0, 1, 2, 3]
    with (tmp_path / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3]  # 0: the pre-trained actor's evaluation
    for r in rows[1:]:
        assert 0.05 < float(r["exploratory"]) < 0.45  # DeepMimic's rate 0.2 over 256 steps
        assert 0.0 < float(r["batch_reward"]) <= 1.0 and np.isfinite(float(r["loss_critic"]))
        # The workers acted with the weights the learner has at collection time (synced every iteration).
        assert float(r["policy_lag"]) == 0.0
        # Minibatch steps: the critic's 2 epochs over all 256 frames; the actor's 1 over the exploratory ones,
        # none in the warm-up iteration.
        explored = round(float(r["exploratory"]) * 256)
        assert int(r["critic_steps"]) == 2 * 256 // 64
        assert int(r["actor_steps"]) == (0 if r["iteration"] == "1" else -(-explored // 64))
    # Only the critic learns in the warm-up iteration: the deterministic evaluation is unchanged, and the
    # workers' actions in iteration 2 are still the pre-trained actor's. From iteration 2 the actor moves, and
    # iteration 3's workers act with the moved actor.
    assert result.evaluations[1] == result.evaluations[0]
    assert float(rows[2]["drift_from_pretrained"]) < 1e-4
    assert float(rows[3]["drift_from_pretrained"]) > 1e-3
    assert np.isfinite(float(rows[3]["loss_objective"]))
    card = json.loads((tmp_path / "card.json").read_text())
    assert card["frames"] == 768 and card["pretrained"] == result.evaluations[0]
    pretrained = DeepMimicPolicy.from_skill("walk")
    tuned = load_finetuned("walk", path=result.last_weights)  # loads with weights_only=True
    assert not torch.equal(tuned.hidden0.weight, pretrained.hidden0.weight)
    best = load_finetuned("walk", path=result.best_weights)
    if result.best_iteration == 0:  # nothing beat the pre-trained actor: it is what best.pt holds
        assert torch.equal(best.hidden0.weight, pretrained.hidden0.weight)
    if result.best_iteration == 3:
        assert torch.equal(best.hidden0.weight, tuned.hidden0.weight)


@pytest.mark.slow
def test_a_stopped_run_resumes_from_its_checkpoint_and_refuses_other_settings(tmp_path):
    def config(**kw):
        return FinetuneConfig(**{**dict(skill="walk", iterations=2, frames_per_batch=128, workers=1,
                                        envs_per_worker=4,
                                        epochs=1, minibatch=64, critic_warmup=0, actor_lr=1e-4, eval_interval=1,
                                        eval_seconds=0.3, eval_random_starts=1, checkpoint_interval=1,
                                        out_dir=str(tmp_path), progress=False), **kw})

    finetune(config())
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert saved["iteration"] == 2 and saved["generation"] == 0
    with pytest.raises(ValueError, match="--resume true"):
        finetune(config(iterations=3))
    with pytest.raises(ValueError, match="actor_lr"):
        finetune(config(iterations=3, actor_lr=1e-3, resume=True))
    # best.pt is written whenever the selection changes, and again from a checkpoint: a run stopped between
    # checkpoints still has its selected actor.
    assert torch.equal(torch.load(tmp_path / "best.pt", weights_only=True)["output.weight"],
                       saved["best_state"]["output.weight"])
    (tmp_path / "best.pt").unlink()
    finetune(config(resume=True))  # at its last iteration already: nothing to train
    assert torch.equal(torch.load(tmp_path / "best.pt", weights_only=True)["output.weight"],
                       saved["best_state"]["output.weight"])
    result = finetune(config(iterations=3, resume=True))
    with (tmp_path / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3]
    assert float(rows[1]["batch_reward"]) == pytest.approx(saved["rows"][1]["batch_reward"])  # the log carried over
    card = json.loads((tmp_path / "card.json").read_text())
    assert card["resumed"] == 1 and card["frames"] == 3 * 128 and sorted(result.evaluations) == [0, 1, 2, 3]
    assert card["wall_s"] > saved["wall_s"] > 0  # the training time of both starts
    # The resumed learner started from the saved weights: iteration 3's drift is measured from them.
    resumed = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert resumed["iteration"] == 3 and resumed["generation"] == 1
    assert not torch.equal(resumed["policy"]["output.weight"], saved["policy"]["output.weight"])
    # A checkpoint from before critic_epochs was split off epochs: its critic ran `epochs` passes, and a resume
    # must say so, not take today's default.
    resumed["config"].pop("critic_epochs")
    resumed["config"]["epochs"] = 2
    # Written, too, while the config had the options since retired, each off: they are dropped.
    resumed["config"].update(precision="float32", root_assist=0.0, root_assist_iterations=0,
                             root_assist_max_falls=0.0, root_assist_position=True)
    resumed["assist_steps"] = 0
    save_checkpoint(tmp_path / "checkpoint.pt", resumed)
    assert FinetuneConfig.critic_epochs != 2
    with pytest.raises(ValueError, match="critic_epochs=2"):
        finetune(config(iterations=4, epochs=2, resume=True))
    finetune(config(iterations=4, epochs=2, critic_epochs=2, resume=True))
    resumed = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert resumed["iteration"] == 4 and "precision" not in resumed["config"]
    # A run that had a retired option on cannot go on without it: its resume is refused, naming the option.
    for name, value in (("precision", "bfloat16"), ("root_assist", 0.5), ("root_assist_position", False)):
        save_checkpoint(tmp_path / "checkpoint.pt", {**resumed, "config": {**resumed["config"], name: value}})
        with pytest.raises(ValueError, match=f"{name}={value!r}, an option that has been retired"):
            finetune(config(iterations=4, epochs=2, critic_epochs=2, resume=True))


def _small_config(tmp_path, **kw) -> FinetuneConfig:
    return FinetuneConfig(**{**dict(skill="walk", iterations=2, frames_per_batch=128, workers=2, envs_per_worker=4,
                                    epochs=1, minibatch=64, critic_warmup=0, actor_lr=1e-4, eval_interval=2,
                                    eval_seconds=0.3, eval_random_starts=1, checkpoint_interval=1,
                                    out_dir=str(tmp_path), progress=False), **kw})


@pytest.mark.slow
def test_ray_actors_collect_the_process_workers_batches_and_receive_every_update(tmp_path, local_ray):
    """The ray backend (two Ray actors of a local Ray on 127.0.0.1) plays the process backend's episodes with its
    seeds: the first batch is the same bit for bit; after the learner's weights change and
    update_policy_weights_(), both backends' second batches are the same again and were acted with the new
    weights. The one entry that differs is TorchRL's own trajectory counter (a MultiSyncCollector numbers
    trajectories over all its workers and batches, the Ray collector stacks each actor's own count): it groups
    the same steps into the same trajectories."""
    pytest.importorskip("ray")
    batches = {}
    for backend in ("process", "ray"):
        config = _small_config(tmp_path / backend, backend=backend)
        torch.manual_seed(0)
        policy, _ = initial_networks(config)
        collector = _collector(config, make_actor(policy, config.noise), generation=0)
        try:
            batch_iter = iter(collector)
            first = next(batch_iter)
            with torch.no_grad():
                for p in policy.parameters():
                    p.add_(0.01 * torch.randn_like(p))  # the same change on both (seeded)
            collector.update_policy_weights_()
            second = next(batch_iter)
        finally:
            collector.shutdown()
        with torch.no_grad():  # who acted with which weights: the workers' mean action against the learner's
            lag, before = _policy_lag(second, policy), _policy_lag(second, initial_networks(config)[0])
        assert lag == 0.0 and before > 1e-2, (backend, lag, before)
        batches[backend] = (first, second)
    traj = ("collector", "traj_ids")
    for got, want in zip(batches["ray"], batches["process"], strict=True):
        assert got.shape == want.shape == (2, 4, 16)  # [workers, envs, steps]
        for key in want.keys(True, True):
            if key != traj:
                assert torch.equal(got[key], want[key]), key
        for worker in range(2):  # the same steps grouped into the same trajectories, in the same order
            assert torch.equal(torch.unique(got[traj][worker], return_inverse=True)[1],
                               torch.unique(want[traj][worker], return_inverse=True)[1])


@pytest.mark.slow
def test_a_ray_backend_run_logs_no_policy_lag_and_resumes_on_processes(tmp_path, local_ray):
    """Two PPO iterations with Ray actors as the workers: every batch acted with the learner's weights of its
    time (the actor moved in iteration 1 and iteration 2's batch shows it); the run resumes on the process
    backend (both play the same episodes with the same seeds and weights)."""
    pytest.importorskip("ray")
    finetune(_small_config(tmp_path, backend="ray"))
    with (tmp_path / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2]
    assert all(float(r["policy_lag"]) == 0.0 for r in rows[1:])
    assert float(rows[1]["drift_from_pretrained"]) < 1e-5 < 1e-3 < float(rows[2]["drift_from_pretrained"])
    finetune(_small_config(tmp_path, backend="process", iterations=3, resume=True))
    with (tmp_path / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3] and float(rows[3]["policy_lag"]) == 0.0
    assert json.loads((tmp_path / "card.json").read_text())["resumed"] == 1


def test_init_actor_and_critic_load_state_dict_files_into_the_networks_init_from_builds(tmp_path):
    actor, critic = initial_networks(FinetuneConfig(skill="backflip"))
    with torch.no_grad():
        actor.output.bias.add_(0.25)
        critic.output.bias.add_(1.0)
    torch.save(actor.state_dict(), tmp_path / "actor.pt")
    torch.save(critic.state_dict(), tmp_path / "critic.pt")
    config = FinetuneConfig(skill="backflip", init_actor=str(tmp_path / "actor.pt"),
                            init_critic=str(tmp_path / "critic.pt"))
    loaded_actor, loaded_critic = initial_networks(config)
    assert loaded_actor.weights_sha256() == actor.weights_sha256()
    assert torch.equal(loaded_critic.output.bias, critic.output.bias)
    assert not torch.equal(loaded_actor.output.bias, DeepMimicPolicy.from_skill("backflip").output.bias)
    with pytest.raises(ValueError, match="not a file"):
        FinetuneConfig(skill="backflip", init_actor=str(tmp_path / "missing.pt"))
    with pytest.raises(ValueError, match="does not fit the DeepMimicPolicy"):  # a critic's weights for the actor
        initial_networks(FinetuneConfig(skill="backflip", init_actor=str(tmp_path / "critic.pt")))


@pytest.mark.slow
def test_init_files_are_hashed_when_loaded_and_a_resume_needs_them_no_more(tmp_path):
    actor, _ = initial_networks(FinetuneConfig(skill="walk"))
    with torch.no_grad():
        actor.output.bias.add_(0.1)
    init = tmp_path / "actor.pt"
    torch.save(actor.state_dict(), init)
    loaded = sha256_of(init.read_bytes())
    run = tmp_path / "run"

    def config(**kw):
        return FinetuneConfig(**{**dict(skill="walk", init_actor=str(init), iterations=1, frames_per_batch=128,
                                        workers=1, envs_per_worker=4, epochs=1, minibatch=64, critic_warmup=1,
                                        eval_interval=1, eval_seconds=0.3, eval_random_starts=1,
                                        checkpoint_interval=1, out_dir=str(run), progress=False), **kw})

    finetune(config())
    # A run's checkpoint as init_actor / init_critic gives its last actor and critic, to continue in a new run.
    old = torch.load(run / "checkpoint.pt", weights_only=True)
    continued = initial_networks(FinetuneConfig(skill="walk", init_actor=str(run / "checkpoint.pt"),
                                                init_critic=str(run / "checkpoint.pt")))
    for network, entry in zip(continued, ("policy", "critic"), strict=True):
        assert all(torch.equal(value, old[entry][key]) for key, value in network.state_dict().items())
    assert not torch.equal(continued[1].output.bias, initial_networks(FinetuneConfig(skill="walk"))[1].output.bias)
    # ... and, as the weights of a fine-tuned expert, its last actor (to evaluate a run while it trains).
    other = {key: value + 1.0 if value.is_floating_point() else value for key, value in old["policy"].items()}
    torch.save({**old, "best_state": other}, tmp_path / "last_differs.pt")  # the best is not the last
    last = load_finetuned("walk", tmp_path / "last_differs.pt")
    assert all(torch.equal(value, old["policy"][key]) for key, value in last.state_dict().items())
    # A checkpoint written before the digest and the starting actor were kept resumes from the file.
    assert old["init_digests"] == {"init_actor_sha256": loaded}
    del old["init_digests"], old["pretrained"]
    save_checkpoint(run / "checkpoint.pt", old)
    finetune(config(iterations=2, resume=True))
    init.unlink()  # the file the run started from is gone: the checkpoint holds the weights and the digest
    finetune(config(iterations=3, resume=True))
    card = json.loads((run / "card.json").read_text())
    assert card["init_actor_sha256"] == loaded and "init_critic_sha256" not in card
    with (run / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    # Iterations 2 and 3 were collected by the actor that iteration 1 left, which (critic warm-up) is the init
    # file's: drift is measured from that actor after both resumes, not from the one init_from builds.
    assert float(rows[2]["drift_from_pretrained"]) < 1e-5  # rounding: the workers' forward is over fewer rows
    # Iteration 3's actor moved by one small update; from the unloaded actor it would be the bias shift away.
    shift = float((actor(torch.zeros(1, 197)) - DeepMimicPolicy.from_skill("walk")(torch.zeros(1, 197))).abs().max())
    assert 0.0 < float(rows[3]["drift_from_pretrained"]) < 0.5 * shift
    with pytest.raises(ValueError, match="not a file"):
        finetune(config(out_dir=str(tmp_path / "fresh")))


@pytest.mark.slow
def test_min_reward_ends_training_episodes_of_a_clip_without_fall_contacts(tmp_path):
    """Roll's fall contacts are off, so its training episodes end only at the time limit; with min_reward the
    residual tracker's lost rolls end them, counted as falls, and the card records the setting."""
    config = FinetuneConfig(skill="roll", init_from="residual:spinkick", iterations=1, frames_per_batch=256,
                            workers=1, envs_per_worker=4, epochs=1, critic_epochs=1, minibatch=64,
                            critic_warmup=1, eval_interval=1, eval_seconds=0.3, eval_random_starts=1,
                            exploration_rate=1.0, min_reward=0.1, out_dir=str(tmp_path), progress=False)
    finetune(config)
    with (tmp_path / "log.csv").open() as f:
        row = list(csv.DictReader(f))[1]
    assert int(row["falls"]) > 0  # 64 steps (2.1 s) per row: the open-loop tracker loses the roll sooner
    card = json.loads((tmp_path / "card.json").read_text())
    assert card["config"]["min_reward"] == 0.1 and "--min_reward 0.1" in card["command"]
    with pytest.raises(ValueError, match="min_reward"):
        dataclasses.replace(config, min_reward=1.0)


@pytest.mark.slow
def test_a_start_band_trains_on_its_starts_and_the_card_records_it(tmp_path):
    """Every training episode started in backflip's take-off band (share 1), from which DeepMimic's actor falls
    0.5-0.6 s later: each of the 4 rows falls at least twice in its 64 steps (2.1 s). The card records the band."""
    config = FinetuneConfig(skill="backflip", iterations=1, frames_per_batch=256, workers=1, envs_per_worker=4,
                            epochs=1, critic_epochs=1, minibatch=64, critic_warmup=1, eval_interval=1,
                            eval_seconds=0.3, eval_random_starts=1, start_band=(0.33, 0.39, 1.0),
                            out_dir=str(tmp_path), progress=False)
    finetune(config)
    with (tmp_path / "log.csv").open() as f:
        row = list(csv.DictReader(f))[1]
    assert int(row["falls"]) >= 8
    card = json.loads((tmp_path / "card.json").read_text())
    assert card["config"]["start_band"] == [0.33, 0.39, 1.0] and "--start_band 0.33,0.39,1.0" in card["command"]
    with pytest.raises(ValueError, match="start_band"):
        dataclasses.replace(config, start_band=(0.39, 0.33, 1.0))


@pytest.mark.slow
def test_select_from_keeps_a_later_actor_that_scores_below_the_starting_one(tmp_path):
    """An actor lr of 1e-2 wrecks walk's actor in one step, so its evaluation scores below the pre-trained
    actor's; with select_from 2 that iteration is still the one selected (the rule without it keeps iteration 0)."""
    config = FinetuneConfig(skill="walk", iterations=2, frames_per_batch=128, workers=1, envs_per_worker=4, epochs=1,
                            critic_epochs=1, minibatch=64, critic_warmup=1, actor_lr=1e-2, eval_interval=1,
                            eval_seconds=0.5, eval_random_starts=1, select_from=2, out_dir=str(tmp_path),
                            progress=False)
    result = finetune(config)
    assert result.evaluations[2]["score"] < result.evaluations[0]["score"]
    assert result.best_iteration == 2
    best = torch.load(result.best_weights, weights_only=True)
    last = torch.load(result.last_weights, weights_only=True)
    assert all(torch.equal(best[k], last[k]) for k in last)
    card = json.loads((tmp_path / "card.json").read_text())
    assert card["best_iteration"] == 2 and "--select_from 2" in card["command"]
    with pytest.raises(ValueError, match="select_from"):
        dataclasses.replace(config, select_from=3)
