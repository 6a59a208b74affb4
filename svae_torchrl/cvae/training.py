"""The training loop: fit the state normaliser to the demonstrations once; then sample a composition batch,
evaluate the objective, take an Adam step; log, evaluate and checkpoint at their intervals. Seeded end to end
and resumable exactly (see :mod:`svae_torchrl.checkpoint`).

    result = train(TrainConfig(objective="nonvariational_mi", steps=200, out_dir="runs/nvmi"))
"""

from __future__ import annotations

import argparse
import errno
import json
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.record.loggers import Logger, get_logger
from tqdm import tqdm

from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.physics import ACTION_SIZE, STATE_SIZE
from svae_torchrl import keys
from svae_torchrl.checkpoint import (
    check_finite,
    global_rng_state,
    load_checkpoint,
    save_checkpoint,
    set_global_rng_state,
)
from svae_torchrl.config_cli import ConfigError, ConfigParser
from svae_torchrl.cvae.batches import CompositionBatches, EpisodeWindows, SkillSplit, tracking_episodes
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.evaluate import EvalSet, evaluate, generation_score
from svae_torchrl.cvae.modules import (
    StateLayout,
    make_encoder_network,
    make_policy_network,
    make_state_decoder_network,
    make_variational_network,
)
from svae_torchrl.cvae.normalizer import StateNormalizer
from svae_torchrl.cvae.objectives import CompositionKLLoss, CVAELoss, NonVariationalMILoss, VariationalMILoss
from svae_torchrl.cvae.run_folder import (
    CHECKPOINT,
    FINAL_EVAL,
    LOG_GROUPS,
    LOGS,
    SELECTED,
    dataset_fingerprint,
    run_log_files,
    used_output,
)
from svae_torchrl.folder_lock import FolderLockedError, lock_folder
from svae_torchrl.rl.data import read_card
from svae_torchrl.safe_files import CorruptFileError, DiskFullError, atomic_write_text

# Fields a resumed run may change: they do not alter what is computed at a given step.
# out_dir and data are where the run and its dataset lie, not what they are (the dataset is compared by content).
_RESUMABLE_CHANGES = frozenset({"steps", "resume", "progress", "log_interval", "grad_share_interval",
                                "checkpoint_interval", "logger",
                                "overwrite", "out_dir", "data", "init_from"})  # init_from: read at step 0 only


@dataclass
class TrainResult:
    """What a call to :func:`train` did: the total loss at each step it ran, evaluations by step, checkpoint."""

    losses: dict[int, float] = field(default_factory=dict)
    evaluations: dict[int, dict[str, float]] = field(default_factory=dict)
    checkpoint: Path | None = None


class TrainingClock:
    """A run's training seconds summed over all its starts (each checkpoint carries those before it), so that a
    resumed run's cost is the whole computation it kept; None once a start's time is unknown (a checkpoint from
    before they were recorded)."""

    def __init__(self, before: float | None = 0.0) -> None:
        self.before, self.start = before, time.perf_counter()

    def seconds(self) -> float | None:
        return None if self.before is None else self.before + time.perf_counter() - self.start


def seed_everything(seed: int) -> None:
    """Seed torch, numpy and python's global generators (the window samplers are seeded by their sources)."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def state_layout(config: TrainConfig, state_dim: int) -> StateLayout | None:
    """DeepMimic's valid-state layout when ``config.valid_states`` (which needs 197-D states), else None."""
    if not config.valid_states:
        return None
    if state_dim != STATE_SIZE:
        raise ValueError(f"valid_states projects DeepMimic's {STATE_SIZE}-D states, but the data's states "
                         f"are {state_dim}-D; pass --valid_states false")
    return StateLayout.deepmimic()


def build_loss(config: TrainConfig, state_dim: int, action_dim: int, normalizer: StateNormalizer | None = None,
               delta_normalizer: StateNormalizer | None = None) -> CVAELoss:
    """The objective ``config.objective`` over freshly initialised networks of the configured sizes, all sharing
    ``normalizer``; the state decoder also gets ``delta_normalizer`` (when ``config.normalize_deltas``) and the
    valid-state layout (when ``config.valid_states``). The state normaliser defaults to the identity and the
    delta normaliser to (0, the state normaliser's std), so a checkpoint's fitted statistics always have a
    place to load (``fit_normalizer``, ``fit_delta_normalizer`` fit them)."""
    latent = config.latent_dim
    norm = {"normalizer": StateNormalizer(state_dim) if normalizer is None else normalizer}
    deltas = None
    if config.normalize_deltas:  # unfitted: deltas in state stds (mean 0), as without a delta normaliser
        deltas = delta_normalizer or _zero_mean_copy(norm["normalizer"])
    decoder = make_state_decoder_network(state_dim, latent, config.wavenet_config(), **norm,
                                         delta_normalizer=deltas, layout=state_layout(config, state_dim))
    nets = (make_encoder_network(state_dim, latent, config.encoder_config(), **norm), decoder,
            make_policy_network(state_dim, latent, action_dim, config.policy_config(), **norm))
    common = {"beta": config.beta, "reconstruct": config.reconstruct, "rollout_weight": config.rollout_weight,
              "rollout_noise": config.rollout_noise}
    mi = {"lmbda": config.lmbda, "tau_source": config.tau_source, "num_samples": config.num_samples, **common}
    if config.objective == "cvae":
        return CVAELoss(*nets, **common)
    if config.objective == "variational_mi":
        q_alpha = make_variational_network(state_dim, latent, action_dim, config.encoder_config(), **norm)
        return VariationalMILoss(*nets, q_alpha, **mi)
    if config.objective == "nonvariational_mi":
        return NonVariationalMILoss(*nets, **mi)
    return CompositionKLLoss(*nets, lmbda=config.lmbda, **common)


def _zero_mean_copy(normalizer: StateNormalizer) -> StateNormalizer:
    copy = StateNormalizer(normalizer.dim)
    copy.scale.copy_(normalizer.scale)
    return copy


def encoder_grad_shares(out: TensorDictBase, loss: CVAELoss) -> dict[str, float]:
    """Each ``loss_*`` term's share of the encoder's gradient: ||d term / d encoder|| over the sum of those
    norms (terms that do not reach the encoder get 0), keyed by the term's name without ``loss_``. Tells
    whether a weight means anything: a shaping term with a tiny share does not act (docs/code-notes.md#training)."""
    params = [p for p in loss.encoder_network.parameters() if p.requires_grad]
    norms = {}
    for key, value in out.items():
        if key.startswith("loss_"):
            grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True) \
                if value.requires_grad else ()
            norms[key[len("loss_"):]] = float(sum((g.pow(2).sum() for g in grads if g is not None),
                                                  torch.zeros(())).sqrt())
    total = sum(norms.values())
    return {name: norm / total if total > 0 else 0.0 for name, norm in norms.items()}


def load_trained(checkpoint: str | Path, state_dim: int, action_dim: int) -> tuple[CVAELoss, TrainConfig]:
    """The objective (networks and normaliser) of a training checkpoint, in eval mode, and its config."""
    state = load_checkpoint(Path(checkpoint))
    check_finite(state["model"], str(checkpoint))
    config = TrainConfig.from_dict(state["config"])
    loss = build_loss(config, state_dim, action_dim)
    loss.load_state_dict(state["model"])  # the fitted normalisers are buffers of the model
    return loss.eval(), config


def skill_episodes(config: TrainConfig, skill: str, skill_id: int) -> list[TensorDictBase]:
    """Every recorded episode of ``skill`` (``config.data``, :class:`svae_torchrl.rl.data.DemoWindows`), or else
    clip-tracking rollouts in mjhumanoid."""
    if config.data:
        try:
            from svae_torchrl.rl.data import DemoWindows
        except ImportError as err:
            raise RuntimeError(f"--data {config.data} needs svae_torchrl.rl.data.DemoWindows, which cannot be "
                               f"imported ({err}); leave --data empty to train on clip-tracking rollouts") from err
        return DemoWindows(config.data, skill, 1, seed=0).episodes()
    return tracking_episodes(load_catalogue()[skill].clip, skill_id=skill_id, num_episodes=config.tracking_episodes,
                             max_steps=config.tracking_steps, seed=config.seed + skill_id)


def skill_split(config: TrainConfig, skill: str, skill_id: int, window: int) -> SkillSplit:
    """``skill``'s episodes split by id (``split_seed``) into train / validation / test, falls cut."""
    return SkillSplit.from_episodes(skill, skill_episodes(config, skill, skill_id), window=window,
                                    test_fraction=config.test_fraction,
                                    validation_fraction=config.validation_fraction, seed=config.split_seed,
                                    fall_margin=config.fall_margin)


def make_batches(config: TrainConfig) -> CompositionBatches:
    """Window sources over the training split of the complex skill's and its subskills' episodes (recorded
    demonstrations under ``config.data``, else clip-tracking rollouts). Zero-shot (``train_on_complex`` off):
    the complex slot samples ``complex_window`` windows of the pooled subskill training episodes instead."""
    windows = (config.complex_window, *[config.subskill_window] * len(config.subskills))
    splits = {skill: skill_split(config, skill, i, window)
              for i, (skill, window) in enumerate(zip(config.skills(), windows, strict=True))}
    seeds = [config.seed + i for i in range(len(windows))]  # one sampler stream per skill
    sources = [EpisodeWindows(splits[skill].train, window, skill=skill, seed=seed)
               for skill, window, seed in zip(config.skills(), windows, seeds, strict=True)]
    if not config.train_on_complex:
        pooled = [e for skill in config.subskills for e in splits[skill].train]
        sources[0] = EpisodeWindows(pooled, config.complex_window, skill="pooled subskills (zero-shot)",
                                    seed=seeds[0])
    return CompositionBatches(sources[0], sources[1:], splits=splits)


def fit_normalizer(config: TrainConfig, batches: CompositionBatches) -> StateNormalizer:
    """Per-dimension mean and std of every state of the training demonstrations (all skills; the sources'
    ``episodes()``), or the identity when ``config.normalize_states`` is off."""
    normalizer = StateNormalizer(batches.state_dim)
    if not config.normalize_states:
        return normalizer
    sources = (batches.complex_source, *batches.subskill_sources)
    if not all(callable(getattr(s, "episodes", None)) for s in sources):
        raise ValueError("normalize_states needs sources with episodes(); pass --normalize_states false")
    states = torch.cat([e.get(keys.STATE) for s in sources for e in s.episodes()])
    return normalizer.fit_(states, min_std=config.state_std_floor)


def fit_delta_normalizer(config: TrainConfig, batches: CompositionBatches) -> StateNormalizer | None:
    """Per-dimension mean and std (floored at ``delta_std_floor``) of the deltas s_t+1 - s_t of every training
    transition (phase deltas wrapped when ``valid_states``), or None when ``config.normalize_deltas`` is off."""
    if not config.normalize_deltas:
        return None
    sources = (batches.complex_source, *batches.subskill_sources)
    if not all(callable(getattr(s, "episodes", None)) for s in sources):
        raise ValueError("normalize_deltas needs sources with episodes(); pass --normalize_deltas false")
    layout = state_layout(config, batches.state_dim)
    episodes = [e for s in sources for e in s.episodes()]
    states, next_states = (torch.cat([e.get(key) for e in episodes]) for key in (keys.STATE, keys.NEXT_STATE))
    deltas = next_states - states if layout is None else layout.difference(next_states, states)
    return StateNormalizer(batches.state_dim).fit_(deltas, min_std=config.delta_std_floor)


def make_eval_set(config: TrainConfig, batches: CompositionBatches, split: str = "test") -> EvalSet:
    """Evaluation windows from the ``split`` episodes of every skill (:attr:`CompositionBatches.splits`), with
    the control subskills' episodes of that split and the physics demo; sources built without splits (given
    by hand) are evaluated on their own episodes, which then are not held out."""
    if batches.splits is not None:
        splits = batches.splits
        complex_eps = getattr(splits[config.complex_skill], split)
        subskill_eps = [getattr(splits[s], split) for s in config.subskills]
        mean_state = torch.cat([e.get(keys.STATE) for e in splits[config.complex_skill].train]).mean(0)
    else:
        sources = (batches.complex_source, *batches.subskill_sources)
        if not all(callable(getattr(s, "episodes", None)) for s in sources):
            raise ValueError("evaluation needs sources with episodes(); set --eval_interval 0 to train without it")
        complex_eps, subskill_eps, mean_state = sources[0].episodes(), [s.episodes() for s in sources[1:]], None
    controls = [getattr(skill_split(config, s, len(config.skills()) + i, config.subskill_window), split)
                for i, s in enumerate(config.control_subskills)]
    physical = (batches.state_dim, batches.action_dim) == (STATE_SIZE, ACTION_SIZE)
    clip = load_catalogue()[config.complex_skill].clip if config.physics_eval and physical else None
    return EvalSet.from_episodes(complex_eps, subskill_eps, complex_window=config.complex_window,
                                 subskill_window=config.subskill_window, max_windows=config.eval_windows,
                                 wrong_subskill_episodes=controls, mean_state=mean_state, clip=clip)


def make_logger(config: TrainConfig) -> Logger:
    """TorchRL's ``config.logger`` logger (``torchrl.record.loggers.get_logger``) writing under ``out_dir/logs``.
    CSV: ``scalars/<name>.csv`` with rows ``step,value``, which a resumed run truncates to its checkpoint's step
    (:func:`_truncate_csv_logs`) and the reproduction reads."""
    try:
        return get_logger(config.logger, logger_name=config.out_dir, experiment_name="logs")
    except ImportError as err:  # tensorboard is optional
        raise RuntimeError(f"--logger {config.logger} needs a package that is not installed ({err}); "
                           "use --logger csv") from err


def train(config: TrainConfig, batches: CompositionBatches | None = None, *, stop_after: int | None = None
          ) -> TrainResult:
    """Train ``config.objective`` up to ``config.steps`` optimiser steps (from the checkpoint if ``config.resume``).

    ``batches``: the composition sampler (default :func:`make_batches`); ``stop_after``: return after that
    step as if killed there (for tests), without the final checkpoint. Holds ``out_dir``'s lock throughout; an
    ``out_dir`` holding an earlier run needs ``resume`` or ``overwrite``.
    """
    check_paths(config, data=batches is None)
    with lock_folder(config.out_dir):
        earlier = used_output(config.out_dir)
        if earlier and not (config.resume or config.overwrite):
            raise ValueError(f"{config.out_dir} holds an earlier run ({', '.join(earlier)}); pass --resume to "
                             "continue it or --overwrite to start afresh (deletes them), or use another --out_dir")
        return _train(config, batches, stop_after=stop_after)


def check_paths(config: TrainConfig, *, data: bool = True) -> None:
    """Refuse, with a :class:`ConfigError` naming the flag and the fix, path flags that cannot work, before
    anything is locked or written: an ``--out_dir`` that is (under) a file, ``--resume`` without a checkpoint,
    an ``--init_from`` that is no file and (when ``data``: the batches come from it) a ``--data`` that is no
    dataset or lacks a skill of the run."""
    out = Path(config.out_dir)
    existing = next((p for p in (out, *out.parents) if p.exists()), None)  # the nearest part that is there
    if existing is not None and not existing.is_dir():
        raise ConfigError(f"--out_dir {out}: {existing} is a file, not a folder; pass a folder path (missing "
                          "folders are created)")
    if config.resume and not (out / CHECKPOINT).is_file():
        raise ConfigError(f"--resume: there is no {out / CHECKPOINT} to continue; run without --resume to start "
                          "afresh (with --overwrite if the folder holds an earlier run's files)")
    if config.init_from and not config.resume and not Path(config.init_from).is_file():
        what = "a folder" if Path(config.init_from).is_dir() else "missing"
        raise ConfigError(f"--init_from {config.init_from} is {what}; pass the checkpoint file of a run "
                          f"(<run>/{CHECKPOINT} or <run>/{SELECTED})")
    if config.data and data:
        root = Path(config.data)
        if not root.is_dir():
            raise ConfigError(f"--data {root} is {'a file' if root.exists() else 'missing'}; pass a dataset "
                              "folder written by svae-collect, or leave --data empty to train on clip-tracking "
                              "rollouts")
        try:
            card = read_card(root)["skills"]
        except FileNotFoundError:
            raise ConfigError(f"--data {root} holds no dataset card: it is not a dataset written by svae-collect "
                              f"(collect one with: svae-collect --out {root} --skills {' '.join(config.skills())})"
                              ) from None
        missing = [s for s in (*config.skills(), *config.control_subskills) if s not in card]
        if missing:
            raise ConfigError(f"--data {root} has no demonstrations of {', '.join(missing)} (it holds "
                              f"{', '.join(sorted(card)) or 'none'}); collect them with svae-collect --out {root} "
                              f"--skills {' '.join(missing)}, or pick --complex_skill / --subskills among those")


def _init_weights(path: Path) -> dict[str, torch.Tensor]:
    """``--init_from``'s model weights, checked as a resume checks its checkpoint (digest, finite values) before
    any data is read."""
    model = load_checkpoint(path).get("model")
    if not isinstance(model, dict):
        raise CorruptFileError(f"--init_from {path} holds no model weights; pass a training checkpoint")
    check_finite(model, f"--init_from {path}")
    return model


def _load_init(path: Path, model: dict[str, torch.Tensor], loss: CVAELoss) -> None:
    """Load ``--init_from``'s weights, refused naming the file if they are another model's (size, objective)."""
    try:
        loss.load_state_dict(model)
    except RuntimeError as err:
        detail = next((line.strip() for line in str(err).splitlines()[1:] if line.strip()), str(err))
        raise ValueError(f"--init_from {path} holds another model than this config builds ({detail.rstrip('.')}); "
                         "pass the same --objective and model sizes as the run that wrote it") from None


def _train(config: TrainConfig, batches: CompositionBatches | None, *, stop_after: int | None) -> TrainResult:
    clock = TrainingClock()
    init = _init_weights(Path(config.init_from)) if config.init_from and not config.resume else None
    seed_everything(config.seed)
    batches = batches or make_batches(config)
    loss = build_loss(config, batches.state_dim, batches.action_dim, fit_normalizer(config, batches),
                      fit_delta_normalizer(config, batches))
    if init is not None:
        _load_init(Path(config.init_from), init, loss)  # bootstrap: pretrained weights
    optimiser = torch.optim.Adam(loss.parameters(), lr=config.lr)
    eval_set = make_eval_set(config, batches, "test") if config.eval_interval else None
    validation_set = make_eval_set(config, batches, "validation") if config.eval_interval else None
    path = Path(config.out_dir) / CHECKPOINT
    data_id = dataset_fingerprint(config.data, config.skills()) if config.data else ""
    start, clock.before = _restore(path, config, loss, optimiser, batches, data_id) if config.resume else (0, 0.0)
    if config.resume:
        _truncate_csv_logs(Path(config.out_dir), start)
    elif config.overwrite:  # only now, with the config and the data checked
        _remove_run_output(Path(config.out_dir))
    logger, result = make_logger(config), TrainResult(checkpoint=path)
    selection = Selection(Path(config.out_dir) / SELECTED, fresh=start == 0)

    def evaluate_and_log(step: int) -> None:
        result.evaluations[step] = evaluate(loss, eval_set, seed=config.seed)
        for name, value in result.evaluations[step].items():
            logger.log_scalar(f"eval/{name}", value, step=step)
        score = generation_score(loss, validation_set, on_subskills=not config.train_on_complex)
        logger.log_scalar("validation/generation_mse_normalized", score, step=step)
        selection.offer(step, score, loss)

    if start == 0 and eval_set is not None:
        evaluate_and_log(0)
    progress = tqdm(range(start + 1, config.steps + 1), initial=start, total=config.steps,
                    disable=not config.progress, desc=config.objective)
    for step in progress:
        out = loss(batches.sample(config.batch_size))
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        logging = bool(config.log_interval) and step % config.log_interval == 0
        measure = bool(config.grad_share_interval) and step % config.grad_share_interval == 0
        shares = encoder_grad_shares(out, loss) if measure else {}  # no draws: resumes stay exact
        optimiser.zero_grad()
        total.backward()
        if config.max_grad_norm:
            torch.nn.utils.clip_grad_norm_(loss.parameters(), config.max_grad_norm)
        optimiser.step()
        result.losses[step] = total.item()

        if logging:
            logger.log_scalar("train/loss", result.losses[step], step=step)
            for name, value in out.items():
                logger.log_scalar(f"train/{name}", value.item(), step=step)
            progress.set_postfix(loss=f"{result.losses[step]:.4g}")
        for name, share in shares.items():
            logger.log_scalar(f"train/grad_share/{name}", share, step=step)
        if eval_set is not None and step % config.eval_interval == 0:
            evaluate_and_log(step)
        if step == stop_after:
            return result
        if (config.checkpoint_interval and step % config.checkpoint_interval == 0) or step == config.steps:
            save_checkpoint(path, {"step": step, "config": config.to_dict(), "model": loss.state_dict(),
                                   "optimiser": optimiser.state_dict(), "rng": global_rng_state(),
                                   "sampler": batches.state_dict(), "data_fingerprint": data_id,
                                   "train_s": clock.seconds()})
    if eval_set is not None:
        write_final_evaluation(config, batches, loss, selection, eval_set, result.evaluations.get(config.steps))
    return result


class Selection:
    """Model selection on the validation split: the weights of the evaluation with the lowest validation
    generation MSE, kept in ``path`` (so a resumed run keeps its best), with their step and score."""

    def __init__(self, path: Path, *, fresh: bool) -> None:
        self.path = path
        if fresh:
            path.unlink(missing_ok=True)
        saved = load_checkpoint(path) if path.is_file() else None
        self.step = int(saved["step"]) if saved else None
        self.score = float(saved["validation_mse_normalized"]) if saved else float("inf")

    def offer(self, step: int, score: float, loss: CVAELoss) -> None:
        if score < self.score:
            self.step, self.score = step, score
            save_checkpoint(self.path, {"step": step, "validation_mse_normalized": score, "model": loss.state_dict()})

    def model(self) -> dict[str, torch.Tensor]:
        return load_checkpoint(self.path)["model"]


def write_final_evaluation(config: TrainConfig, batches: CompositionBatches, loss: CVAELoss, selection: Selection,
                           eval_set: EvalSet, last: dict[str, float] | None) -> Path:
    """``out_dir/final_eval.json``: the selected model's measures on the test windows (what the reproduction
    reports), the last step's beside them, the selection and each skill's split, falls and drops."""
    selected = build_loss(config, batches.state_dim, batches.action_dim)
    selected.load_state_dict(selection.model())
    splits = batches.splits or {}
    record = {
        "selected_step": selection.step, "validation_mse_normalized": selection.score,
        "selected_on": "complex" if config.train_on_complex else "subskills",
        "horizon": eval_set.horizon, "test_windows": len(eval_set.complex),
        "held_out": bool(splits) and all(s.held_out for s in splits.values()),
        "train_on_complex": config.train_on_complex, "init_from": config.init_from,
        "test": evaluate(selected, eval_set, seed=config.seed), "last_step_test": last,
        "splits": {skill: split.summary() for skill, split in splits.items()},
    }
    path = Path(config.out_dir) / FINAL_EVAL
    atomic_write_text(path, json.dumps(record, indent=1))  # a full disk leaves no torn record
    return path


def _restore(path: Path, config: TrainConfig, loss: CVAELoss, optimiser: torch.optim.Optimizer,
             batches: CompositionBatches, data_id: str) -> tuple[int, float | None]:
    """Load the checkpoint into the model, optimiser, generators and sampler; returns its step and the training
    seconds before it (None: a checkpoint from before they were recorded)."""
    state = load_checkpoint(path)
    if state.get("data_fingerprint") != data_id:
        raise ValueError(f"{path} was trained on another dataset than --data {config.data!r} (its files' checksums "
                         "differ); resume with the dataset it was trained on")
    saved = TrainConfig.from_dict(state["config"])
    changed = {k for k, v in config.to_dict().items() if saved.to_dict()[k] != v} - _RESUMABLE_CHANGES
    if changed:
        raise ValueError(f"{path} was written with a different config: {sorted(changed)} differ "
                         f"({', '.join(f'{k}={saved.to_dict()[k]!r}' for k in sorted(changed))})")
    step = state["step"]
    if not isinstance(step, int) or isinstance(step, bool) or not 0 <= step <= config.steps:
        raise ValueError(f"{path} is at step {step!r}: a resumable step is an integer in 0..--steps {config.steps}")
    check_finite(state["model"], str(path))
    loss.load_state_dict(state["model"])
    optimiser.load_state_dict(state["optimiser"])
    set_global_rng_state(state["rng"])
    batches.load_state_dict(state["sampler"])
    return int(state["step"]), state.get("train_s")


def _remove_run_output(out_dir: Path) -> None:
    """``--overwrite``: delete what a run wrote (:data:`~svae_torchrl.cvae.run_folder.RUN_OUTPUT`: its
    checkpoints, final evaluation and log files) and the log folders left empty; anything else stays."""
    for name in (CHECKPOINT, SELECTED, FINAL_EVAL):
        (out_dir / name).unlink(missing_ok=True)
    for log in run_log_files(out_dir):
        log.unlink()
    logs = out_dir / LOGS  # then the folders the logger made, where they are left empty (deepest first)
    groups = [logs / "scalars" / group for group in LOG_GROUPS]
    made = [*(p for g in groups if g.is_dir() for p in g.rglob("*")), *groups, logs / "scalars", logs / "videos",
            logs / "texts", logs]
    for folder in sorted(made, key=lambda p: len(p.parts), reverse=True):
        if folder.is_dir() and not folder.is_symlink() and not any(folder.iterdir()):
            folder.rmdir()


def _truncate_csv_logs(out_dir: Path, step: int) -> None:
    """Drop CSV rows logged after ``step`` (written by a run killed after its last checkpoint): the resumed
    run logs those steps again. Only the run's own CSV files (:func:`run_log_files`) are rewritten."""
    for csv in (p for p in run_log_files(out_dir) if p.suffix == ".csv"):
        rows = csv.read_text(errors="replace").splitlines(keepends=True)
        whole = [r for r in rows if r.endswith("\n") and r.split(",", 1)[0].isdigit()]  # a cut last line goes
        atomic_write_text(csv, "".join(r for r in whole if int(r.split(",", 1)[0]) <= step))


_EXAMPLES = """examples:
  python -m svae_torchrl.cvae.training --objective nonvariational_mi --steps 300 --out_dir runs/nvmi
  python -m svae_torchrl.cvae.training --out_dir runs/nvmi --steps 600 --resume    # continue exactly where it stopped
  python -m svae_torchrl.cvae.training --config runs/nvmi/config.json --seed 1 --out_dir runs/nvmi_s1
  python -m svae_torchrl.cvae.training --data demos/ --objective variational_mi    # recorded demonstrations

--config reads a JSON or TOML file of TrainConfig fields (svae_torchrl/cvae/config.py; the reproduction writes one per
run); flags given with it override it. Writes out_dir/checkpoint.pt, selected.pt and final_eval.json (with
evaluations) and TorchRL CSV logs under out_dir/logs/scalars/ (train/*.csv every log_interval, eval/*.csv and
validation/*.csv every eval_interval); a folder holding any of them needs --resume or --overwrite (which deletes
only those files).
"""


def config_parser(prog: str | None = None) -> ConfigParser[TrainConfig]:
    """The training command line: a flag per TrainConfig field and ``--config FILE``."""
    return ConfigParser(TrainConfig, prog=prog, epilog=_EXAMPLES,
                        formatter_class=argparse.RawDescriptionHelpFormatter,
                        description="Train the trajectory CVAE with one of the paper's objectives (or ours).")


def main(argv: list[str] | None = None, prog: str | None = None) -> None:
    """The command line: a usage error exits 2 before anything is written; a run that cannot start or go on (a
    locked or used folder, a refused resume, a full disk) exits 1 with the reason; else train and print the last
    loss, the evaluations and the checkpoint."""
    parser = config_parser(prog or "svae-train")
    config, _ = parser.parse_or_exit(sys.argv[1:] if argv is None else argv)
    try:
        check_paths(config)
    except ConfigError as err:
        argparse.ArgumentParser.error(parser, str(err))  # a usage error, as parse_or_exit prints one (exit 2)
    except (ValueError, OSError) as err:  # a damaged dataset card
        sys.exit(f"train: {err}")
    try:
        result = train(config)
    except (ValueError, FolderLockedError, DiskFullError) as err:
        sys.exit(f"train: {err}")
    except OSError as err:  # e.g. the CSV logger's own write on a full disk
        if err.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        again = ("--resume" if (Path(config.out_dir) / CHECKPOINT).is_file()
                 else "--overwrite (no checkpoint was saved yet, so there is nothing to resume)")
        sys.exit(f"train: no space left on the device ({err}); free some space and rerun with {again}")
    last = max(result.losses) if result.losses else None
    if last is not None:
        print(f"step {last}: loss {result.losses[last]:.6g}")
    for step, metrics in sorted(result.evaluations.items()):
        print(f"eval step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()))
    print(f"checkpoint: {result.checkpoint}")


if __name__ == "__main__":
    main(sys.argv[1:], prog="python -m svae_torchrl.cvae.training")
