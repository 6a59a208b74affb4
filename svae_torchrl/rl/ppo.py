"""PPO fine-tuning of the humanoid's imitation experts in mjhumanoid, with TorchRL: DeepMimic's pre-trained actors
continued under MuJoCo's contacts, or new ones.

DeepMimic's actors were trained in Bullet; under MuJoCo's contacts they drift off the clip (the walk loses
heading) and keep less of the reward, as its world-frame root and end-effector terms decay (the figures are in
docs/training-experts.md). This module continues DeepMimic's own PPO in mjhumanoid, from the pre-trained actor
and critic. Where each value of the recipe comes from:

- DeepMimic's agent file (``ct_agent_humanoid_ppo.txt``): batches of 4096 steps (``BatchSize``) in minibatches of
  256 (``MiniBatchSize``), ratio clip 0.2 (``RatioClip``), discount 0.95 (``Discount``), GAE lambda 0.95
  (``TDLambda``), advantages normalised over the exploratory steps and clipped to 4 standard deviations
  (``NormAdvClip``). Its exploration: at each step, with probability ``exploration_rate`` (0.2, its
  ``ExpParamsEnd`` rate: the end of its annealing, which the shipped policies were last trained under), an action
  sampled from a Gaussian around the actor's mean with the fixed std ``0.05 a_norm.std`` (its ``Noise``,
  :data:`mjhumanoid.experts.EXPLORATION_NOISE`), else the mean itself; the actor's minibatches are drawn from the
  exploratory steps only, the critic's from all steps. Its episodes: RSI, ended by a fall, and, for a clip that
  does not loop (kick), where the clip ends.
- Ours: Adam at 1e-5 (actor) / 1e-4 (critic) for 4 epochs (``critic_epochs`` sets the critic's apart), where
  DeepMimic has momentum SGD at 2.5e-6 / 0.01, one epoch and actor weight decay, and a few iterations
  (``critic_warmup``) that fit only the critic to the new dynamics before the actor moves.
- TorchRL's: ``GAE`` and ``ClipPPOLoss``, and the collector: a ``MultiSyncCollector`` whose workers each step
  ``envs_per_worker`` humanoids as one batched env (:func:`svae_torchrl.rl.envs.make_batched_env`, the actor's
  forward batched over them), each worker playing its own seeded episodes; with ``backend="ray"`` the workers are
  Ray actors (TorchRL's ``Collector(backend="ray")``, weights sent by its ``RayWeightSyncScheme``) with the same
  episodes and seeds, so the batches are the process workers' (tested).

``init_from`` says where the actor and critic start: ``"deepmimic"`` (the skill's own DeepMimic actor and
critic), ``"deepmimic:SKILL"`` (another skill's, for a clip DeepMimic ships no policy for), or
``"residual:SKILL"`` (a :class:`~mjhumanoid.experts.residual_policy.ResidualPolicy`: the clip tracker's action
plus a correction network that starts at zero, its hidden layers and the critic from SKILL's). ``init_actor`` /
``init_critic`` then load state-dict files into those networks (a run's ``best.pt``, a shipped expert's ``.pt``;
a run's ``checkpoint.pt`` gives its last actor or critic), to continue from a selected actor in a new run.

``min_reward`` > 0 adds an early termination on tracking failure to the training episodes: one ends, as a fall
does, at a step whose imitation reward is below it (:class:`~mjhumanoid.vector.VectorImitation`), and the log's
falls count those ends too. It is for clips whose fall contacts are off (roll), where a failed attempt otherwise
plays out the rest of the episode; the evaluations run to the horizon as before.

``start_band`` (LO, HI, SHARE) starts that share of the training episodes at a clip phase drawn uniformly from
[LO, HI] (:class:`~svae_torchrl.rl.envs.BatchedImitationEnv`), the rest where RSI puts them: training on a hard
part of the clip (backflip's take-off) more often than RSI would. Evaluations keep their starts.

Every ``eval_interval`` iterations the deterministic (mean) actor runs ``eval_seconds`` from phase 0 and from
``eval_random_starts`` seeded clip times; a run's reward is summed and divided by the full horizon, so a fall
costs the reward it forfeits. The actor with the best mean over the random starts is kept: phase 0, the setting
of the transfer target, is logged but held out of the selection. ``select_from`` > 0 makes only the evaluations
from that iteration on candidates (the first of them is kept whatever its score): a continuation whose curriculum
trades a little of the score for what the score's starts seldom test (``start_band``) then ships one of its own
actors, under a rule fixed before the run.

    result = finetune(FinetuneConfig(skill="walk", iterations=40, out_dir="runs/finetune_walk"))
"""

from __future__ import annotations

import argparse
import copy
import csv
import functools
import io
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import Tensor, nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.weight_update import RayWeightSyncScheme, SharedMemWeightSyncScheme
from tqdm import tqdm

import mjhumanoid
from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts import EXPLORATION_NOISE, SKILLS, DeepMimicCritic, DeepMimicPolicy
from mjhumanoid.experts.residual_policy import ResidualPolicy
from svae_torchrl import keys
from svae_torchrl.arg_types import finite_float, one_of
from svae_torchrl.checkpoint import (
    check_finite,
    global_rng_state,
    load_checkpoint,
    save_checkpoint,
    set_global_rng_state,
)
from svae_torchrl.config_cli import (
    ConfigParser,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveInt,
    check_fields,
)
from svae_torchrl.rl.envs import check_start_band, make_worker_env
from svae_torchrl.rl.ray_backend import BACKENDS, UNBOUNDED_FRAMES, ray_init_config
from svae_torchrl.safe_files import atomic_write_bytes, atomic_write_json, atomic_write_text, sha256_of

__all__ = ["EXPLORATORY", "ExplorationGate", "FinetuneConfig", "FinetuneResult", "GaussianHead",
           "SeededWorkerCollector", "evaluate_policy", "finetune", "initial_networks", "make_actor", "make_critic"]

EXPLORATORY = "exploratory"  # bool [..., 1]: the step's action was sampled, not the mean
CHECKPOINT = "checkpoint.pt"  # the run's resumable state, in out_dir
_EVAL_STREAM = 7  # seed stream of the evaluation start times
_EPISODES_PER_WORKER = 1_000_000  # length of each worker's episode schedule: far more than any run plays

Backend = Annotated[str, one_of(BACKENDS, "backend")]


def _within(what: str, inside: Callable[[float], bool]) -> Callable[[str], float]:
    """An argparse type (and config validator) for a finite number that ``inside`` accepts; a usage error saying
    it expected ``what`` otherwise, as :mod:`svae_torchrl.arg_types`' types give."""

    def check(text: str) -> float:
        value = finite_float(text)
        if not inside(value):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    check.__name__ = what  # argparse names the type in some messages
    return check


ClosedUnit = Annotated[float, _within("a number in [0, 1]", lambda v: 0 <= v <= 1)]  # discounts, GAE's lambda
OpenUnit = Annotated[float, _within("a number in (0, 1)", lambda v: 0 < v < 1)]  # the PPO ratio clip
ExplorationRate = Annotated[float, _within("a number in (0, 1]", lambda v: 0 < v <= 1)]
# Adam's step size: above 1 every update overshoots the weights' own scale (ours are 1e-6 .. 1e-4)
LearningRate = Annotated[float, _within("a number in [0, 1]", lambda v: 0 <= v <= 1)]
# Advantages are normalised, so a clip of more than 1e3 standard deviations clips nothing: a typo, not a choice
AdvantageClip = Annotated[float, _within("a number in (0, 1000]", lambda v: 0 < v <= 1e3)]
# Exploration std in a_norm.std units (DeepMimic's 0.05): at 10 the sampled PD targets are noise, not a policy
Noise = Annotated[float, _within("a number in (0, 10]", lambda v: 0 < v <= 10)]
# An episode's simulated seconds (ours are 10): an hour at most, so that evaluating a policy that never falls ends
EpisodeSeconds = Annotated[float, _within("a number of seconds in (0, 3600]", lambda v: 0 < v <= 3600)]


# The config ------------------------------------------------------------------------------------------------------


@dataclass
class FinetuneConfig:
    """Settings of one fine-tuning run, each a ``svae-finetune`` flag: DeepMimic's (ct_agent_humanoid_ppo.txt) for
    the batch, minibatch, clip, discount, lambda, exploration and advantage clip; the optimiser's are ours (see
    the module doc)."""

    skill: str = "walk"  # the clip to imitate (a name of mjhumanoid.catalogue)
    init_from: str = "deepmimic"  # "deepmimic", "deepmimic:SKILL" or "residual:SKILL" (see the module doc)
    init_actor: str = ""  # a state-dict file loaded into init_from's actor (a run's best.pt); empty: none
    init_critic: str = ""  # the same for its critic (a run's checkpoint.pt: its last critic)
    iterations: PositiveInt = 40  # PPO iterations: each collects one batch and updates on it
    frames_per_batch: PositiveInt = 4096  # DeepMimic's BatchSize
    workers: PositiveInt = 2  # collector workers (processes, or Ray actors)
    backend: Backend = "process"  # process (local worker processes) or ray (Ray actors; pip install ray==2.60.0)
    ray_address: str = ""  # the ray backend's cluster (HOST:PORT of its head, or auto on one of its nodes); empty:
    # RAY_ADDRESS, else a local Ray on 127.0.0.1
    envs_per_worker: PositiveInt = 16  # humanoids each worker steps together (one batched env)
    epochs: PositiveInt = 4  # the actor's passes over each batch
    critic_epochs: PositiveInt = 4  # the critic's
    minibatch: PositiveInt = 256  # DeepMimic's MiniBatchSize
    actor_lr: LearningRate = 1e-5  # Adam
    critic_lr: LearningRate = 1e-4  # Adam
    critic_warmup: NonNegativeInt = 2  # iterations that update only the critic
    clip_epsilon: OpenUnit = 0.2  # DeepMimic's RatioClip
    gamma: ClosedUnit = 0.95  # DeepMimic's Discount
    lmbda: ClosedUnit = 0.95  # DeepMimic's TDLambda
    noise: Noise = EXPLORATION_NOISE  # exploration std in units of a_norm.std
    exploration_rate: ExplorationRate = 0.2  # DeepMimic's ExpParamsEnd Rate: fraction of steps that explore
    advantage_clip: AdvantageClip = 4.0  # DeepMimic's NormAdvClip, in standard deviations
    time_limit: EpisodeSeconds = 10.0  # s per training episode
    min_reward: NonNegativeFloat = 0.0  # > 0: a training episode also ends, as a fall, at a step rewarded less
    start_band: tuple[float, ...] = ()  # LO,HI,SHARE: that share of training episodes starts at a phase in [LO, HI]
    eval_interval: PositiveInt = 2  # iterations between evaluations
    eval_seconds: EpisodeSeconds = 10.0  # s per evaluation run
    eval_random_starts: PositiveInt = 6  # seeded clip times evaluated besides phase 0: the selection score
    select_from: NonNegativeInt = 0  # first iteration whose actor may be selected (0: the starting actor too)
    seed: NonNegativeInt = 0  # of the learner's minibatches, the workers' episodes and exploration, the eval starts
    out_dir: str = "runs/finetune"  # where the run writes best.pt, last.pt, log.csv, card.json and checkpoint.pt
    checkpoint_interval: PositiveInt = 10  # iterations between checkpoints (and at the last one)
    resume: bool = False  # continue from out_dir/checkpoint.pt
    progress: bool = True  # show a progress bar

    def __post_init__(self) -> None:
        check_fields(self)
        if self.skill not in load_catalogue():
            raise ValueError(f"unknown skill {self.skill!r}")
        kind, _, source = self.init_from.partition(":")
        source = source or self.skill
        if kind not in ("deepmimic", "residual") or (kind == "residual" and ":" not in self.init_from):
            raise ValueError(f"init_from must be 'deepmimic', 'deepmimic:SKILL' or 'residual:SKILL', "
                             f"got {self.init_from!r}")
        if source not in SKILLS:
            raise ValueError(f"init_from {self.init_from!r}: DeepMimic ships actors for {', '.join(SKILLS)} only")
        if not self.resume:  # a resumed run takes its weights from its checkpoint (a new one checks in finetune)
            _check_init_files(self)
        if self.frames_per_batch % (self.workers * self.envs_per_worker):
            raise ValueError(f"frames_per_batch ({self.frames_per_batch}) must divide among {self.workers} workers x "
                             f"{self.envs_per_worker} envs")
        if not self.min_reward < 1:
            raise ValueError(f"min_reward must be below 1 (the imitation reward's most), got {self.min_reward}")
        check_start_band(self.start_band)
        if self.select_from > self.iterations:
            raise ValueError(f"select_from ({self.select_from}) is past iterations ({self.iterations}): no actor "
                             "could be selected")


# The networks: the actor and critic init_from names, the actor's Gaussian, DeepMimic's exploration ----------------


def _check_init_files(config: FinetuneConfig) -> None:
    for name in ("init_actor", "init_critic"):
        path = getattr(config, name)
        if path and not Path(path).is_file():
            raise ValueError(f"{name} {path!r} is not a file")


def init_file_digests(config: FinetuneConfig) -> dict[str, str]:
    """``{"init_actor_sha256": ..., "init_critic_sha256": ...}`` of the state-dict files the config names."""
    _check_init_files(config)
    return {f"{name}_sha256": sha256_of(Path(path).read_bytes()) for name in ("init_actor", "init_critic")
            if (path := getattr(config, name))}


def initial_networks(config: FinetuneConfig, *, load_files: bool = True) -> tuple[DeepMimicPolicy, DeepMimicCritic]:
    """The actor and critic ``config.init_from`` names, before any training; with ``load_files``, the
    ``init_actor`` / ``init_critic`` state dicts loaded into them (a resumed run, whose checkpoint holds the
    weights, need not have those files)."""
    kind, _, source = config.init_from.partition(":")
    source = source or config.skill
    actor, critic = DeepMimicPolicy.from_skill(source), DeepMimicCritic.from_skill(source)
    if kind == "residual":
        actor = ResidualPolicy.for_clip(load_catalogue()[config.skill].clip, warm_start=actor)
    if load_files:
        _check_init_files(config)
    for network, path, entry in ((actor, config.init_actor, "policy"), (critic, config.init_critic, "critic")):
        if path and load_files:
            state = torch.load(path, map_location="cpu", weights_only=True)
            if "iteration" in state and entry in state:  # a run's checkpoint.pt: its last actor or critic
                state = state[entry]
            try:
                network.load_state_dict(state)
            except RuntimeError as err:  # other keys or shapes: say which network init_from built
                raise ValueError(f"{path} does not fit the {type(network).__name__} of init_from "
                                 f"{config.init_from!r}: {err}") from None
    return actor, critic


class GaussianHead(nn.Module):
    """DeepMimic's stochastic policy: ``(loc, scale)`` = (the actor's mean action, a fixed per-dim std)."""

    scale: Tensor

    def __init__(self, policy: DeepMimicPolicy, noise: float = EXPLORATION_NOISE) -> None:
        super().__init__()
        self.policy = policy
        self.register_buffer("scale", noise * policy.action_std.detach().clone())

    def forward(self, state: Tensor) -> tuple[Tensor, Tensor]:
        loc = self.policy(state)
        return loc, self.scale.expand_as(loc)


def make_actor(policy: DeepMimicPolicy, noise: float = EXPLORATION_NOISE) -> ProbabilisticActor:
    """The TorchRL actor: samples ``"action"`` ~ N(policy(state), (noise a_norm.std)^2) and its log-prob."""
    head = TensorDictModule(GaussianHead(policy, noise), in_keys=[keys.STATE], out_keys=["loc", "scale"])
    return ProbabilisticActor(head, in_keys=["loc", "scale"], out_keys=[keys.ACTION],
                              distribution_class=IndependentNormal, return_log_prob=True)


def make_critic(critic: DeepMimicCritic) -> ValueOperator:
    """The TorchRL value network: writes ``"state_value"`` from ``"state"``."""
    return ValueOperator(critic, in_keys=[keys.STATE])


class ExplorationGate(nn.Module):
    """DeepMimic's exploration rate: keeps the sampled action with probability ``rate``, else takes the mean,
    and says which it did (``EXPLORATORY``)."""

    def __init__(self, rate: float) -> None:
        super().__init__()
        self.rate = float(rate)

    def forward(self, loc: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        explore = torch.rand(loc.shape[:-1] + (1,), device=loc.device) < self.rate
        return torch.where(explore, action, loc), explore


# The collector: seeded workers playing their own episodes, acting with the learner's weights ----------------------


class SeededWorkerCollector(Collector):
    """A Ray actor's collector, seeded as TorchRL seeds a process worker: its env, then torch's and numpy's global
    generators (the exploration draws from torch's), then a reset, so its batches are the process worker's."""

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        out = super().set_seed(seed, static_seed=static_seed)
        torch.manual_seed(seed)
        np.random.seed(seed)
        self.reset()
        return out


def _collector(config: FinetuneConfig, actor: ProbabilisticActor, generation: int) -> MultiSyncCollector | Collector:
    """Workers playing episodes of their own id shards (processes, or Ray actors), acting with ``actor`` through
    DeepMimic's exploration gate; each resume (``generation``) moves to unplayed ids. A batch is [workers,
    envs_per_worker, steps] whatever the backend."""
    gate = TensorDictModule(ExplorationGate(config.exploration_rate), in_keys=["loc", keys.ACTION],
                            out_keys=[keys.ACTION, EXPLORATORY])
    w, first = config.workers, generation * config.workers * _EPISODES_PER_WORKER
    env_fns = [functools.partial(make_worker_env, config.skill, num_envs=config.envs_per_worker, seed=config.seed,
                                 rsi=True, time_limit=config.time_limit, end_with_clip=True,
                                 min_reward=config.min_reward, start_band=config.start_band or None,
                                 episode_ids=range(first + i, first + w * _EPISODES_PER_WORKER, w)) for i in range(w)]
    policy = TensorDictSequential(actor, gate)
    if config.backend == "ray":
        # sync: one batch from every actor per iteration, stacked; between iterations no actor is collecting, so
        # update_policy_weights_() reaches every one before the next batch starts.
        collector = Collector(env_fns, policy, backend="ray", num_collectors=w, sync=True,
                              frames_per_batch=config.frames_per_batch, total_frames=UNBOUNDED_FRAMES,
                              weight_sync_schemes={"policy": RayWeightSyncScheme()}, backend_options={
                                  "ray_init_config": ray_init_config(config.ray_address or None, num_cpus=w),
                                  "remote_configs": {"num_cpus": 1}, "collector_class": SeededWorkerCollector,
                                  "collector_kwargs": {"auto_register_policy_transforms": False}})
        collector.update_policy_weights_()  # joins the actors to the weight sync, which sends the weights
    else:
        # num_threads: TorchRL would leave this process one thread per core not taken by a worker (one, on two
        # cores), but the update runs while the workers wait, so it keeps all of torch's threads
        collector = MultiSyncCollector(env_fns, policy, frames_per_batch=config.frames_per_batch, total_frames=-1,
                                       cat_results="stack", auto_register_policy_transforms=False,
                                       num_threads=torch.get_num_threads(),
                                       # workers see new weights only at update_policy_weights_(), never mid-step
                                       weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})
    collector.set_seed(config.seed + generation)
    return collector


def _policy_lag(batch: TensorDictBase, policy: nn.Module) -> float:
    """Largest gap between the mean actions the workers took at the first and last step of a batch [workers,
    envs, steps] and the learner's ``policy`` at the same states, computed as a worker did (one forward over its
    envs' rows), so that it is 0 exactly when they acted with the learner's weights (a forward over other rows
    rounds differently). Weights change only between batches, so those steps stand for the batch."""
    states, loc = batch[keys.STATE], batch["loc"]
    return max(float((loc[w, :, t] - policy(states[w, :, t])).abs().max())
               for w in range(batch.shape[0]) for t in {0, batch.shape[-1] - 1})


# The update: GAE, advantages normalised and clipped, the clipped PPO loss on the exploratory steps, the critic's --


def _objectives(config: FinetuneConfig, actor: ProbabilisticActor, value: ValueOperator) -> tuple[GAE, ClipPPOLoss]:
    """TorchRL's GAE (``gamma``, ``lmbda``; not normalised there: :func:`_normalise_advantage` does it as DeepMimic
    does) and clipped PPO loss (``clip_epsilon``, no entropy bonus, an L2 critic loss)."""
    advantage = GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=value, average_gae=False)
    # critic_coeff=None: the forward pass gives the actor's clipped objective only; the critic loss is taken
    # separately (loss_critic), on other minibatches.
    loss_fn = ClipPPOLoss(actor, value, clip_epsilon=config.clip_epsilon, entropy_bonus=False,
                          loss_critic_type="l2", critic_coeff=None)
    return advantage, loss_fn


def _advantages(batch: TensorDictBase, advantage: GAE, clip: float) -> TensorDictBase:
    """The batch flattened to its steps, with GAE's advantages and value targets, the advantages normalised and
    clipped (:func:`_normalise_advantage`)."""
    with torch.no_grad():
        advantage(batch)
    flat = batch.reshape(-1)
    _normalise_advantage(flat, clip)
    return flat


def _normalise_advantage(batch: TensorDictBase, clip: float) -> None:
    """DeepMimic's advantage normalisation: by the mean and std over the exploratory steps, clipped to +-clip."""
    adv = batch["advantage"]
    explored = batch[EXPLORATORY].reshape(adv.shape)
    sample = adv[explored] if bool(explored.any()) else adv
    batch["advantage"] = ((adv - sample.mean()) / sample.std().clamp(min=1e-8)).clamp(-clip, clip)


def _critic_pass(flat: TensorDictBase, loss_fn: ClipPPOLoss, critic_opt: torch.optim.Optimizer,
                 minibatch: int) -> list[tuple[float, float]]:
    """One epoch of the critic over minibatches of every step: (loss, explained variance) of each step taken."""
    steps = []
    for idx in torch.randperm(len(flat)).split(minibatch):
        loss, _, variance = loss_fn.loss_critic(flat[idx])
        critic_opt.zero_grad()
        loss.mean().backward()
        critic_opt.step()
        steps.append((loss.mean().item(), float(variance.mean()) if variance is not None else float("nan")))
    return steps


def _actor_pass(flat: TensorDictBase, explored: Tensor, loss_fn: ClipPPOLoss, actor_opt: torch.optim.Optimizer,
                minibatch: int) -> list[float]:
    """One epoch of the actor over minibatches of the ``explored`` steps only, as in DeepMimic: the clipped PPO
    objective of each step taken."""
    objectives = []
    for idx in explored[torch.randperm(len(explored))].split(minibatch):
        objective = loss_fn(flat[idx])["loss_objective"]
        actor_opt.zero_grad()
        objective.backward()
        actor_opt.step()
        objectives.append(objective.item())
    return objectives


def _update(flat: TensorDictBase, loss_fn: ClipPPOLoss, actor_opt: torch.optim.Optimizer,
            critic_opt: torch.optim.Optimizer, config: FinetuneConfig, *, actor_moves: bool) -> dict[str, float]:
    """The PPO update on a batch's steps: each epoch the critic's pass (``critic_epochs`` of them), then, where
    ``actor_moves`` (past ``critic_warmup``), the actor's (``epochs``). Its columns of the log."""
    explored = torch.nonzero(flat[EXPLORATORY].reshape(-1)).reshape(-1)
    critic_steps, objectives = [], []
    for epoch in range(max(config.epochs, config.critic_epochs)):
        if epoch < config.critic_epochs:
            critic_steps += _critic_pass(flat, loss_fn, critic_opt, config.minibatch)
        if actor_moves and epoch < config.epochs:
            objectives += _actor_pass(flat, explored, loss_fn, actor_opt, config.minibatch)
    return {"loss_objective": float(np.mean(objectives)) if objectives else float("nan"),
            "loss_critic": float(np.mean([loss for loss, _ in critic_steps])),
            "explained_variance": float(np.mean([explained for _, explained in critic_steps])),
            "critic_steps": len(critic_steps), "actor_steps": len(objectives)}


# Evaluation and selection: the mean actor from phase 0 and seeded starts; the best mean over those starts ---------


def evaluate_policy(policy: DeepMimicPolicy, skill: str, starts: list[float], seconds: float
                    ) -> list[tuple[float, float]]:
    """(time up in s, reward summed over the run / steps of its full horizon) of the mean action from each start:
    :func:`mjhumanoid.rollout.rollout` row by row, so each run is the single dm_control env's; the horizon is
    ``seconds``, or a non-looping clip's time left to its end if shorter."""
    from mjhumanoid.rollout import RowByRow, rollout

    runs = rollout(RowByRow(policy), load_catalogue()[skill].clip, starts, seconds)
    return [(run.time_up, run.reward) for run in runs]


def _eval_starts(config: FinetuneConfig) -> list[float]:
    cycle = mjhumanoid.load(load_catalogue()[config.skill].clip).task.clip.cycle_time
    rng = np.random.default_rng([config.seed, _EVAL_STREAM])  # not tools/transfer_policies.py's starts
    return [0.0] + [float(t) for t in rng.uniform(0.0, cycle, size=config.eval_random_starts)]


def _evaluation(policy: DeepMimicPolicy, config: FinetuneConfig, starts: list[float]) -> dict[str, float]:
    """Score (mean over the random starts), phase-0 reward and time up, and the shortest random-start run."""
    runs = evaluate_policy(policy, config.skill, starts, config.eval_seconds)
    return {"score": float(np.mean([r for _, r in runs[1:]])), "phase0_reward": runs[0][1], "phase0_up": runs[0][0],
            "min_up": min(up for up, _ in runs[1:])}


def _selects(config: FinetuneConfig, run: _RunState, iteration: int, score: float) -> bool:
    """Whether the actor evaluated at ``iteration`` with ``score`` replaces the selected one: a candidate
    (``select_from`` on) that scores higher, or the first candidate whatever its score."""
    return iteration >= config.select_from and (score > run.best_score or run.best_iteration < config.select_from)


# Checkpoint and resume, and the run's files -----------------------------------------------------------------------


#: Config fields a resumed run may change: how long it runs, how often it saves, what it shows, and where its
#: workers run (both backends play the same episodes with the same seeds and weights, so their batches are equal).
_RESUMABLE_CHANGES = ("iterations", "checkpoint_interval", "resume", "progress", "out_dir", "backend",
                      "ray_address")


#: Fields added since checkpoints were first written, and the value each had then, read off an older config.
_IMPLIED_BEFORE: dict[str, Callable[[dict], object]] = {"critic_epochs": lambda saved: saved["epochs"],
                                                        "init_actor": lambda saved: "",
                                                        "init_critic": lambda saved: "",
                                                        "min_reward": lambda saved: 0.0,
                                                        "start_band": lambda saved: (),
                                                        "select_from": lambda saved: 0}


#: Fields retired since checkpoints were first written (no shipped expert used them: the bfloat16 update and the
#: root-assist curriculum), and the value that turned each off: a checkpoint that holds one resumes only there.
_RETIRED = {"precision": "float32", "root_assist": 0.0, "root_assist_iterations": 0, "root_assist_max_falls": 0.0,
            "root_assist_position": True}


@dataclass
class _RunState:
    """What a checkpoint restores: the networks, optimisers, selection, log and random generators."""

    iteration: int
    generation: int  # times the run was started: its collector's episode-id shard and seed
    best_score: float
    best_state: dict
    rows: list[dict]
    evaluations: dict[int, dict[str, float]]
    best_iteration: int = 0
    wall_s: float = 0.0  # seconds of training so far, over every start of the run (evaluations included)
    init_digests: dict[str, str] = field(default_factory=dict)  # of the init files, hashed when they were loaded


def _write_state(path: Path, state: dict) -> None:
    """A state dict to ``path``, atomically (a reader never sees half a file)."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(path, buffer.getbuffer())


def _write_log(path: Path, rows: list[dict]) -> None:
    """The log rows as CSV, atomically (a link at ``path`` is replaced, never written through)."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(dict.fromkeys(k for row in rows for k in row)))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, text.getvalue())


def _save_checkpoint(path: Path, config: FinetuneConfig, run: _RunState, policy: nn.Module, critic: nn.Module,
                     actor_opt: torch.optim.Optimizer, critic_opt: torch.optim.Optimizer,
                     pretrained: nn.Module) -> None:
    save_checkpoint(path, {"config": asdict(config), "iteration": run.iteration, "generation": run.generation,
                           "best_score": run.best_score, "best_state": run.best_state,
                           "best_iteration": run.best_iteration, "rows": run.rows, "wall_s": run.wall_s,
                           "init_digests": run.init_digests,
                           "evaluations": {str(k): v for k, v in run.evaluations.items()},
                           "policy": policy.state_dict(), "critic": critic.state_dict(),
                           "actor_opt": actor_opt.state_dict(), "critic_opt": critic_opt.state_dict(),
                           "pretrained": pretrained.state_dict(), "rng": global_rng_state()})


def _saved_config(path: Path, saved: dict) -> dict:
    """A checkpoint's config as today's fields: the retired ones dropped where they were off (refused, naming the
    field, where not), the ones added since filled in with the value they had then."""
    saved = dict(saved)
    for name, off in _RETIRED.items():
        if name in saved and (value := saved.pop(name)) != off:
            raise ValueError(f"{path} was written with {name}={value!r}, an option that has been retired; resume "
                             "it with a checkout from before, or start a new --out_dir")
    return {**{k: implied(saved) for k, implied in _IMPLIED_BEFORE.items() if k not in saved}, **saved}


def _resume(path: Path, config: FinetuneConfig, policy: nn.Module, critic: nn.Module,
            actor_opt: torch.optim.Optimizer, critic_opt: torch.optim.Optimizer, pretrained: nn.Module) -> _RunState:
    """Restore the run (and ``pretrained``, the actor it began from) from the checkpoint at ``path``."""
    payload = load_checkpoint(path)
    saved, asked = _saved_config(path, payload["config"]), asdict(config)
    changed = sorted(k for k in asked if k not in _RESUMABLE_CHANGES and saved.get(k) != asked[k])
    if changed:
        settings = ", ".join(f"{k}={saved.get(k)!r}" for k in changed)
        raise ValueError(f"{path} was written with other settings ({settings}); resume with those, or start a new "
                         "--out_dir")
    if payload["iteration"] > config.iterations:
        raise ValueError(f"{path} is at iteration {payload['iteration']}, past --iterations {config.iterations}")
    for name in ("policy", "critic", "best_state"):
        check_finite(payload[name], f"{path}: {name}")
    policy.load_state_dict(payload["policy"])
    critic.load_state_dict(payload["critic"])
    actor_opt.load_state_dict(payload["actor_opt"])
    critic_opt.load_state_dict(payload["critic_opt"])
    set_global_rng_state(payload["rng"])
    if "pretrained" in payload:
        check_finite(payload["pretrained"], f"{path}: pretrained")
        pretrained.load_state_dict(payload["pretrained"])
    elif config.init_actor:  # written before the starting actor was kept: it is still in its file
        pretrained.load_state_dict(initial_networks(config)[0].state_dict())
    # Written before the digests were kept: the init files' digests now (they must still be there).
    digests = payload["init_digests"] if "init_digests" in payload else init_file_digests(config)
    return _RunState(payload["iteration"], payload["generation"] + 1, payload["best_score"], payload["best_state"],
                     payload["rows"], {int(k): v for k, v in payload["evaluations"].items()},
                     payload["best_iteration"], payload["wall_s"], digests)


def _write_card(path: Path, config: FinetuneConfig, run: _RunState, starts: list[float], policy: nn.Module) -> None:
    """The run's card: its command (the fields off their defaults), config, evaluation starts, init files'
    digests, and the starting and selected actors' evaluations."""
    atomic_write_json(path, {
        "skill": config.skill, "policy": type(policy).__name__,
        "command": "svae-finetune " + " ".join(
            f"--{k} {','.join(map(str, v)) if isinstance(v, tuple) else v}" for k, v in asdict(config).items()
            if v != getattr(FinetuneConfig, k)
            and k not in ("resume", "progress")),
        "config": asdict(config), "eval_starts": starts, "resumed": run.generation,
        **run.init_digests,
        "pretrained": run.evaluations[0], "best_iteration": run.best_iteration,
        "best": run.evaluations.get(run.best_iteration, run.evaluations[0]),
        "frames": config.iterations * config.frames_per_batch, "wall_s": run.wall_s,
    })


# The training loop ------------------------------------------------------------------------------------------------


@dataclass
class FinetuneResult:
    """What :func:`finetune` did: evaluations by iteration (0 = the pre-trained actor) and the files written."""

    evaluations: dict[int, dict[str, float]] = field(default_factory=dict)
    best_iteration: int = 0
    best_weights: Path | None = None
    last_weights: Path | None = None
    card: Path | None = None


def finetune(config: FinetuneConfig, networks: tuple[nn.Module, nn.Module] | None = None) -> FinetuneResult:
    """Train ``config.skill``'s actor from ``config.init_from`` (or from ``networks``: an actor, state -> mean
    action with an ``action_std`` buffer as :class:`DeepMimicPolicy` has, and a critic, state -> value, built by
    the caller, who passes the same ones again to resume; ``init_from``, ``init_actor`` and ``init_critic`` must
    then be left at their defaults); write ``best.pt`` (the best actor's state dict,
    for :meth:`load_finetuned`), ``last.pt`` (the final one), ``log.csv``, ``card.json`` and, every
    ``checkpoint_interval`` iterations, ``checkpoint.pt`` to ``config.out_dir``.

    With ``resume``, the run continues from ``checkpoint.pt``: networks, optimisers, selection, log and the
    learner's random generators as saved. The episodes the workers were playing are not saved: the resumed run's
    workers start new episodes (unplayed ids, a new seed), so a resumed run is a valid continuation of the same
    training, not a bit-exact replay of an uninterrupted one."""
    launched = time.perf_counter()
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = out / CHECKPOINT
    if checkpoint.exists() and not config.resume:
        raise ValueError(f"{checkpoint} exists: pass --resume true to continue that run, or use another --out_dir")
    resuming = config.resume and checkpoint.exists()
    # The networks, PPO's objectives and the optimisers; the starting actor, which drift is measured from.
    torch.manual_seed(config.seed)
    if networks is not None:
        if (config.init_from, config.init_actor, config.init_critic) != ("deepmimic", "", ""):
            raise ValueError("finetune was given its networks: leave init_from, init_actor and init_critic unset")
        policy, critic = networks
        digests = {}
    else:
        policy, critic = initial_networks(config, load_files=not resuming)
        digests = {} if resuming else init_file_digests(config)
    actor, value = make_actor(policy, config.noise), make_critic(critic)
    advantage, loss_fn = _objectives(config, actor, value)
    actor_opt = torch.optim.Adam(policy.parameters(), lr=config.actor_lr, fused=True)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=config.critic_lr, fused=True)
    pretrained = copy.deepcopy(policy)
    starts = _eval_starts(config)
    if resuming:
        run = _resume(checkpoint, config, policy, critic, actor_opt, critic_opt, pretrained)
    else:  # iteration 0: the starting actor's evaluation, selected until an actor beats it
        first = _evaluation(policy, config, starts)
        run = _RunState(0, 0, first["score"], copy.deepcopy(policy.state_dict()),
                        [{"iteration": 0, "frames": 0, **first}], {0: first}, init_digests=digests)
    wall_before = run.wall_s
    _write_state(out / "best.pt", run.best_state)  # a run stopped mid-way still has its selected actor
    collector = _collector(config, actor, run.generation) if run.iteration < config.iterations else None
    bar = tqdm(total=config.iterations, initial=run.iteration, desc=f"PPO {config.skill}", unit="it",
               disable=not config.progress)
    started = time.perf_counter()
    try:
        for iteration, batch in enumerate(collector if collector is not None else (), start=run.iteration + 1):
            collect_s = time.perf_counter() - started
            flat = _advantages(batch, advantage, config.advantage_clip)
            with torch.no_grad():  # did the workers act with the current weights? how far has the actor moved?
                policy_lag = _policy_lag(batch, policy)
                drift = float((flat["loc"] - pretrained(flat[keys.STATE])).abs().max())
            actor_moves = iteration > config.critic_warmup  # before: only the critic learns
            losses = _update(flat, loss_fn, actor_opt, critic_opt, config, actor_moves=actor_moves)
            collector.update_policy_weights_()
            row = {"iteration": iteration, "frames": iteration * config.frames_per_batch,
                   "exploratory": float(flat[EXPLORATORY].float().mean()),
                   "batch_reward": float(batch[keys.NEXT, "reward"].mean()),
                   "falls": int(batch[keys.NEXT, "terminated"].sum()), **losses,
                   "policy_lag": policy_lag, "drift_from_pretrained": drift, "collect_s": collect_s,
                   "update_s": time.perf_counter() - started - collect_s}
            if iteration % config.eval_interval == 0 or iteration == config.iterations:
                evaluation = _evaluation(policy, config, starts)
                run.evaluations[iteration] = evaluation
                row.update(evaluation)
                if _selects(config, run, iteration, evaluation["score"]):
                    run.best_score, run.best_state = evaluation["score"], copy.deepcopy(policy.state_dict())
                    run.best_iteration = iteration
                    _write_state(out / "best.pt", run.best_state)
            run.rows.append(row)
            run.iteration, run.wall_s = iteration, wall_before + time.perf_counter() - launched
            _write_log(out / "log.csv", run.rows)
            if iteration % config.checkpoint_interval == 0 or iteration == config.iterations:
                _save_checkpoint(checkpoint, config, run, policy, critic, actor_opt, critic_opt, pretrained)
            bar.set_postfix(reward=f"{row['batch_reward']:.3f}", score=f"{run.best_score:.3f}")
            bar.update(1)
            if iteration >= config.iterations:
                break
            started = time.perf_counter()
    finally:
        bar.close()
        if collector is not None:
            collector.shutdown()
    result = FinetuneResult(evaluations=run.evaluations, best_iteration=run.best_iteration,
                            best_weights=out / "best.pt", last_weights=out / "last.pt", card=out / "card.json")
    _write_state(result.last_weights, policy.state_dict())
    _write_card(result.card, config, run, starts, policy)
    return result


# The command line -------------------------------------------------------------------------------------------------


def install_run(run_dir: Path) -> Path:
    """Ship a finished run's best actor with :func:`mjhumanoid.experts.zoo.install`, after its held-out evaluation
    (:mod:`mjhumanoid.experts.evaluate`: 20 starts never used for selection), printed as a table."""
    from mjhumanoid.experts import zoo
    from mjhumanoid.experts.evaluate import evaluate_expert, fall_lines, markdown_table

    card = json.loads((run_dir / "card.json").read_text())
    if card["best_iteration"] == 0:
        raise ValueError(f"no iteration of {run_dir} beat the pre-trained actor; nothing installed")
    skill = card["skill"]
    held_out = evaluate_expert(skill, "deepmimic_finetuned", weights=run_dir / "best.pt", progress=True)
    print(markdown_table([held_out]))
    for line in fall_lines([held_out]):
        print(line)
    command = f"mjhumanoid-evaluate --skill {skill} --expert deepmimic_finetuned"
    target = zoo.install(run_dir, {"command": command, **held_out.summary()}, held_out.weights_sha256)
    print(f"installed {target} (iteration {card['best_iteration']} of {run_dir})")
    return target


def main(argv: list[str] | None = None) -> None:
    """``svae-finetune``: train (every :class:`FinetuneConfig` field is a flag, or a key of ``--config FILE``), and
    with ``--install`` ship the best actor; ``--install_from DIR`` ships a finished run without training.

        svae-finetune --skill walk --iterations 40 --out_dir runs/finetune_walk
        svae-finetune --skill kick --init_from residual:spinkick --exploration_rate 1 --actor_lr 5e-5 \\
            --iterations 1500 --out_dir runs/kick      # a clip DeepMimic ships no policy for
        svae-finetune --skill roll ... --min_reward 0.1   # episodes end where tracking is lost
        svae-finetune --skill backflip ... --start_band 0.33,0.39,0.9 --select_from 150   # a hard band
        svae-finetune ... --resume true                   # continue from out_dir/checkpoint.pt
        svae-finetune ... --backend ray [--ray_address HEAD:6379]   # the workers as Ray actors
        svae-finetune --install_from runs/finetune_walk   # ship a finished run's best actor
    """
    parser = ConfigParser(FinetuneConfig, prog="svae-finetune", description="Train an imitation policy in "
                          "mjhumanoid with TorchRL's PPO.")
    parser.add_argument("--install", action="store_true", help="ship the best actor in mjhumanoid/experts/finetuned")
    parser.add_argument("--install_from", type=Path, default=None, help="ship the best actor of a finished run")
    config, extra = parser.parse_or_exit(sys.argv[1:] if argv is None else argv)
    try:
        if extra.install_from is not None:
            install_run(extra.install_from)
            return
        result = finetune(config)
        for iteration, e in sorted(result.evaluations.items()):
            print(f"iteration {iteration:4d}: score {e['score']:.4f}  phase-0 reward {e['phase0_reward']:.4f} "
                  f"(up {e['phase0_up']:.2f} s)  shortest run {e['min_up']:.2f} s")
        print(f"best: iteration {result.best_iteration} -> {result.best_weights}")
        if extra.install:
            install_run(Path(config.out_dir))
    except ValueError as err:
        sys.exit(f"svae-finetune: {err}")


if __name__ == "__main__":
    main()
