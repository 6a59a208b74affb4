"""svae-collect: resumable, reproducible collection through TorchRL collectors."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from svae_torchrl.rl.collect import collect_skill
from svae_torchrl.rl.data import load_skill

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


@pytest.mark.slow
def test_cli_with_two_workers_matches_one_worker_and_writes_the_card(tmp_path):
    config = {**CONFIG, "root_assist": True, "noise_std": 0.0, "time_limit": 0.3, "seed": 1, "episodes": 3}
    collect_skill(tmp_path / "one", "jump", config)
    args = ["--skills", "jump", "--episodes", "3", "--time_limit", "0.3", "--root_assist", "--seed", "1"]
    out = subprocess.run([sys.executable, "-m", "svae_torchrl.rl.collect", "--out", str(tmp_path / "two"), *args,
                          "--workers", "2"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert "jump" in out.stdout and "collected 1 skill(s)" in out.stdout
    _assert_identical(_storage(tmp_path / "one", "jump"), _storage(tmp_path / "two", "jump"))
    card = json.loads((tmp_path / "one" / "card.json").read_text())["skills"]["jump"]
    assert card["root_assist"] and card["mean_root_assist_force_N"] > 10 and card["episodes"] == 3
    assert card["expert"] == "tracking" and card["falls"] == 0 and 0 < card["mean_reward"] <= 1
    from svae_torchrl.reproduce.demos import dataset_notes

    assert "jump: expert tracking with the labelled root-assist wrench (mean" in dataset_notes(tmp_path / "one",
                                                                                            ("jump",))[0]


def _old_path_dataset(skill: str, config: dict) -> TensorDict:
    """What collection stored before the batched env: one single TorchRL env (DMControlWrapper + DoubleToFloat +
    StepCounter) playing the episode ids in order under a Collector, the expert called unbatched."""
    from torchrl.collectors import Collector

    from svae_torchrl.rl.collect import FRAMES_PER_WORKER, _traj_lengths, episode_record
    from svae_torchrl.rl.envs import EXPERTS, expert_policy, make_env, skill_names

    env = make_env(skill, seed=config["seed"], rsi=config["rsi"], time_limit=config["time_limit"],
                   root_assist=config["root_assist"], episode_ids=list(range(config["episodes"])))
    policy = expert_policy(config["expert"], skill, noise_std=config["noise_std"], seed=config["seed"])
    collector = Collector(env, policy, frames_per_batch=FRAMES_PER_WORKER, total_frames=-1, trajs_per_batch=1,
                          traj_format="cat", auto_register_policy_transforms=False)
    episodes = {}
    for batch in collector:
        for traj in batch.split(_traj_lengths(batch)):
            episode = int(traj["episode_id"][0])
            if 0 <= episode < config["episodes"]:
                episodes[episode] = episode_record(traj, skill_id=skill_names().index(skill),
                                                   expert_id=EXPERTS.index(config["expert"]), seed=config["seed"])
        if len(episodes) == config["episodes"]:
            break
    collector.shutdown()
    return torch.cat([episodes[e] for e in range(config["episodes"])])


@pytest.mark.parametrize(("skill", "config", "num_envs"), [
    ("jump", {**CONFIG, "expert": "deepmimic", "noise_std": 0.2, "time_limit": 1.0, "episodes": 5}, 3),
    ("kick", {**CONFIG, "noise_std": 0.3, "time_limit": 1.0, "episodes": 3}, 2),
])
def test_the_batched_env_stores_the_single_env_dataset_bit_for_bit(tmp_path, skill, config, num_envs):
    """Collection now steps several humanoids as one batched env; the stored episodes are the ones the single
    env collected before (computed here, the old way), across falls and episodes of different lengths."""
    collect_skill(tmp_path / "batched", skill, config, num_envs=num_envs)
    stored, old = _storage(tmp_path / "batched", skill), _old_path_dataset(skill, config)
    _assert_identical(stored.select(*old.keys(True, True)), old)
    assert bool(stored["next", "terminated"].any()), "the settings should make falls"


@pytest.mark.slow
def test_ray_workers_store_the_dataset_one_process_stores(tmp_path, local_ray):
    """Two Ray actors (a local Ray on 127.0.0.1, dashboard and usage statistics off), each with its shard of the
    episode ids, store the dataset this process stores; Ray's processes and files are gone afterwards."""
    pytest.importorskip("ray")
    from svae_torchrl.rl.ray_backend import ray_init_config

    config = {**CONFIG, "noise_std": 0.3, "time_limit": 0.6, "episodes": 5}
    collect_skill(tmp_path / "ray", "kick", config, workers=2, num_envs=2, backend="ray",
                  ray_init=ray_init_config(num_cpus=2, temp_dir=str(local_ray)))
    collect_skill(tmp_path / "local", "kick", config, num_envs=3)
    _assert_identical(_storage(tmp_path / "ray", "kick"), _storage(tmp_path / "local", "kick"))


def test_executed_noise_with_the_clean_expert_action_stored(tmp_path):
    """--stored_action expert: the env executes the noisy action (the states are those of the default, noisy-action
    dataset, and not the noise-free one's) while the dataset stores the expert's clean action at each stored state,
    exactly (the expert runs row by row)."""
    from mjhumanoid.experts import DeepMimicPolicy

    config = {**CONFIG, "expert": "deepmimic", "noise_std": 0.2, "time_limit": 0.5, "episodes": 2}
    card = collect_skill(tmp_path / "clean", "jump", {**config, "stored_action": "expert"}, num_envs=2)
    collect_skill(tmp_path / "noisy", "jump", config, num_envs=2)
    collect_skill(tmp_path / "none", "jump", {**config, "noise_std": 0.0}, num_envs=2)
    clean, noisy, none = (_storage(tmp_path / name, "jump") for name in ("clean", "noisy", "none"))
    assert torch.equal(clean["state"], noisy["state"]) and torch.equal(clean["next", "state"], noisy["next", "state"])
    assert not torch.equal(clean["state"], none["state"])
    actor = DeepMimicPolicy.from_skill("jump")
    with torch.no_grad():
        expert = torch.stack([actor(state) for state in clean["state"]])
    assert torch.equal(clean["action"], expert)
    assert (noisy["action"] - expert).abs().max() > 0.1  # the default stores the executed, noisy action
    assert card["stored_action"] == "expert" and card["noise_std"] == 0.2
    noisy_card = json.loads((tmp_path / "noisy" / "card.json").read_text())["skills"]["jump"]
    assert noisy_card["stored_action"] == "executed"
    with pytest.raises(ValueError, match="use another --out"):
        collect_skill(tmp_path / "noisy", "jump", {**config, "stored_action": "expert"})
    with pytest.raises(ValueError, match="stored_action"):
        collect_skill(tmp_path / "bad", "jump", {**config, "stored_action": "both"})


def test_cli_stores_the_tracker_clean_action_and_reads_cards_from_before_the_setting(tmp_path, capsys):
    from mjhumanoid.experts import TrackingExpert
    from svae_torchrl.rl.collect import main

    main(["--out", str(tmp_path), "--skills", "kick", "--episodes", "1", "--time_limit", "0.2", "--noise_std", "0.1",
          "--stored_action", "expert", "--seed", "2"])
    data = _storage(tmp_path, "kick")
    assert torch.equal(data["action"], TrackingExpert("kick")(data["clip_time"]))
    card_path = tmp_path / "card.json"
    card = json.loads(card_path.read_text())
    assert card["skills"]["kick"]["stored_action"] == "expert"
    # A card written before the setting existed stored the executed action, and is read as such.
    del card["skills"]["kick"]["stored_action"]
    card_path.write_text(json.dumps(card))
    config = {**CONFIG, "noise_std": 0.1, "time_limit": 0.2, "seed": 2, "episodes": 1}
    assert collect_skill(tmp_path, "kick", config)["noise_std"] == 0.1  # reused: same settings
    with pytest.raises(ValueError, match="use another --out"):
        collect_skill(tmp_path, "kick", {**config, "stored_action": "expert"})


def test_end_with_clip_ends_kick_episodes_where_the_clip_ends(tmp_path):
    config = {**CONFIG, "root_assist": True, "noise_std": 0.0, "time_limit": 3.0, "episodes": 3}
    past = collect_skill(tmp_path / "past", "kick", config)
    ended = collect_skill(tmp_path / "ended", "kick", {**config, "end_with_clip": True})
    assert past["lengths"] == [90, 90, 90] and past["end_with_clip"] is False  # held up, they run 3 s past the clip
    assert ended["end_with_clip"] is True and all(0 < n <= 46 for n in ended["lengths"])  # 1.53 s clip, RSI starts
    data, _ = load_skill(tmp_path / "ended", "kick")
    assert float(data["clip_time"].max()) <= 1.53 + 1 / 30


def test_the_card_names_the_expert_weights_and_other_weights_are_refused(tmp_path, monkeypatch):
    """A dataset is the record of the weights that acted: the card holds their digest, a card naming other weights
    than those that would act now is refused (a re-shipped expert), a card from before the digest is reused with
    the report saying its weights were not recorded, and --verify_weights names them by replaying every episode."""
    from mjhumanoid.experts import DeepMimicPolicy
    from svae_torchrl.reproduce.demos import dataset_notes
    from svae_torchrl.rl.collect import main, verify_expert_weights
    from svae_torchrl.rl.data import WEIGHTS_DIGEST

    config = {**CONFIG, "expert": "deepmimic", "noise_std": 0.0, "time_limit": 0.2, "episodes": 2}
    entry = collect_skill(tmp_path, "jump", config)
    digest = DeepMimicPolicy.from_skill("jump").weights_sha256()
    assert entry[WEIGHTS_DIGEST] == digest
    assert f"weights sha256 {digest[:12]}" in dataset_notes(tmp_path, ("jump",))[0]
    card_path = tmp_path / "card.json"
    card = json.loads(card_path.read_text())
    card["skills"]["jump"][WEIGHTS_DIGEST] = "0" * 64
    card_path.write_text(json.dumps(card))
    with pytest.raises(ValueError, match=re.escape(f"weights {'0' * 64}, not by those acting now ({digest})")):
        collect_skill(tmp_path, "jump", config)
    del card["skills"]["jump"][WEIGHTS_DIGEST]
    card_path.write_text(json.dumps(card))
    assert collect_skill(tmp_path, "jump", config)["num_steps"] == entry["num_steps"]
    assert "weights not recorded" in dataset_notes(tmp_path, ("jump",))[0]

    # --verify_weights: every episode replays bit for bit with the weights acting now, so their digest is recorded
    main(["--out", str(tmp_path), "--skills", "jump", "--verify_weights"])
    assert json.loads(card_path.read_text())["skills"]["jump"][WEIGHTS_DIGEST] == digest
    with pytest.raises(SystemExit, match="give only --out and --skills"):
        main(["--out", str(tmp_path), "--verify_weights", "--seed", "4"])  # the card's settings are replayed
    tracked = tmp_path / "tracked"
    collect_skill(tracked, "kick", {**config, "expert": "tracking"})
    untimed = json.loads((tracked / "card.json").read_text())
    del untimed["skills"]["kick"][WEIGHTS_DIGEST]
    (tracked / "card.json").write_text(json.dumps(untimed))
    main(["--out", str(tracked), "--verify_weights"])
    assert json.loads((tracked / "card.json").read_text())["skills"]["kick"][WEIGHTS_DIGEST] is None  # no weights

    card_path.write_text(json.dumps(card))  # the card from before the digest, again
    pretrained = DeepMimicPolicy.from_skill.__func__

    def retrained(cls, skill):  # other weights: one output bias moved by 1e-3
        actor = pretrained(cls, skill)
        with torch.no_grad():
            actor.output.bias[0] += 1e-3
        return actor

    monkeypatch.setattr(DeepMimicPolicy, "from_skill", classmethod(retrained))
    with pytest.raises(ValueError, match="episode 0 replayed by the deepmimic expert that acts now .* differs"):
        verify_expert_weights(tmp_path, "jump")
    assert WEIGHTS_DIGEST not in json.loads(card_path.read_text())["skills"]["jump"]
    assert not (tmp_path / ".partial").exists()  # the replay's scratch is gone


def test_a_partial_collection_by_other_weights_is_refused_and_the_trackers_resumes(tmp_path):
    """Episodes saved before the card recorded weights: the tracker's (no weights) resume; a network expert's
    partial naming other weights is refused with what to do."""
    from svae_torchrl.rl.data import WEIGHTS_DIGEST

    def interrupt(episode: int) -> None:
        raise KeyboardInterrupt

    for skill, expert, recorded in (("kick", "tracking", None), ("jump", "deepmimic", "0" * 64)):
        config = {**CONFIG, "expert": expert, "noise_std": 0.0, "time_limit": 0.2, "episodes": 2}
        with pytest.raises(KeyboardInterrupt):
            collect_skill(tmp_path, skill, config, on_episode=interrupt)
        settings = tmp_path / ".partial" / skill / "config.json"
        saved = json.loads(settings.read_text())
        if recorded is None:
            del saved[WEIGHTS_DIGEST]  # written before partial collections recorded the digest
        else:
            saved[WEIGHTS_DIGEST] = recorded
        settings.write_text(json.dumps(saved))
        if recorded is None:
            assert collect_skill(tmp_path, skill, config)["lengths"] == [6, 6]
        else:
            with pytest.raises(ValueError, match=f"collected by deepmimic weights {recorded}, not by those acting "
                                                 "now .*; delete .* to start over"):
                collect_skill(tmp_path, skill, config)
