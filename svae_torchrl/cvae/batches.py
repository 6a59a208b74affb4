"""Window sources and composition batches: what the trainer samples from.

A *window source* is anything with ``.sample(batch_size) -> TensorDict[B, T]`` (layout: :mod:`svae_torchrl.keys`)
and ``.state_dim`` / ``.action_dim``: ``svae_torchrl.rl.data.DemoWindows`` over recorded demonstrations, or
:class:`EpisodeWindows` over episodes held in memory. :class:`CompositionBatches` pairs one complex-skill source
with M subskill sources into the composition batches every loss reads.

Resumable sampling: a source with ``state_dict()`` / ``load_state_dict()`` has its sampler state saved in
checkpoints; a source without them must draw from torch's or numpy's global generator (checkpointed too).

Without recorded demonstrations, :func:`tracking_episodes` makes real ones: mjhumanoid physics rollouts whose
PD targets are the clip's next pose (open-loop tracking, no policy), 197-D states and 36-D actions.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from svae_torchrl import keys


@runtime_checkable
class WindowSource(Protocol):
    """Fixed-length demonstration windows of one skill."""

    @property
    def state_dim(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    def sample(self, batch_size: int) -> TensorDictBase:
        """``batch_size`` windows, TensorDict [B, T] with state, action, ("next", "state"), skill_id."""


class EpisodeWindows:
    """Uniformly drawn windows of ``window`` transitions from in-memory episodes (TensorDicts [T_i]).

    Every start at which a whole window fits is equally likely. Draws come from the source's own
    ``torch.Generator`` (seeded; saved by ``state_dict``), so sampling is reproducible and resumable.
    """

    def __init__(self, episodes: Iterable[TensorDictBase], window: int, *, skill: str, seed: int = 0) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._episodes = [e for e in episodes]
        if not self._episodes:
            raise ValueError(f"{skill}: no episodes")
        for e in self._episodes:
            if e.batch_dims != 1 or not {keys.STATE, keys.ACTION, keys.NEXT_STATE} <= set(e.keys(True)):
                raise ValueError(f"{skill}: episodes must be TensorDicts [T] with state, action and next state")
        lengths = torch.tensor([e.batch_size[0] for e in self._episodes])
        if int(lengths.max()) < window:
            raise ValueError(f"{skill}: the longest episode has {int(lengths.max())} transitions, "
                             f"fewer than a window of {window}")
        self.skill, self.window = skill, window
        self._stacked = torch.cat(self._episodes)  # all transitions, episode after episode
        offsets = torch.cat([torch.zeros(1, dtype=torch.long), lengths.cumsum(0)[:-1]])
        self._starts = torch.cat([o + torch.arange(n - window + 1) for o, n in zip(offsets, lengths) if n >= window])
        self._generator = torch.Generator().manual_seed(seed)

    @property
    def state_dim(self) -> int:
        return self._stacked.get(keys.STATE).shape[-1]

    @property
    def action_dim(self) -> int:
        return self._stacked.get(keys.ACTION).shape[-1]

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def episodes(self) -> list[TensorDictBase]:
        return list(self._episodes)

    def sample(self, batch_size: int) -> TensorDictBase:
        starts = self._starts[torch.randint(len(self._starts), (batch_size,), generator=self._generator)]
        return self._stacked[starts[:, None] + torch.arange(self.window)]

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"generator": self._generator.get_state()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self._generator.set_state(state["generator"])


class CompositionBatches:
    """Composition batches [B]: "complex" [B, T_c] from one source, "subskills" [B, M, T_s] from M sources.

    Row b pairs one complex window with one window of each subskill, in the sources' order, drawn independently
    (no pairing by phase: the clips' phases are different clocks, so equal phase values mean no common moment).
    ``splits``: each skill's :class:`SkillSplit` when the sources were built from one (for the held-out sets).
    """

    def __init__(self, complex_source: WindowSource, subskill_sources: Sequence[WindowSource], *,
                 splits: Mapping[str, SkillSplit] | None = None) -> None:
        if not subskill_sources:
            raise ValueError("need at least one subskill source")
        sources = (complex_source, *subskill_sources)
        for source in sources:
            if not isinstance(source, WindowSource):
                raise TypeError(f"{source!r} is not a window source (needs sample(), state_dim, action_dim)")
        dims = {(s.state_dim, s.action_dim) for s in sources}
        if len(dims) != 1:
            raise ValueError(f"sources disagree on (state_dim, action_dim): {sorted(dims)}")
        self.complex_source, self.subskill_sources = complex_source, tuple(subskill_sources)
        self.splits = dict(splits) if splits is not None else None
        ((self.state_dim, self.action_dim),) = dims

    def sample(self, batch_size: int) -> TensorDict:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        subskills = [source.sample(batch_size) for source in self.subskill_sources]
        lengths = {s.batch_size[-1] for s in subskills}
        if len(lengths) != 1:
            raise ValueError(f"subskill sources give windows of different lengths {sorted(lengths)}; they are "
                             "stacked on one [B, M, T_s] batch, so use one subskill window length")
        return TensorDict({keys.COMPLEX: self.complex_source.sample(batch_size),
                           keys.SUBSKILLS: torch.stack(subskills, dim=1)}, batch_size=[batch_size])

    def state_dict(self) -> dict[str, object]:
        """Sampler states of the sources that have one (the others use the global generators)."""
        sources = (self.complex_source, *self.subskill_sources)
        return {str(i): s.state_dict() for i, s in enumerate(sources) if hasattr(s, "state_dict")}

    def load_state_dict(self, state: dict[str, object]) -> None:
        for i, source in enumerate((self.complex_source, *self.subskill_sources)):
            if str(i) in state:
                source.load_state_dict(state[str(i)])


def tracking_episodes(clip: str, *, skill_id: int, num_episodes: int, max_steps: int, seed: int) -> list[TensorDict]:
    """Real 197-D demonstrations without an expert: mjhumanoid rollouts of ``clip`` from reference-state
    initialisation (seeds seed, seed + 1, ...), each action the PD targets of the clip's pose one control step
    ahead, until a fall or ``max_steps``. Open-loop tracking soon falls, so episodes are short (measured:
    docs/code-notes.md#batches)."""
    import mjhumanoid  # physics only when asked for
    from mjhumanoid.tasks import CONTROL_TIMESTEP

    episodes = []
    for i in range(num_episodes):
        env = mjhumanoid.load(clip, task_kwargs={"random": seed + i, "rsi": True},
                              environment_kwargs={"time_limit": max_steps * CONTROL_TIMESTEP + 1e-6})
        timestep, states, actions = env.reset(), [], []
        states.append(timestep.observation["state"])
        while not timestep.last() and len(actions) < max_steps:
            actions.append(env.task.clip_pose_action(env.physics))
            timestep = env.step(actions[-1])
            states.append(timestep.observation["state"])
        env.close()
        s = torch.as_tensor(np.asarray(states), dtype=torch.float32)
        n = len(actions)
        episodes.append(TensorDict({
            keys.STATE: s[:-1], keys.ACTION: torch.as_tensor(np.asarray(actions), dtype=torch.float32),
            keys.NEXT_STATE: s[1:], keys.SKILL_ID: torch.full((n,), skill_id, dtype=torch.int64),
        }, batch_size=[n]))
    return episodes


SPLITS = ("train", "validation", "test")


def split_episodes(num_episodes: int, *, test_fraction: float, validation_fraction: float, seed: int
                   ) -> dict[str, list[int]]:
    """Episode ids 0..num_episodes-1 split into train / validation / test, deterministically from ``seed``.

    A seeded permutation of the ids; the first ceil(test_fraction * n) are test, the next
    ceil(validation_fraction * n) validation, the rest train (each list sorted). Fewer than 3 episodes cannot be
    split three ways: every list is then all the episodes, and the caller must say so (``"held_out": false``).
    """
    if not (0 < test_fraction < 1 and 0 < validation_fraction < 1 and test_fraction + validation_fraction < 1):
        raise ValueError(f"need 0 < test_fraction, validation_fraction and their sum < 1; got {test_fraction}, "
                         f"{validation_fraction}")
    ids = list(range(num_episodes))
    if num_episodes < 3:
        return {name: ids for name in SPLITS}
    order = torch.randperm(num_episodes, generator=torch.Generator().manual_seed(seed)).tolist()
    n_test = max(1, int(np.ceil(test_fraction * num_episodes)))
    n_val = max(1, int(np.ceil(validation_fraction * num_episodes)))
    if n_test + n_val >= num_episodes:  # keep at least one training episode
        n_val = max(1, num_episodes - n_test - 1)
        n_test = num_episodes - n_val - 1
    return {"test": sorted(order[:n_test]), "validation": sorted(order[n_test:n_test + n_val]),
            "train": sorted(order[n_test + n_val:])}


def ends_in_fall(episode: TensorDictBase) -> bool:
    """Whether the episode's last step terminated (a fall; a time-limit end is truncated, not terminated).
    Episodes without the flag (in-memory rollouts) count as not falling."""
    flag = episode.get(("next", "terminated"), None)
    return bool(flag is not None and flag.reshape(-1)[-1])


def cut_before_fall(episode: TensorDictBase, margin: int) -> TensorDictBase:
    """The episode without its last ``margin`` steps when it ends in a fall (the character is already going
    down then); unchanged otherwise. May return an empty episode."""
    if not ends_in_fall(episode):
        return episode
    return episode[: max(0, episode.batch_size[0] - margin)]


def episode_windows(episode: TensorDictBase, window: int) -> list[TensorDictBase]:
    """Consecutive non-overlapping windows of ``window`` steps from the start of the episode."""
    return [episode[i:i + window] for i in range(0, episode.batch_size[0] - window + 1, window)]


@dataclass
class SkillSplit:
    """One skill's episodes split by episode id into train / validation / test, falls cut.

    An episode that ends in a fall loses its last ``fall_margin`` steps; one left shorter than ``window``
    (the skill's training window) is dropped from its split, since no window fits it. The episodes a window
    fits are split first (:func:`split_episodes` over them), the others apart, so every split holds one
    whenever three do (a skill of short episodes, such as kick's clip-long ones, would otherwise leave a split
    empty for some seeds). ``held_out`` is false when fewer than 3 episodes fit a window: then every split is
    every such episode, and results must say they are not held out.
    """

    skill: str
    train: list[TensorDictBase]
    validation: list[TensorDictBase]
    test: list[TensorDictBase]
    ids: dict[str, list[int]]
    held_out: bool
    falls: int  # episodes that ended in a fall
    dropped: dict[str, int]  # per split: episodes dropped (shorter than the window after the fall cut)
    lengths: list[int]  # every episode's length as recorded, before any cut

    @classmethod
    def from_episodes(cls, skill: str, episodes: Sequence[TensorDictBase], *, window: int, test_fraction: float,
                      validation_fraction: float, seed: int, fall_margin: int) -> SkillSplit:
        episodes = list(episodes)
        cut = [cut_before_fall(e, fall_margin) for e in episodes]
        fits = [i for i, e in enumerate(cut) if e.batch_size[0] >= window]
        if not fits:
            raise ValueError(f"{skill}: no training episode is {window} steps long after cutting falls "
                             f"({fall_margin} steps; lengths {[e.batch_size[0] for e in episodes]}): collect more "
                             "or longer episodes, or use a shorter window")
        short = [i for i in range(len(cut)) if i not in fits]
        fractions = {"test_fraction": test_fraction, "validation_fraction": validation_fraction, "seed": seed}
        kept = split_episodes(len(fits), **fractions)
        # short episodes only count as dropped; fewer than 3 cannot be split, so they go to train
        left = split_episodes(len(short), **fractions) if len(short) >= 3 else {"train": list(range(len(short)))}
        ids = {name: sorted([fits[i] for i in kept[name]] + [short[i] for i in left.get(name, [])])
               for name in SPLITS}
        parts = {name: [cut[fits[i]] for i in kept[name]] for name in SPLITS}
        dropped = {name: len(left.get(name, [])) for name in SPLITS}
        return cls(skill, parts["train"], parts["validation"], parts["test"], ids, len(fits) >= 3,
                   sum(ends_in_fall(e) for e in episodes), dropped, [e.batch_size[0] for e in episodes])

    def summary(self) -> dict[str, object]:
        """What results.json records of this skill's data."""
        return {"episodes": len(self.lengths), "held_out": self.held_out, "episode_ids": self.ids,
                "falls": self.falls, "dropped_after_fall_cut": self.dropped,
                "steps": {name: sum(e.batch_size[0] for e in getattr(self, name)) for name in SPLITS}}
