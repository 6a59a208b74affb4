"""Window sources and composition batches: what the trainer samples from.

A *window source* is anything with ``.sample(batch_size) -> TensorDict[B, T]`` (layout: :mod:`svae_torchrl.keys`)
and ``.state_dim`` / ``.action_dim``: ``svae_torchrl.data.DemoWindows`` over recorded demonstrations, or
:class:`EpisodeWindows` over episodes held in memory. :class:`CompositionBatches` pairs one complex-skill source
with M subskill sources into the composition batches every loss reads.

Resumable sampling: a source with ``state_dict()`` / ``load_state_dict()`` has its sampler state saved in
checkpoints; a source without them must draw from torch's or numpy's global generator (checkpointed too).

Without recorded demonstrations, :func:`tracking_episodes` makes real ones: mjhumanoid physics rollouts whose
PD targets are the clip's next pose (open-loop tracking, no policy), 197-D states and 36-D actions.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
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

    Row b pairs one complex window with one window of each subskill, in the sources' order.
    """

    def __init__(self, complex_source: WindowSource, subskill_sources: Sequence[WindowSource]) -> None:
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
    ahead, until a fall or ``max_steps``. Open-loop tracking falls after about 1 s, so episodes are short."""
    import mjhumanoid  # physics only when asked for

    episodes = []
    for i in range(num_episodes):
        env = mjhumanoid.load(clip, task_kwargs={"random": seed + i, "rsi": True},
                              environment_kwargs={"time_limit": max_steps / 30.0 + 1e-6})
        timestep, states, actions = env.reset(), [], []
        states.append(timestep.observation["state"])
        while not timestep.last() and len(actions) < max_steps:
            target_time = env.task.clip_time(env.physics) + env.control_timestep()
            actions.append(env.physics.pd_targets_as_action(env.task.clip.qpos(target_time)))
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
