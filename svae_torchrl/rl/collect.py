"""Collect expert demonstrations per skill through TorchRL collectors into verified datasets on disk.

Layout of ``--out`` (:mod:`svae_torchrl.rl.data`, ``docs/data.md``): ``<skill>/`` one raw tensor file per entry,
one step per row, episodes contiguous and in id order; ``card.json`` the dataset card (per skill: expert, root
assist and its mean force, episodes, lengths, falls, mean reward, seed, and every file's size and SHA-256).
Each finished episode is saved at once under ``.partial/<skill>/``; a rerun with the same ``--out`` keeps them and
collects only the missing ones. Every episode is seeded from (seed, skill, episode id) alone, so the same seed
gives the same dataset bit for bit, interrupted or not, with any number of workers (processes or Ray actors) and
of humanoids per worker (``--envs``, stepped together as one batched env). ``--out`` is locked while a collection
writes into it. ``--noise_std`` adds seeded Gaussian noise to the action the env executes (with ``--noise_scale
a_norm`` per entry in units of DeepMimic's action-normaliser std, as its exploration noise); the dataset stores that
executed action, or with ``--stored_action expert`` the expert's clean action at the same state (so a policy cloned
from it learns to return from the perturbed states); the card records both settings.

    python -m svae_torchrl.rl.collect --out demos --skills walk jump --episodes 10 --expert tracking --root_assist
    python -m svae_torchrl.rl.collect --out demos --skills kick --config collect.json  # CollectConfig keys, JSON/TOML
    python -m svae_torchrl.rl.collect --out demos --verify_weights   # name the weights of a card from before digests
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Annotated

import torch
from tensordict import NestedKey, TensorDict
from torchrl.collectors import Collector, MultiAsyncCollector
from tqdm import tqdm

from mjhumanoid.experts.acting import expert_weights_sha256
from svae_torchrl import keys
from svae_torchrl.arg_types import int_in, one_of, positive_float_at_most
from svae_torchrl.config_cli import (
    ConfigParser,
    NonNegativeFloat,
    NonNegativeInt,
    check_fields,
)
from svae_torchrl.folder_lock import FolderLockedError, lock_folder
from svae_torchrl.rl.data import (
    CARD,
    MAX_EPISODES,
    STORED_ACTIONS,
    WEIGHTS_DIGEST,
    card_entry,
    collected_with,
    load_skill,
    read_card,
    read_episode,
    reuse_problem,
    save_episode,
    write_card,
    write_storage,
)
from svae_torchrl.rl.envs import (
    DEFAULT_TIME_LIMIT,
    EXPERTS,
    NOISE_SCALES,
    expert_policy,
    make_batched_env,
    make_worker_env,
    skill_names,
)
from svae_torchrl.rl.ray_backend import BACKENDS, UNBOUNDED_FRAMES, ray_init_config
from svae_torchrl.safe_files import CorruptFileError, DiskFullError, atomic_write_json

Expert = Annotated[str, one_of(EXPERTS, "expert")]
StoredAction = Annotated[str, one_of(STORED_ACTIONS, "stored action")]
NoiseScale = Annotated[str, one_of(NOISE_SCALES, "noise scale")]
#: Ceilings of collection's counts: episodes per skill (the card's), collector processes, humanoids per process.
MAX_WORKERS, MAX_ENVS = 1024, 4096
Episodes = Annotated[int, int_in(1, MAX_EPISODES)]
MAX_TIME_LIMIT = 3600.0  # seconds per episode: 108,000 steps at 30 Hz
TimeLimit = Annotated[float, positive_float_at_most(MAX_TIME_LIMIT)]

PARTIAL = ".partial"
FRAMES_PER_WORKER = 32  # collector polling granularity, in steps per humanoid
DEFAULT_NUM_ENVS = 4  # humanoids per collecting process


def episode_record(traj: TensorDict, *, skill_id: int, expert_id: int, seed: int,
                   action_key: NestedKey = keys.ACTION) -> TensorDict:
    """The stored entries of one trajectory [T]: float32 states and actions (the entry ``action_key``: the executed
    action, or the expert's clean one), per-step ids, reward and flags."""
    T = traj.shape[0]
    ids = {name: torch.full((T,), value, dtype=torch.int64)
           for name, value in ((keys.SKILL_ID, skill_id), (keys.EXPERT_ID, expert_id), (keys.SEED, seed))}
    nxt = traj[keys.NEXT]
    return TensorDict({
        keys.STATE: traj[keys.STATE].float(),
        keys.ACTION: traj[action_key].float(),
        keys.CLIP_TIME: traj[keys.CLIP_TIME],
        keys.ROOT_ASSIST: nxt[keys.ROOT_ASSIST],  # the wrench held over step t
        keys.STEP_COUNT: traj[keys.STEP_COUNT],
        keys.EPISODE_ID: traj[keys.EPISODE_ID].reshape(T),
        **ids,
        keys.NEXT: {key: nxt[key] for key in (keys.STATE, "reward", "done", "terminated", "truncated")},
    }, batch_size=[T])


def _episode_dir(partial: Path, episode: int) -> Path:
    return partial / f"episode_{episode:06d}"


def make_episode_collector(skill: str, todo: list[int], config: dict, workers: int, num_envs: int, backend: str,
                    ray_init: dict | None):
    """A collector of whole episodes: ``workers`` workers (one: this process; else processes, or Ray actors with
    ``backend="ray"``), each stepping ``num_envs`` humanoids as one batched env over its shard of the episode ids.
    The experts run row by row, so an episode's actions are the single env's, whatever the batch
    (:class:`~svae_torchrl.rl.envs.RowByRow`)."""
    env_kwargs = dict(seed=config["seed"], rsi=config["rsi"], time_limit=config["time_limit"],
                      root_assist=config["root_assist"], end_with_clip=config["end_with_clip"], num_envs=num_envs)
    policy = functools.partial(expert_policy, config["expert"], skill, noise_std=config["noise_std"],
                               noise_scale=config["noise_scale"], seed=config["seed"], row_by_row=True,
                               keep_expert_action=config["stored_action"] == "expert")
    frames = FRAMES_PER_WORKER * num_envs
    common = dict(total_frames=-1, trajs_per_batch=1, traj_format="cat", auto_register_policy_transforms=False)
    env_fns = [functools.partial(make_worker_env, skill, episode_ids=todo[w::workers], **env_kwargs)
               for w in range(workers)]
    if backend == "ray":
        # Any finite bound can run out while a worker done with its shard plays surplus episodes: give it one no
        # run reaches; collection stops as soon as the last missing episode is saved.
        ray_init = ray_init if ray_init is not None else ray_init_config(num_cpus=workers)
        return Collector(env_fns, policy_factory=policy, backend="ray", num_collectors=workers,
                         frames_per_batch=frames, total_frames=UNBOUNDED_FRAMES,
                         trajs_per_batch=1, backend_options={
                             "ray_init_config": ray_init, "remote_configs": {"num_cpus": 1},
                             "collector_kwargs": {"traj_format": "cat", "auto_register_policy_transforms": False}})
    if workers == 1:
        return Collector(make_batched_env(skill, episode_ids=todo, **env_kwargs), policy(), frames_per_batch=frames,
                         **common)
    # Asynchronous: a worker hands over each finished episode and plays on, never waiting for the others (episodes
    # are saved by id, so the order they arrive in changes nothing)
    return MultiAsyncCollector(env_fns, policy_factory=policy, frames_per_batch=frames, **common)


def collect_episodes(partial: Path, skill: str, config: dict, *, workers: int = 1, num_envs: int = DEFAULT_NUM_ENVS,
                     backend: str = "process", ray_init: dict | None = None,
                     on_episode: Callable[[int], None] | None = None) -> None:
    """Play every episode of ``range(config["episodes"])`` not yet saved under ``partial`` and save it there
    (``backend``: one of :data:`~svae_torchrl.rl.ray_backend.BACKENDS`; ``ray_init``: ``ray.init`` arguments, default
    :func:`~svae_torchrl.rl.ray_backend.ray_init_config`)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    partial.mkdir(parents=True, exist_ok=True)
    todo = [e for e in range(config["episodes"]) if not _episode_dir(partial, e).is_dir()]
    if not todo:
        return
    skill_id, expert_id = skill_names().index(skill), EXPERTS.index(config["expert"])
    action_key = keys.EXPERT_ACTION if config["stored_action"] == "expert" else keys.ACTION
    collector = make_episode_collector(skill, todo, config, workers, num_envs, backend, ray_init)
    remaining = set(todo)
    try:
        with tqdm(total=len(todo), desc=f"{skill} episodes", unit="ep") as bar:
            for batch in collector:
                for traj in batch.split(_traj_lengths(batch)):
                    episode = int(traj[keys.EPISODE_ID][0])
                    if episode not in remaining:
                        continue  # a surplus episode, or one another worker already finished
                    record = episode_record(traj, skill_id=skill_id, expert_id=expert_id, seed=config["seed"],
                                            action_key=action_key)
                    tmp = partial / f".tmp_{episode:06d}"
                    shutil.rmtree(tmp, ignore_errors=True)
                    save_episode(record, tmp)
                    tmp.rename(_episode_dir(partial, episode))
                    remaining.discard(episode)
                    bar.update(1)
                    if on_episode is not None:
                        on_episode(episode)
                if not remaining:
                    break
    finally:
        collector.shutdown()
    if remaining:
        raise RuntimeError(f"{skill}: the collector stopped with episodes {sorted(remaining)} unplayed")


def _traj_lengths(batch: TensorDict) -> list[int]:
    """Lengths of the contiguous trajectories of a flat ("cat") collector batch, from their episode ids."""
    ids = batch[keys.EPISODE_ID].reshape(-1)
    starts = torch.nonzero(torch.diff(ids, prepend=ids[:1] - 1)).reshape(-1).tolist() + [len(ids)]
    return [b - a for a, b in zip(starts[:-1], starts[1:], strict=True)]


def _card_or_empty(out: Path) -> dict:
    return read_card(out) if os.path.lexists(out / CARD) else {"skills": {}}  # a FIFO or folder: read_card says


def _claim_partial(partial: Path, config: dict) -> None:
    """Record ``config`` as the settings of ``partial``; refuse if episodes saved there used other settings
    (settings with no saved episode yet, e.g. of a call that failed at once, are simply replaced)."""
    settings = partial / "config.json"
    if settings.is_file():
        try:
            # settings from before the digest was recorded read as the tracker's (no weights)
            before = {WEIGHTS_DIGEST: None, **collected_with(json.loads(settings.read_text()))}
        except json.JSONDecodeError:
            before = None  # cut by a crash while written before writes were atomic: nothing to trust
        if before != config and any(partial.glob("episode_*")):
            digest = config.get(WEIGHTS_DIGEST)
            if before is not None and {**before, WEIGHTS_DIGEST: digest} == config:  # only the weights differ
                raise ValueError(f"{partial} holds episodes collected by {config['expert']} weights "
                                 f"{before[WEIGHTS_DIGEST] or '(not recorded)'}, not by those acting now ({digest}); "
                                 f"delete {partial} to start over")
            raise ValueError(f"{partial} holds episodes collected with {before}, not {config}; rerun with those "
                             f"settings to finish them, or delete {partial} to start over")
    partial.mkdir(parents=True, exist_ok=True)
    atomic_write_json(settings, config)


def collect_skill(out: Path, skill: str, config: dict, *, workers: int = 1, num_envs: int = DEFAULT_NUM_ENVS,
                  backend: str = "process", ray_init: dict | None = None,
                  on_episode: Callable[[int], None] | None = None) -> dict:
    """Collect (or finish collecting) one skill's dataset under ``out`` and record it in the card (``config``:
    the card's collection settings; ``stored_action`` may be left out, for ``"executed"``)."""
    config = collected_with(config)
    if config["stored_action"] not in STORED_ACTIONS:
        raise ValueError(f"unknown stored_action {config['stored_action']!r}; choose one of "
                         f"{', '.join(STORED_ACTIONS)}")
    if config["noise_scale"] not in NOISE_SCALES:
        raise ValueError(f"unknown noise_scale {config['noise_scale']!r}; choose one of {', '.join(NOISE_SCALES)}")
    if config["expert"] not in EXPERTS:
        raise ValueError(f"unknown expert {config['expert']!r}; choose one of {', '.join(EXPERTS)}")
    if skill not in skill_names():
        raise ValueError(f"unknown skill {skill!r}; choose from {', '.join(skill_names())}")
    with lock_folder(out):
        return _collect_skill(out, skill, config, workers=workers, num_envs=num_envs, backend=backend,
                              ray_init=ray_init, on_episode=on_episode)


def _collect_skill(out: Path, skill: str, config: dict, *, workers: int, num_envs: int, backend: str,
                   ray_init: dict | None, on_episode: Callable[[int], None] | None) -> dict:
    card = _card_or_empty(out)
    previous = card["skills"].get(skill)
    digest = expert_weights_sha256(config["expert"], skill)
    if previous is not None:
        if problem := reuse_problem(previous, config, digest):
            raise ValueError(f"{out}: {skill!r} {problem}; use another --out")
        return previous
    partial = out / PARTIAL / skill
    _claim_partial(partial, {**config, WEIGHTS_DIGEST: digest})
    collect_episodes(partial, skill, config, workers=workers, num_envs=num_envs, backend=backend, ray_init=ray_init,
                     on_episode=on_episode)
    episode_dirs = [_episode_dir(partial, e) for e in range(config["episodes"])]
    data, storage = write_storage(episode_dirs, out / skill, partial / "scratch")
    entry = card_entry(data, {**config, WEIGHTS_DIGEST: digest}, storage)
    card = _card_or_empty(out)
    card["skills"][skill] = entry
    write_card(out, card)
    shutil.rmtree(partial)
    if not any((out / PARTIAL).iterdir()):
        (out / PARTIAL).rmdir()
    return entry


def _replay_matches(out: Path, skill: str, config: dict, data: TensorDict, digest: str | None) -> None:
    """Replay every episode of ``config`` in scratch under ``out/.partial``; raise at the first stored entry that
    differs from its replay."""
    with tempfile.TemporaryDirectory(dir=out / PARTIAL, prefix=f"verify-{skill}-") as folder:
        collect_episodes(Path(folder), skill, config)
        ids = data[keys.EPISODE_ID]
        for episode in range(config["episodes"]):
            replay, stored = read_episode(_episode_dir(Path(folder), episode)), data[ids == episode]
            differs = next((key for key in sorted(stored.keys(True, True), key=str)
                            if key not in replay.keys(True, True) or not torch.equal(replay[key], stored[key])), None)
            if differs is not None:
                raise ValueError(f"{out}: {skill!r} episode {episode} replayed by the {config['expert']} expert "
                                 f"that acts now (weights {digest}) differs from the stored one in {differs!r}: the "
                                 "dataset was collected by other weights or another version of the env")


def verify_expert_weights(out: Path, skill: str) -> str | None:
    """Replay every episode of a collected skill with the expert that would act now and compare each stored
    entry bit for bit (collection is deterministic): on a match, record the weights' digest in the card (so a card
    from before the digest gains it) and return it (None: the tracker); otherwise raise, naming the first episode
    and entry that differ. A match shows every stored action is what these weights give at its state (weights
    that differ only where no stored state reaches would match too); a card naming other weights is refused."""
    with lock_folder(out):
        data, entry = load_skill(out, skill)
        config = collected_with(entry, [f.name for f in fields(CollectConfig)])
        digest = expert_weights_sha256(config["expert"], skill)
        if problem := reuse_problem(entry, config, digest):
            raise ValueError(f"{out}: {skill!r} {problem}")
        (out / PARTIAL).mkdir(exist_ok=True)
        try:
            _replay_matches(out, skill, config, data, digest)
        finally:
            if not any((out / PARTIAL).iterdir()):
                (out / PARTIAL).rmdir()
        card = read_card(out)
        card["skills"][skill] = {**entry, WEIGHTS_DIGEST: digest}
        write_card(out, card)
    return digest


@dataclass(frozen=True)
class CollectConfig:
    """How each skill's demonstrations are collected: what the dataset card records per skill."""

    expert: Expert = "tracking"  # tracking (any clip), deepmimic (its 4 skills), deepmimic_finetuned (trained here)
    root_assist: bool = False  # apply the labelled, non-physical root-assist wrench
    noise_std: NonNegativeFloat = 0.0  # std of Gaussian noise added to the executed action (units: noise_scale)
    noise_scale: NoiseScale = "action"  # action (noise_std in action units, every entry) or a_norm (times each
    # entry's DeepMimic action-normaliser std: noise_std 0.05 is DeepMimic's exploration noise)
    stored_action: StoredAction = "executed"  # executed (noise included) or expert (its clean action)
    end_with_clip: bool = False  # end a non-looping clip's episodes (kick) where the clip ends
    rsi: bool = True  # start each episode at a random clip time (false: at the first frame)
    time_limit: TimeLimit = DEFAULT_TIME_LIMIT  # seconds per episode (at most 3600)
    seed: NonNegativeInt = 0  # with (skill, episode id), seeds every episode
    episodes: Episodes = 10  # episodes per skill (at most 10**6)

    def __post_init__(self) -> None:
        check_fields(self)


def verify_card(out: Path, skills: list[str]) -> None:
    """``--verify_weights``: :func:`verify_expert_weights` for each of ``skills`` the card holds."""
    try:
        collected = [skill for skill in skills if skill in read_card(out)["skills"]]
        if not collected:
            sys.exit(f"collect: none of {', '.join(skills)} is in {out / CARD}")
        for skill in collected:
            digest = verify_expert_weights(out, skill)
            print(f"{skill:10s} every episode replays bit for bit; weights {digest or 'none (the tracker)'} "
                  "recorded")
    except (ValueError, OSError, FolderLockedError, RuntimeError) as err:  # corrupt files included
        sys.exit(f"collect: {err}")


def main(argv: list[str] | None = None) -> None:
    parser = ConfigParser(CollectConfig, description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="dataset folder (rerun to resume)")
    parser.add_argument("--skills", nargs="*", type=one_of(skill_names(), "skill"), default=list(skill_names()),
                        help="catalogue skills")
    parser.add_argument("--workers", type=int_in(1, MAX_WORKERS), default=1,
                        help=f"collector processes (MultiAsyncCollector if > 1; at most {MAX_WORKERS})")
    parser.add_argument("--backend", choices=BACKENDS, default="process",
                        help="ray: the workers are Ray actors (pip install ray==2.60.0)")
    parser.add_argument("--ray_address", default=None, help="an existing Ray cluster (default RAY_ADDRESS, else a "
                        "local Ray on 127.0.0.1)")
    parser.add_argument("--envs", type=int_in(1, MAX_ENVS), default=DEFAULT_NUM_ENVS,
                        help="humanoids each process steps together (one batched env; the data do not depend on it; "
                        f"at most {MAX_ENVS})")
    parser.add_argument("--verify_weights", action="store_true",
                        help="collect nothing: replay every episode of each collected skill with the expert that "
                        "acts now; record its weights' digest in the card if they match the stored ones bit for bit")
    settings, args = parser.parse_or_exit(sys.argv[1:] if argv is None else argv)
    if args.verify_weights:
        if settings != CollectConfig():
            sys.exit("collect: --verify_weights replays the settings the card records; give only --out and --skills")
        verify_card(args.out, args.skills)
        return
    args.out.mkdir(parents=True, exist_ok=True)
    config = asdict(settings)
    start = time.perf_counter()
    for skill in args.skills:
        try:
            ray_init = ray_init_config(args.ray_address, num_cpus=args.workers) if args.backend == "ray" else None
            entry = collect_skill(args.out, skill, config, workers=args.workers, num_envs=args.envs,
                                  backend=args.backend, ray_init=ray_init)
        except (DiskFullError, FolderLockedError, CorruptFileError, ValueError, OSError, RuntimeError) as err:
            # a full disk, a locked --out, a corrupt card or settings that conflict with it: one line, exit 1
            sys.exit(f"collect: {str(err).splitlines()[0] if str(err) else type(err).__name__}")
        print(f"{skill:10s} {entry['num_steps']:6d} steps  falls {entry['falls']:3d}/{settings.episodes}  "
              f"mean reward {entry['mean_reward']:.3f}  root assist {entry['mean_root_assist_force_N']:.0f} N")
    print(f"collected {len(args.skills)} skill(s) in {time.perf_counter() - start:.1f} s -> {args.out}")


if __name__ == "__main__":
    main()
