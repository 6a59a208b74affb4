"""Evaluation on real 197-D demonstrations: clip-tracking rollouts in mjhumanoid (spin kick, kick, spin, jump)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import mjhumanoid
from svae_torchrl import keys
from svae_torchrl.cvae.batches import (
    CompositionBatches,
    EpisodeWindows,
    SkillSplit,
    cut_before_fall,
    ends_in_fall,
    split_episodes,
    tracking_episodes,
)
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.evaluate import (
    POSE_DIM,
    EvalSet,
    _other_episode,
    _start_at_phase,
    additivity,
    encode,
    eval_variance,
    evaluate,
    generation_score,
    policy_in_physics,
    rollout_errors,
    rollout_mse,
    skill_embedding,
)
from svae_torchrl.cvae.normalizer import DEFAULT_MIN_STD
from svae_torchrl.cvae.training import build_loss, fit_normalizer

SKILLS = ("spinkick", "kick", "spin", "jump")
CONFIG = TrainConfig(latent_dim=4, encoder_hidden=16, attention_size=16, wavenet_channels=32,
                     wavenet_dilations=(1, 2, 4), policy_hidden=(64,), complex_window=8, subskill_window=8,
                     batch_size=8, lr=3e-3, reconstruct=("complex",))


@pytest.fixture(scope="module")
def episodes() -> dict[str, list]:
    return {name: tracking_episodes(name, skill_id=i, num_episodes=2, max_steps=24, seed=i)
            for i, name in enumerate(SKILLS)}


@pytest.fixture(scope="module")
def eval_set(episodes) -> EvalSet:
    return EvalSet.from_episodes(episodes["spinkick"], [episodes[s] for s in SKILLS[1:]], complex_window=8,
                                 subskill_window=8, wrong_subskill_episodes=[episodes["jump"]], clip="spinkick")


def narrow(episode, width: int):
    """The episode with only the first ``width`` state and action entries (a wrongly shaped demo)."""
    return episode.apply(lambda x: x[..., :width] if x.ndim > 1 else x)


def fresh_loss():
    torch.manual_seed(0)
    return build_loss(CONFIG, 197, 36)


def test_tracking_episodes_are_real_deepmimic_rollouts(episodes):
    episode = episodes["spinkick"][0]
    assert episode[keys.STATE].shape[-1] == 197 and episode[keys.ACTION].shape[-1] == 36
    torch.testing.assert_close(episode[keys.NEXT_STATE][:-1], episode[keys.STATE][1:])
    phase = episode[keys.STATE][:, 0]
    assert ((phase >= 0) & (phase <= 1)).all() and (phase.diff().abs() > 0).any()
    assert episodes["spinkick"][0][keys.STATE][0, 0] != episodes["spinkick"][1][keys.STATE][0, 0]  # RSI, seeded
    again = tracking_episodes("spinkick", skill_id=0, num_episodes=1, max_steps=24, seed=0)[0]
    torch.testing.assert_close(again[keys.STATE], episode[keys.STATE])


def train_steps(loss, episodes, steps: int) -> None:
    sources = [EpisodeWindows(episodes[s], 8, skill=s, seed=i) for i, s in enumerate(SKILLS)]
    batches = CompositionBatches(sources[0], sources[1:])
    optimiser = torch.optim.Adam(loss.parameters(), lr=CONFIG.lr)
    for _ in range(steps):
        out = loss(batches.sample(CONFIG.batch_size))
        optimiser.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        optimiser.step()


def test_generation_mse_is_the_cached_rollout_error_in_raw_and_normalised_units(eval_set):
    loss = fresh_loss()
    windows = eval_set.complex
    assert windows.batch_size == (6, 8)  # 2 episodes of 24 steps: 3 non-overlapping 8-step windows each
    z = encode(loss, windows)
    rollout = loss.state_decoder_network.module.rollout(windows[keys.STATE][:, 0], z, 8)  # horizon = window
    expected = (rollout[:, 1:] - windows[keys.NEXT_STATE]).pow(2)
    torch.testing.assert_close(rollout_mse(loss, windows, z).mean(), expected.mean().detach())
    result = evaluate(loss, eval_set)
    assert result["generation_mse"] == pytest.approx(expected.mean().item())
    std = windows[keys.STATE].reshape(-1, 197).std(0, correction=0).clamp_min(DEFAULT_MIN_STD)
    assert result["generation_mse_normalized"] == pytest.approx((expected / std.pow(2)).mean().item(), rel=1e-5)


def test_a_zero_shot_run_is_selected_without_reading_the_complex_skill(eval_set):
    """on_subskills: each subskill's own-z generation over its windows' variance, averaged; the complex
    windows (here poisoned with NaN) are never read, as a run trained without them must be selected without
    them too."""
    loss = fresh_loss()
    poisoned = dataclasses.replace(eval_set, complex=eval_set.complex.apply(lambda x: torch.full_like(x, float("nan"))
                                                                             if x.is_floating_point() else x))
    per_subskill = []
    for windows in eval_set.subskills:
        std = windows[keys.STATE].reshape(-1, 197).std(0, correction=0).clamp_min(DEFAULT_MIN_STD)
        per_subskill.append((rollout_errors(loss, windows, encode(loss, windows)) / std.pow(2)).mean().item())
    assert generation_score(loss, poisoned, on_subskills=True) == pytest.approx(sum(per_subskill) / 3, rel=1e-5)
    assert generation_score(loss, eval_set) == pytest.approx(evaluate(loss, eval_set)["generation_mse_normalized"])
    with pytest.raises(ValueError, match="NaN"):  # the complex path does read them
        generation_score(loss, poisoned)


def test_the_state_normaliser_lowers_the_raw_generation_mse_of_a_short_run(episodes, eval_set):
    """60 steps each from the same initial weights, with the normaliser fitted to the demos and without, the
    decoder trained teacher-forced (eq. 1 alone): raw 197-D states (velocities up to ~10) train slowly
    (measured 11.4 -> 9.8); normalised, 12.7 -> 8.4. (With the free-running term, which trains the rollout
    itself, both reach about 2 in 60 steps.)"""
    after = {}
    teacher_forced = {"rollout_weight": 0.0, "normalize_deltas": False, "valid_states": False}
    for normalize in (False, True):
        config = dataclasses.replace(CONFIG, normalize_states=normalize, **teacher_forced)
        sources = [EpisodeWindows(episodes[s], 8, skill=s) for s in SKILLS]
        torch.manual_seed(0)
        loss = build_loss(config, 197, 36, fit_normalizer(config, CompositionBatches(sources[0], sources[1:])))
        before = evaluate(loss, eval_set)
        train_steps(loss, episodes, 60)
        after[normalize] = evaluate(loss, eval_set)
        assert after[normalize]["generation_mse"] < 0.95 * before["generation_mse"], (normalize, before, after)
    assert after[True]["generation_mse"] < 0.9 * after[False]["generation_mse"], after


def test_composition_decodes_the_sum_of_subskill_embeddings(eval_set):
    loss = fresh_loss()
    total = sum(skill_embedding(loss, w) for w in eval_set.subskills)
    expected = rollout_mse(loss, eval_set.complex, total.expand(len(eval_set.complex), -1)).mean()
    result = evaluate(loss, eval_set)
    assert result["composition_mse"] == pytest.approx(float(expected))
    assert result["composition_mse"] != pytest.approx(result["generation_mse"])
    own = encode(loss, eval_set.complex).mean(0)
    assert result["additivity_error"] == pytest.approx(float((own - total).norm()), rel=1e-5)


def test_additivity_is_zero_when_additive_and_normalised_to_one_at_worst():
    z = torch.tensor([1.0, -2.0, 0.5])
    assert additivity(z, [0.25 * z, 0.75 * z]) == {"additivity_error": 0.0, "additivity_relative": 0.0}
    opposite = additivity(z, [-z])
    assert opposite["additivity_relative"] == pytest.approx(1.0)
    assert opposite["additivity_error"] == pytest.approx(2 * float(z.norm()))
    assert additivity(z, [z, z])["additivity_relative"] == pytest.approx(1 / 3)


def test_physics_rollout_starts_at_the_demo_phase_and_is_deterministic(eval_set):
    demo = eval_set.physics_demo
    env = mjhumanoid.load("spinkick", task_kwargs={"random": 0, "rsi": False})
    phase = float(demo[keys.STATE][0, 0])
    state = _start_at_phase(env, phase)
    env.close()
    assert state[0] == pytest.approx(phase, abs=1e-6)
    loss = fresh_loss()
    z = encode(loss, eval_set.complex[:1])[0]
    first, second = (policy_in_physics(loss, demo, "spinkick", z, seed=3) for _ in range(2))
    assert first == second
    assert 0 < first["physics_time_up"] <= demo.batch_size[0] / 30 + 1e-9
    assert 0 <= first["physics_mean_reward"] <= 1 and first["physics_state_mse"] > 0


def test_evaluation_leaves_the_global_generator_and_training_mode_alone(eval_set):
    loss = fresh_loss()
    rng = torch.get_rng_state()
    result = evaluate(loss, eval_set)
    assert torch.equal(rng, torch.get_rng_state()) and loss.training
    scored = ("generation", "z_shuffled", "z_zero", "composition", "composition_wrong", "hold_still",
              "dataset_mean")
    assert set(result) == {f"{n}_mse{k}" for n in scored for k in ("", "_normalized", "_pose_normalized")} | {
        "additivity_error", "additivity_relative", "physics_time_up", "physics_mean_reward", "physics_state_mse",
        "z_shuffled_other_episode", "eval_episodes"}


def test_bad_inputs_fail_clearly(episodes):
    loss = fresh_loss()
    with pytest.raises(ValueError, match="needs DeepMimic's 197-D states"):
        policy_in_physics(loss, narrow(episodes["kick"][0], 5), "kick", torch.zeros(4))
    with pytest.raises(ValueError, match="no complex-skill episodes"):
        EvalSet.from_episodes([], [episodes["kick"]], complex_window=4, subskill_window=4)
    with pytest.raises(ValueError, match="no complex-skill episode has 100 steps"):
        EvalSet.from_episodes(episodes["spinkick"], [episodes["kick"]], complex_window=100, subskill_window=4)
    with pytest.raises(ValueError, match="fewer than a window"):
        EpisodeWindows(episodes["kick"], 1000, skill="kick")
    with pytest.raises(ValueError, match="disagree"):
        CompositionBatches(EpisodeWindows(episodes["kick"], 4, skill="kick"),
                           [EpisodeWindows([narrow(e, 3) for e in episodes["spin"]], 4, skill="spin")])


def test_baselines_and_z_sensitivity_are_scored_on_the_same_windows(eval_set):
    """Hold-still repeats s_1; dataset-mean predicts the given mean; shuffled z is another episode's encoding."""
    windows = eval_set.complex
    variance = eval_variance(eval_set)
    hold = (windows[keys.STATE][:, :1] - windows[keys.NEXT_STATE]).pow(2)
    result = evaluate(fresh_loss(), eval_set, physics=False)
    assert result["hold_still_mse"] == pytest.approx(hold.mean().item())
    assert result["hold_still_mse_normalized"] == pytest.approx((hold / variance).mean().item(), rel=1e-5)
    pose = (hold / variance)[..., :POSE_DIM].mean().item()
    assert result["hold_still_mse_pose_normalized"] == pytest.approx(pose, rel=1e-5)
    mean = torch.zeros(197)
    zero_mean = evaluate(fresh_loss(), dataclasses.replace(eval_set, mean_state=mean), physics=False)
    assert zero_mean["dataset_mean_mse"] == pytest.approx(windows[keys.NEXT_STATE].pow(2).mean().item())
    loss = fresh_loss()
    own = encode(loss, windows)
    other = _other_episode(eval_set.complex_episode)
    assert (eval_set.complex_episode[other] != eval_set.complex_episode).all()
    assert result["z_shuffled_other_episode"] == 1.0
    assert _other_episode(torch.tensor([0, 0, 1])).tolist() == [2, 2, 0]
    assert _other_episode(torch.zeros(4, dtype=torch.long)) is None  # one episode: no shuffled z at all
    expected = rollout_errors(loss, windows, own[other])
    assert result["z_shuffled_mse"] == pytest.approx(expected.mean().item())
    assert result["z_zero_mse"] == pytest.approx(rollout_errors(loss, windows, torch.zeros_like(own)).mean().item())
    assert result["composition_wrong_mse"] != pytest.approx(result["composition_mse"])


def test_windows_of_one_episode_make_no_z_test(episodes):
    """Shuffled z never comes from the window's own episode: with one episode there is none, and it says so."""
    one = EvalSet.from_episodes(episodes["spinkick"][:1], [episodes[s] for s in SKILLS[1:]], complex_window=8,
                                subskill_window=8)
    assert len(one.complex) > 1
    result = evaluate(fresh_loss(), one, physics=False)
    assert not any(k.startswith("z_shuffled_mse") for k in result)
    assert result["z_shuffled_other_episode"] == 0.0 and result["eval_episodes"] == 1.0
    assert "z_zero_mse_normalized" in result


def test_episode_splits_are_disjoint_deterministic_and_hold_out_a_fifth():
    for n in (3, 5, 8, 32):
        split = split_episodes(n, test_fraction=0.2, validation_fraction=0.2, seed=0)
        ids = [i for part in split.values() for i in part]
        assert sorted(ids) == list(range(n)) and len(split["test"]) >= 0.2 * n and split["train"]
        assert split == split_episodes(n, test_fraction=0.2, validation_fraction=0.2, seed=0)
    assert split != split_episodes(32, test_fraction=0.2, validation_fraction=0.2, seed=1)
    assert split_episodes(2, test_fraction=0.2, validation_fraction=0.2, seed=0)["test"] == [0, 1]


def test_falls_are_cut_and_too_short_episodes_dropped(episodes):
    episode = episodes["spinkick"][0].clone()
    standing = cut_before_fall(episode, 5)
    assert standing.batch_size[0] == 24  # no terminated flag: not a fall
    episode.set(("next", "terminated"), torch.zeros(24, 1, dtype=torch.bool))
    episode[("next", "terminated")][-1] = True
    assert ends_in_fall(episode) and cut_before_fall(episode, 5).batch_size[0] == 19
    split = SkillSplit.from_episodes("spinkick", [episode, *episodes["spinkick"], episode.clone()], window=20,
                                     test_fraction=0.25, validation_fraction=0.25, seed=0, fall_margin=5)
    # Two of the four fit a window: too few to hold one out, and the split says so.
    assert split.falls == 2 and sum(split.dropped.values()) == 2 and not split.held_out
    # The episodes a window fits are split first: every split gets one, whichever seed.
    standing = episodes["spinkick"] * 2
    for seed in range(8):
        split = SkillSplit.from_episodes("spinkick", [episode, *standing, episode.clone()], window=20,
                                         test_fraction=0.25, validation_fraction=0.25, seed=seed, fall_margin=5)
        assert split.held_out and all(len(getattr(split, name)) >= 1 for name in ("train", "validation", "test"))
        assert sorted(i for ids in split.ids.values() for i in ids) == list(range(2 + len(standing)))
