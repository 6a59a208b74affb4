"""Demonstration windows: fixed-length runs of consecutive steps of one skill, never crossing an episode.

Writes (``write_storage``, ``card_entry``, for ``svae_torchrl.collect``) and reads the datasets: ``root/<skill>/``
a torchrl replay buffer over ``LazyMemmapStorage`` and ``root/card.json``. Windows are drawn by torchrl's
``SliceSampler`` on the episode id (``strict_length``: episodes shorter than the window are never drawn), from a
seeded generator whose state ``state_dict()`` / ``load_state_dict()`` save and restore, so a resumed training run
draws the same windows.

>>> demos = DemoWindows("demos", "walk", window=32, seed=0)  # doctest: +SKIP
>>> demos.sample(8)["state"].shape  # doctest: +SKIP
torch.Size([8, 32, 197])
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, ReplayBuffer, SliceSampler

from mjhumanoid.tasks import RootAssist
from svae_torchrl import keys

__all__ = ["CARD", "DemoWindows", "card_entry", "read_card", "write_storage"]

CARD = "card.json"


def read_card(root: str | Path) -> dict:
    """The dataset card of a collected dataset (per skill: expert, root assist, episodes, lengths, ...)."""
    path = Path(root) / CARD
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {root} is not a dataset written by scripts/collect_demos.py "
                                "(svae_torchrl.collect)")
    return json.loads(path.read_text())


def write_storage(episode_dirs: Sequence[Path], target: Path, scratch: Path) -> TensorDict:
    """Concatenate memmapped episodes (in the order given) into a LazyMemmapStorage replay buffer dumped at
    ``target``, built in the ``scratch`` folder; returns the concatenated data."""
    data = torch.cat([TensorDict.load_memmap(path) for path in episode_dirs])
    shutil.rmtree(scratch, ignore_errors=True)
    buffer = ReplayBuffer(storage=LazyMemmapStorage(len(data), scratch_dir=scratch))
    buffer.extend(data)
    shutil.rmtree(target, ignore_errors=True)
    buffer.dumps(target)
    return data


def card_entry(data: TensorDict, config: dict) -> dict:
    """The dataset card's summary of one skill's data."""
    ids = data[keys.EPISODE_ID]
    lengths = torch.bincount(ids).tolist()
    ends = data[keys.NEXT, "done"].reshape(-1)
    falls = int(data[keys.NEXT, "terminated"].reshape(-1)[ends].sum())
    wrench = data[keys.ROOT_ASSIST]
    return {
        **config,
        "root_assist_gains": vars(RootAssist()) if config["root_assist"] else None,
        "skill_id": int(data[keys.SKILL_ID][0]),
        "num_steps": len(data),
        "lengths": lengths,
        "falls": falls,
        "mean_reward": float(data[keys.NEXT, "reward"].mean()),
        "mean_root_assist_force_N": float(wrench[:, :3].norm(dim=-1).mean()),
        "mean_root_assist_torque_Nm": float(wrench[:, 3:].norm(dim=-1).mean()),
    }


class DemoWindows:
    """Seeded batches of ``window`` consecutive steps of one skill's demonstrations.

    ``sample(B)`` gives a TensorDict [B, window] with ``"state"`` [B, T, 197], ``"action"`` [B, T, 36],
    ``("next", "state")`` (float32), ``"skill_id"`` [B, T] and the other per-step entries of the dataset
    (``"episode_id"``, ``"seed"``, ``"expert_id"``, ``"clip_time"``, ``"root_assist"``, ...).
    """

    def __init__(self, root: str | Path, skill: str, window: int, *, seed: int = 0) -> None:
        card = read_card(root)
        if skill not in card["skills"]:
            raise KeyError(f"skill {skill!r} is not in the dataset at {root}; it has: {', '.join(card['skills'])}")
        if window < 1:
            raise ValueError(f"window must be at least 1 step, got {window}")
        self.skill, self.window, self.card = skill, int(window), card["skills"][skill]
        lengths = self.card["lengths"]
        if max(lengths) < window:
            raise ValueError(f"no {skill!r} episode is at least {window} steps long (longest: {max(lengths)})")
        self._generator = torch.Generator().manual_seed(seed)
        self._buffer = ReplayBuffer(
            storage=LazyMemmapStorage(self.card["num_steps"]),
            sampler=SliceSampler(slice_len=window, traj_key=keys.EPISODE_ID, strict_length=True),
        )
        self._buffer.loads(Path(root) / skill)
        self._buffer.set_rng(self._generator)  # after loads, which would restore a dumped generator state
        self._data = self._buffer[:]
        self.state_dim = int(self._data[keys.STATE].shape[-1])
        self.action_dim = int(self._data[keys.ACTION].shape[-1])
        self.num_episodes = len(lengths)
        self.num_steps = len(self._data)

    def sample(self, batch_size: int) -> TensorDict:
        """``batch_size`` windows, each from one episode, as a TensorDict [batch_size, window]."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        flat = self._buffer.sample(batch_size * self.window)
        return flat.reshape(batch_size, self.window).to_tensordict()

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The sampler's generator state (the only state sampling changes)."""
        return {"generator": self._generator.get_state()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self._generator.set_state(state["generator"])

    def episodes(self) -> list[TensorDict]:
        """Every whole episode, in id order, each a TensorDict [T_episode] (for evaluation)."""
        return list(self._data.split(self.card["lengths"]))
