"""Demonstration datasets: written by :mod:`svae_torchrl.rl.collect`, read without unpickling anything, verified.

Layout of a dataset root (format in ``docs/data.md``): ``card.json`` (the dataset card, plain JSON: per skill the
collection config, episode lengths, falls, rewards, and a ``storage`` manifest giving every file's dtype, shape,
size and SHA-256) and ``<skill>/`` one raw tensor file per entry (``state.memmap``, ``next/state.memmap``, ...:
one step per row, episodes contiguous and in id order). Loading reads each file read-only, checks its size and
checksum, and refuses non-finite values and values outside their field's plausible range (:data:`FIELD_BOUNDS`:
ids, counts, times, forces), episode ids that disagree with the card's ``lengths``, and done flags off the episode
ends, each with an error naming the file.

:class:`DemosExperienceReplay` is a TorchRL offline dataset (a ``BaseDatasetExperienceReplay``, like
``MinariExperienceReplay`` or ``D4RLExperienceReplay``) over one skill, in TED layout (``episode``,
``done``/``terminated``/``truncated`` and ``("next", ...)``), its card entry as ``.metadata``.
:class:`DemoWindows` draws seeded fixed-length windows from it with TorchRL's ``SliceSampler`` (on the episode id,
``strict_length``: episodes shorter than the window are never drawn); ``state_dict()`` / ``load_state_dict()``
save and restore the generator, so a resumed training run draws the same windows.

>>> demos = DemoWindows("demos", "walk", window=32, seed=0)  # doctest: +SKIP
>>> demos.sample(8)["state"].shape  # doctest: +SKIP
torch.Size([8, 32, 197])
>>> DemosExperienceReplay("demos", "walk", batch_size=256).sample()  # doctest: +SKIP
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import ImmutableDatasetWriter, SliceSampler, TensorStorage
from torchrl.data.datasets.common import BaseDatasetExperienceReplay
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.envs import Transform

from mjhumanoid.experts.acting import EXPERTS
from mjhumanoid.root_assist import RootAssist
from svae_torchrl import keys
from svae_torchrl.safe_files import CorruptFileError, atomic_write_json, read_json, read_tensors, write_tensors

__all__ = ["CARD", "CONFIG_DEFAULTS", "FIELD_BOUNDS", "FORMAT", "MAX_EPISODE_STEPS", "MAX_EPISODES",
           "STORED_ACTIONS", "WEIGHTS_DIGEST", "CorruptFileError",
           "DemoWindows", "DemosExperienceReplay", "card_entry", "collected_with",
           "load_skill", "read_card", "read_episode", "reuse_problem", "save_episode", "write_card", "write_storage"]

CARD = "card.json"
FORMAT = "svae_torchrl.demos/2"  # version 1: torchrl ReplayBuffer.dumps folders (read through pickle)
EPISODE_MANIFEST = "manifest.json"
#: Ceilings of a card's counts: episodes per skill and steps per episode (10**6 steps: over 9 hours at 30 Hz).
MAX_EPISODES, MAX_EPISODE_STEPS = 10**6, 10**6
#: The one table of plausible values of every stored entry, (lowest, highest) inclusive; beyond them the data is
#: corrupt. The 197-D state's positions are in metres, its velocities in m/s and rad/s (collected states stay
#: within about 25); PD targets are angles in radians; the root assist's wrench in N and N m (its gains give a
#: few hundred); times in seconds. Entries not listed: _OTHER. docs/data.md shows this table.
FIELD_BOUNDS: dict[str | tuple[str, str], tuple[float, float]] = {
    keys.STATE: (-1e3, 1e3),
    keys.NEXT_STATE: (-1e3, 1e3),
    keys.ACTION: (-1e3, 1e3),
    keys.EXPERT_ACTION: (-1e3, 1e3),
    (keys.NEXT, "reward"): (-1e3, 1e3),
    keys.CLIP_TIME: (0.0, 1e5),
    keys.ROOT_ASSIST: (-1e5, 1e5),
    keys.STEP_COUNT: (0, MAX_EPISODE_STEPS),
    keys.EPISODE_ID: (0, MAX_EPISODES - 1),
    keys.SKILL_ID: (0, 10**4),
    keys.EXPERT_ID: (0, len(EXPERTS) - 1),
    keys.SEED: (0, 2**63 - 1),
}
_OTHER = (-1e7, 1e7)
_REQUIRED = (keys.STATE, keys.ACTION, keys.NEXT_STATE, keys.EPISODE_ID, keys.SKILL_ID, (keys.NEXT, "done"))
_TED_FLAGS = ("done", "terminated", "truncated")
#: What a dataset stores as "action": the action the env executed (noise included), or the expert's clean one.
STORED_ACTIONS = ("executed", "expert")
#: Collection settings added after datasets were first written, with the value every earlier dataset had.
CONFIG_DEFAULTS = {"stored_action": "executed", "end_with_clip": False, "noise_scale": "action"}
#: The card entry naming the expert's weights (``DeepMimicPolicy.weights_sha256``; null for the tracker). Cards
#: written before it was recorded lack it: their weights are unknown.
WEIGHTS_DIGEST = "expert_weights_sha256"


def collected_with(config: dict, names: Sequence[str] | None = None) -> dict:
    """The collection settings ``names`` (default: all) of a config or card entry, those it predates at the
    value earlier datasets had (:data:`CONFIG_DEFAULTS`)."""
    full = {**CONFIG_DEFAULTS, **config}
    return {k: full.get(k) for k in (full if names is None else names)}


def reuse_problem(entry: dict, want: dict, digest: str | None) -> str | None:
    """Why a collected skill's card ``entry`` cannot stand for a collection with the settings ``want`` by the
    expert whose weights' digest is ``digest`` (other settings, or other recorded weights; an entry from before
    the digest was recorded passes), else None."""
    have = collected_with(entry, want)
    if have != want:
        return f"was collected with {have}, not {want}"
    if WEIGHTS_DIGEST in entry and entry[WEIGHTS_DIGEST] != digest:
        return (f"was collected by {entry['expert']} weights {entry[WEIGHTS_DIGEST]}, not by those acting now "
                f"({digest})")
    return None


def read_card(root: str | Path) -> dict:
    """The dataset card of a collected dataset (per skill: expert, root assist, episodes, lengths, storage)."""
    path = Path(root) / CARD
    try:
        card = read_json(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} not found: {root} is not a dataset written by svae-collect "
                                "(svae_torchrl.rl.collect)") from None
    except CorruptFileError as err:
        raise CorruptFileError(f"{err}; it was cut or edited. Delete the skills it listed and recollect "
                               "(collection resumes per episode)") from None
    if not isinstance(card, dict) or not isinstance(card.get("skills"), dict):
        raise CorruptFileError(f"{path} has no 'skills' object: not a dataset card")
    return card


def write_card(root: str | Path, card: dict) -> None:
    """Write the dataset card atomically (a reader sees the old card or the new one)."""
    atomic_write_json(Path(root) / CARD, {**card, "format": FORMAT})


def save_episode(record: TensorDict, folder: Path) -> None:
    """One episode's entries under the new ``folder``, with its checksummed manifest (real writes, no mmap)."""
    manifest = write_tensors(record, folder)
    atomic_write_json(folder / EPISODE_MANIFEST, manifest)


def read_episode(folder: Path) -> TensorDict:
    """An episode saved by :func:`save_episode`, verified against its manifest."""
    where = folder / EPISODE_MANIFEST
    try:
        manifest = read_json(where)
    except (OSError, CorruptFileError) as err:
        raise CorruptFileError(f"{where} cannot be read ({err}); delete {folder} and rerun to recollect it") from err
    return read_tensors(folder, manifest, where=str(where))


def write_storage(episode_dirs: Sequence[Path], target: Path, scratch: Path) -> tuple[TensorDict, dict]:
    """Concatenate saved episodes (in the order given) into one storage folder at ``target``, built in ``scratch``;
    returns the data and the storage manifest (for the card)."""
    data = torch.cat([read_episode(path) for path in episode_dirs])
    shutil.rmtree(scratch, ignore_errors=True)
    manifest = write_tensors(data, scratch)
    shutil.rmtree(target, ignore_errors=True)  # a storage no card lists yet (an interrupted earlier attempt)
    scratch.rename(target)
    return data, manifest


def card_entry(data: TensorDict, config: dict, storage: dict) -> dict:
    """The dataset card's summary of one skill's data, with its storage manifest."""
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
        "storage": storage,
    }


def _skill_entry(root: Path, skill: str) -> dict:
    card = read_card(root)
    path = root / CARD
    if skill not in card["skills"]:
        raise KeyError(f"skill {skill!r} is not in the dataset at {root}; it has: {', '.join(card['skills'])}")
    entry = card["skills"][skill]
    if not isinstance(entry, dict):
        raise CorruptFileError(f"{path}: {skill}'s entry is {type(entry).__name__}, not an object")
    if card.get("format") != FORMAT or "storage" not in entry:
        raise CorruptFileError(f"{path} is a dataset of format {card.get('format', 'svae_torchrl.demos/1')!r}, "
                               f"read through pickle; this version reads only {FORMAT!r}. Recollect it with "
                               "python -m svae_torchrl.rl.collect into a new --out (same seed: same episodes)")
    lengths = entry.get("lengths")
    if not isinstance(lengths, list) or not 1 <= len(lengths) <= MAX_EPISODES or not all(
            isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= MAX_EPISODE_STEPS for n in lengths):
        raise CorruptFileError(f"{path}: {skill}'s 'lengths' must be a list of 1 to {MAX_EPISODES} integers in "
                               f"1..{MAX_EPISODE_STEPS}")
    if not isinstance(entry["storage"], dict):
        raise CorruptFileError(f"{path}: {skill}'s 'storage' is not an object")
    if entry.get("num_steps") != sum(lengths) or entry["storage"].get("num_rows") != sum(lengths):
        raise CorruptFileError(f"{path}: {skill}'s lengths sum to {sum(lengths)} steps, but num_steps is "
                               f"{entry.get('num_steps')} and the storage holds {entry['storage'].get('num_rows')}")
    return entry


def _check_values(data: TensorDict, entry: dict, where: str) -> None:
    """Refuse data that cannot be a demonstration: missing entries, non-finite or absurd values, episode ids
    that disagree with the card's lengths, skill ids of another skill, done flags off the episode ends."""
    present = set(data.keys(True, True))
    missing = [k for k in _REQUIRED if k not in present]
    if missing:
        raise CorruptFileError(f"{where}: the storage lacks {missing}")
    for key in present:
        value = data.get(key)
        if value.dtype == torch.bool or not value.numel():
            continue
        name = key if isinstance(key, str) else "/".join(key)
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise CorruptFileError(f"{where}: {name}.memmap holds non-finite values (NaN or inf)")
        low, high = FIELD_BOUNDS.get(key, _OTHER)
        least, most = value.min().item(), value.max().item()
        if least < low or most > high:
            bad = least if least < low else most
            raise CorruptFileError(f"{where}: {name}.memmap holds {bad:.6g}, beyond the plausible {low:g}..{high:g}")
    ids, lengths = data[keys.EPISODE_ID].reshape(-1), entry["lengths"]
    expected = torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths))
    if ids.shape != expected.shape or not torch.equal(ids, expected):
        raise CorruptFileError(f"{where}: episode_id.memmap does not match the card's lengths {lengths} "
                               "(episodes must be contiguous, in id order 0, 1, ...)")
    if not (data[keys.SKILL_ID] == entry.get("skill_id")).all():
        raise CorruptFileError(f"{where}: skill_id.memmap holds ids other than the card's {entry.get('skill_id')}")
    done = data[keys.NEXT, "done"].reshape(-1)
    ends = torch.cumsum(torch.tensor(lengths), 0) - 1
    if int(done.sum()) != len(lengths) or not done[ends].all():
        raise CorruptFileError(f"{where}: next/done.memmap is not true exactly at the {len(lengths)} episode ends")


def load_skill(root: str | Path, skill: str) -> tuple[TensorDict, dict]:
    """One skill's verified data (TensorDict [num_steps], in memory) and its card entry."""
    root = Path(root)
    entry = _skill_entry(root, skill)
    where = f"{root / CARD} ({skill})"
    data = read_tensors(root / skill, entry["storage"], where=where)
    _check_values(data, entry, where)
    return data, entry


def _ted(data: TensorDict) -> TensorDict:
    """TED layout: ``episode`` (the episode id) and root ``done``/``terminated``/``truncated`` (false: no stored
    state is terminal) beside the stored entries; no copy of the stored tensors."""
    flags = {flag: torch.zeros(len(data), 1, dtype=torch.bool) for flag in _TED_FLAGS}
    return data.clone(recurse=False).update({"episode": data[keys.EPISODE_ID], **flags})


class DemosExperienceReplay(BaseDatasetExperienceReplay):
    """One skill's demonstrations as a TorchRL offline dataset (TED layout, immutable, card entry as metadata).

    Loads as TorchRL's D4RL and Minari datasets do, from a local dataset root instead of a download::

        data = DemosExperienceReplay("demos", "walk", batch_size=256)
        batch = data.sample()          # TensorDict [256]: state, action, episode, ("next", "state"), ...
        data.metadata["lengths"]       # the card entry: expert, seed, episode lengths, falls, ...

    Every file is verified on load (:func:`load_skill`); nothing is unpickled and nothing is written.
    """

    def __init__(self, root: str | Path, skill: str, batch_size: int | None = None, *,
                 sampler: Sampler | None = None, collate_fn: Callable | None = None, pin_memory: bool = False,
                 prefetch: int | None = None, transform: Transform | None = None) -> None:
        self.root, self.skill = Path(root), skill
        self.data, self.metadata = load_skill(self.root, skill)
        super().__init__(storage=TensorStorage(_ted(self.data)), sampler=sampler, writer=ImmutableDatasetWriter(),
                         collate_fn=collate_fn, pin_memory=pin_memory, prefetch=prefetch, batch_size=batch_size,
                         transform=transform)

    @property
    def data_path(self) -> Path:
        return self.root / self.skill

    @property
    def data_path_root(self) -> Path:
        return self.root

    def _is_downloaded(self) -> bool:
        return (self.root / CARD).is_file()


class DemoWindows:
    """Seeded batches of ``window`` consecutive steps of one skill's demonstrations.

    ``sample(B)`` gives a TensorDict [B, window] with ``"state"`` [B, T, 197], ``"action"`` [B, T, 36],
    ``("next", "state")`` (float32), ``"skill_id"`` [B, T] and the other stored per-step entries
    (``"episode_id"``, ``"seed"``, ``"expert_id"``, ``"clip_time"``, ``"root_assist"``, ...).
    """

    def __init__(self, root: str | Path, skill: str, window: int, *, seed: int = 0) -> None:
        if window < 1:
            raise ValueError(f"window must be at least 1 step, got {window}")
        self._generator = torch.Generator().manual_seed(seed)
        self.dataset = DemosExperienceReplay(
            root, skill, sampler=SliceSampler(slice_len=window, traj_key=keys.EPISODE_ID, strict_length=True))
        self.skill, self.window, self.card = skill, int(window), self.dataset.metadata
        lengths = self.card["lengths"]
        if max(lengths) < window:
            raise ValueError(f"no {skill!r} episode is at least {window} steps long (longest: {max(lengths)})")
        self.dataset.set_rng(self._generator)
        self._data = self.dataset.data
        self._stored = tuple(self._data.keys(True, True))
        self.state_dim = int(self._data[keys.STATE].shape[-1])
        self.action_dim = int(self._data[keys.ACTION].shape[-1])
        self.num_episodes = len(lengths)
        self.num_steps = len(self._data)

    def sample(self, batch_size: int) -> TensorDict:
        """``batch_size`` windows, each from one episode, as a TensorDict [batch_size, window]."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        flat = self.dataset.sample(batch_size * self.window).select(*self._stored)
        return flat.reshape(batch_size, self.window).to_tensordict()

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The sampler's generator state (the only state sampling changes)."""
        return {"generator": self._generator.get_state()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self._generator.set_state(state["generator"])

    def episodes(self) -> list[TensorDict]:
        """Every whole episode, in id order, each a TensorDict [T_episode] (for evaluation)."""
        return list(self._data.split(self.card["lengths"]))
