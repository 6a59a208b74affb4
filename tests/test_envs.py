"""The TorchRL envs over mjhumanoid (single and batched): specs, dtypes, per-episode seeding, partial resets, expert
policies."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mjhumanoid.experts import SKILLS, DeepMimicPolicy, finetuned_skills
from mjhumanoid.experts.zoo import load_finetuned
from svae_torchrl import keys
from svae_torchrl.rl.envs import (
    ActionNoise,
    RowByRow,
    action_noise_scale,
    episode_seed,
    expert_policy,
    make_batched_env,
    make_env,
    skill_names,
)


@pytest.mark.parametrize("root_assist", [False, True])
def test_env_specs_pass_torchrl_checks(root_assist):
    env = make_env("spinkick", seed=0, time_limit=0.3, root_assist=root_assist)
    check_env_specs(env)
    td = env.rollout(5, expert_policy("tracking", "spinkick"))
    assert td[keys.STATE].shape == (5, 197) and td[keys.STATE].dtype == torch.float32
    assert td[keys.ACTION].shape == (5, 36) and td[keys.ACTION].dtype == torch.float32
    assert td[keys.NEXT_STATE].dtype == torch.float32
    assert (td[keys.NEXT, keys.ROOT_ASSIST].abs().sum() > 0) == root_assist


def test_episode_depends_only_on_its_id():
    """Episode 3 starts from the same RSI state whether it is played first or fourth."""
    alone = make_env("walk", seed=7, episode_ids=[3]).reset()
    env = make_env("walk", seed=7, episode_ids=[0, 1, 2, 3])
    starts = [env.reset() for _ in range(4)]
    assert [int(s[keys.EPISODE_ID]) for s in starts] == [0, 1, 2, 3]
    torch.testing.assert_close(starts[3][keys.STATE], alone[keys.STATE], rtol=0, atol=0)
    assert not torch.equal(starts[0][keys.CLIP_TIME], starts[1][keys.CLIP_TIME])  # RSI varies the start
    assert int(env.reset()[keys.EPISODE_ID]) == -1  # past the schedule: a surplus episode
    assert episode_seed(7, "walk", 3) != episode_seed(7, "jump", 3)


def test_action_noise_is_reproducible_per_episode_and_step():
    env = make_env("kick", seed=0, episode_ids=[0], time_limit=0.2)
    clean = env.rollout(4, expert_policy("tracking", "kick"))
    env = make_env("kick", seed=0, episode_ids=[0], time_limit=0.2)
    noisy = env.rollout(4, expert_policy("tracking", "kick", noise_std=0.1, seed=5))
    again = noisy.exclude(keys.ACTION, keys.NEXT).clone()
    expert_policy("tracking", "kick", noise_std=0.1, seed=5)(again)
    torch.testing.assert_close(again[keys.ACTION], noisy[keys.ACTION], rtol=0, atol=0)
    assert torch.equal(clean[0][keys.STATE], noisy[0][keys.STATE])
    assert 0.05 < (noisy[keys.ACTION] - clean[keys.ACTION])[0].std() < 0.2


def test_a_norm_noise_is_deepmimics_exploration_noise_per_entry():
    """With scale "a_norm" each entry's noise is the same draw times that entry's std in DeepMimic's action
    normaliser, the one every shipped policy (pre-trained or fine-tuned) carries, so noise_std 0.05 is DeepMimic's
    exploration noise (DeepMimicPolicy.exploration_std)."""
    a_norm = action_noise_scale("a_norm")
    shipped = [*map(DeepMimicPolicy.from_skill, SKILLS), *map(load_finetuned, finetuned_skills())]
    for policy in shipped:
        assert torch.equal(policy.action_std, a_norm)
    torch.testing.assert_close(0.05 * a_norm, DeepMimicPolicy.from_skill("walk").exploration_std)
    assert torch.equal(action_noise_scale("action"), torch.ones(36)) and a_norm.max() > 10 * a_norm.min()
    action, episode, step = torch.zeros(3, 36), torch.tensor([[0], [1], [1]]), torch.tensor([[0], [0], [1]])
    plain = ActionNoise(0.05, seed=2)(action, episode, step)
    scaled = ActionNoise(0.05, seed=2, scale=a_norm)(action, episode, step)
    torch.testing.assert_close(scaled, plain * a_norm)
    assert len(set(plain[:, 0].tolist())) == 3  # another episode or step draws anew
    with pytest.raises(ValueError, match="unknown noise scale"):
        action_noise_scale("radians")


def test_bad_arguments_are_refused():
    assert "spinkick" in skill_names()
    with pytest.raises(KeyError, match="unknown skill"):
        make_env("moonwalk", seed=0)
    with pytest.raises(ValueError, match="no DeepMimic policy"):
        expert_policy("deepmimic", "kick")
    untrained = next(s for s in skill_names() if s not in finetuned_skills())
    with pytest.raises(ValueError, match="no fine-tuned policy"):
        expert_policy("deepmimic_finetuned", untrained)
    with pytest.raises(ValueError, match="unknown expert"):
        expert_policy("oracle", "walk")


def test_finetuned_walk_expert_acts_with_the_shipped_weights():
    env = make_env("walk", seed=0, rsi=False)
    td = env.reset()
    tuned, original = expert_policy("deepmimic_finetuned", "walk"), expert_policy("deepmimic", "walk")
    a, b = tuned(td.clone())[keys.ACTION], original(td.clone())[keys.ACTION]
    with torch.no_grad():
        want = load_finetuned("walk")(td[keys.STATE])
    torch.testing.assert_close(a, want)
    assert not torch.allclose(a, b)  # the fine-tune moved the actor


@pytest.mark.parametrize("root_assist", [False, True])
def test_batched_env_specs_pass_torchrl_checks(root_assist):
    env = make_batched_env("spinkick", 3, seed=0, time_limit=0.3, root_assist=root_assist)
    check_env_specs(env)
    td = env.rollout(5, expert_policy("tracking", "spinkick"))
    assert td.batch_size == (3, 5) and td[keys.STATE].dtype == torch.float32
    assert td[keys.NEXT, keys.STEP_COUNT][:, -1].tolist() == [[5]] * 3
    assert (td[keys.NEXT, keys.ROOT_ASSIST].abs().sum() > 0) == root_assist


def test_batched_rows_play_the_single_env_episodes_and_honour_the_reset_mask():
    """Every row's episode is the single env's episode of the same id, value for value; a partial reset
    restarts only the masked rows, each with the next id of the shared schedule."""
    env = make_batched_env("walk", 2, seed=7, time_limit=0.2, episode_ids=[0, 1, 2])
    policy = expert_policy("tracking", "walk", noise_std=0.1, seed=1)
    first = env.rollout(6, policy, break_when_any_done=False, auto_reset=False, tensordict=env.reset())
    for row in range(2):
        single = make_env("walk", seed=7, time_limit=0.2, episode_ids=[row]).rollout(6, policy)
        for key in single.keys(True, True):
            assert torch.equal(first[row][key], single[key]), (row, key)
    td = first[:, -1][keys.NEXT].clone()
    td["_reset"] = torch.tensor([[False], [True]])
    after = env.reset(td)
    assert after[keys.EPISODE_ID].reshape(-1).tolist() == [0, 2]
    assert torch.equal(after[keys.STATE][0], first[0, -1][keys.NEXT, keys.STATE])
    assert after[keys.STEP_COUNT].reshape(-1).tolist() == [6, 0]
    restarted = make_env("walk", seed=7, time_limit=0.2, episode_ids=[2]).reset()
    assert torch.equal(after[keys.STATE][1], restarted[keys.STATE])



def test_a_start_band_starts_its_share_of_episodes_in_the_band_and_leaves_the_rest_to_rsi():
    """Backflip's take-off band at share 0.5: about half of 200 episodes start at phases in [0.33, 0.39], on the
    clip's state there; the others start where the env without the band starts the same episode ids. The draws
    are the episodes' own: the same ids, the same starts."""
    def starts(band):
        env = make_batched_env("backflip", 8, seed=3, time_limit=0.2, start_band=band)
        out = []
        for _ in range(25):
            out.append(env.reset()[keys.CLIP_TIME].reshape(-1).double())
        return torch.cat(out), env.vector_env.envs[0].task.clip.cycle_time

    banded, cycle = starts((0.33, 0.39, 0.5))
    plain, _ = starts(None)
    in_band = (banded >= 0.33 * cycle - 1e-6) & (banded <= 0.39 * cycle + 1e-6)
    moved = (banded - plain).abs() > 1e-6
    assert 70 <= int(in_band.sum()) <= 130  # share 0.5 of 200 (binomial sd 7), RSI alone puts 6% there
    assert bool(in_band[moved].all()) and torch.equal(banded[~moved], plain[~moved])
    assert torch.equal(banded, starts((0.33, 0.39, 0.5))[0])
    env = make_batched_env("backflip", 1, seed=3, time_limit=0.2, start_band=(0.33, 0.39, 1.0))
    state = env.reset()[keys.STATE].reshape(-1).numpy()
    vec = env.vector_env
    start = float(vec.start_time[0])
    assert 0.33 * cycle <= start <= 0.39 * cycle
    phase_entry = float(state[0])  # the state's first entry is the phase, DeepMimic's
    assert phase_entry == pytest.approx(start / cycle, abs=1e-6)
    for bad in ((0.4, 0.3, 0.5), (0.3, 0.4, 0.0), (0.3, 0.4)):
        with pytest.raises(ValueError, match="start_band"):
            make_batched_env("backflip", 1, seed=3, start_band=bad)

def test_row_by_row_gives_each_row_the_unbatched_result():
    policy = DeepMimicPolicy.from_skill("jump")
    states = torch.randn(5, 197)
    with torch.no_grad():
        rows = RowByRow(policy)(states)
        assert all(torch.equal(rows[i], policy(states[i])) for i in range(5))
