"""DemoWindows on a real collected dataset: windows of consecutive steps that never cross an episode."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from svae_torchrl import keys
from svae_torchrl.rl.collect import collect_skill
from svae_torchrl.rl.data import DemoWindows
from svae_torchrl.rl.envs import skill_names

ROOT = Path(__file__).resolve().parents[1]

WINDOW = 12


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Unassisted tracking: the character falls after 0.5-1.5 s, so episodes are short and of varied length."""
    root = tmp_path_factory.mktemp("demos")
    config = {"expert": "tracking", "root_assist": False, "noise_std": 0.0, "rsi": True, "time_limit": 2.0,
              "seed": 0, "episodes": 6}
    collect_skill(root, "spin", config)
    return root


def test_windows_never_cross_episodes(dataset):
    demos = DemoWindows(dataset, "spin", WINDOW, seed=1)
    lengths = demos.card["lengths"]
    assert len(set(lengths)) > 1 and min(lengths) < 60  # falls: short episodes of varied length
    batch = demos.sample(64)
    assert batch.batch_size == (64, WINDOW)
    assert batch[keys.STATE].shape == (64, WINDOW, 197) and batch[keys.STATE].dtype == torch.float32
    assert batch[keys.ACTION].shape == (64, WINDOW, 36) and batch[keys.NEXT_STATE].dtype == torch.float32
    assert batch[keys.SKILL_ID].dtype == torch.int64
    assert (batch[keys.SKILL_ID] == skill_names().index("spin")).all()
    episode = batch[keys.EPISODE_ID]
    assert (episode == episode[:, :1]).all()
    step = batch[keys.STEP_COUNT][..., 0]
    assert (step[:, 1:] - step[:, :-1] == 1).all()
    torch.testing.assert_close(batch[keys.NEXT_STATE][:, :-1], batch[keys.STATE][:, 1:], rtol=0, atol=0)
    assert len(torch.unique(episode[:, 0])) > 2  # windows come from several episodes


def test_sampling_is_seeded_and_episodes_are_whole(dataset):
    a = DemoWindows(dataset, "spin", WINDOW, seed=5)
    b = DemoWindows(dataset, "spin", WINDOW, seed=5)
    c = DemoWindows(dataset, "spin", WINDOW, seed=6)
    first = a.sample(16)
    assert torch.equal(first[keys.STATE], b.sample(16)[keys.STATE])
    assert not torch.equal(first[keys.STATE], c.sample(16)[keys.STATE])
    assert (a.state_dim, a.action_dim, a.num_episodes, a.skill) == (197, 36, 6, "spin")
    episodes = a.episodes()
    assert [len(e) for e in episodes] == a.card["lengths"] and sum(map(len, episodes)) == a.num_steps
    for i, episode in enumerate(episodes):
        assert (episode[keys.EPISODE_ID] == i).all() and episode[keys.STEP_COUNT][0, 0] == 0
        assert episode[keys.NEXT, "done"][-1].all() and not episode[keys.NEXT, "done"][:-1].any()


def test_a_restored_sampler_draws_the_same_windows(dataset):
    demos = DemoWindows(dataset, "spin", WINDOW, seed=2)
    demos.sample(8)
    state = demos.state_dict()
    expected = demos.sample(8)[keys.STATE]
    restored = DemoWindows(dataset, "spin", WINDOW, seed=99)
    restored.load_state_dict(state)
    assert torch.equal(restored.sample(8)[keys.STATE], expected)


def test_bad_requests_are_refused(dataset):
    with pytest.raises(KeyError, match="not in the dataset"):
        DemoWindows(dataset, "walk", WINDOW)
    with pytest.raises(ValueError, match="at least 1000 steps"):
        DemoWindows(dataset, "spin", 1000)
    with pytest.raises(FileNotFoundError, match="card.json"):
        DemoWindows(dataset / "nowhere", "spin", WINDOW)
