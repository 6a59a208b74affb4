"""Learning speed where the paper claims it (issue 35, item 4): PPO on the complex skill, started from each
objective's subskill-trained policy, against the same network from scratch and the z-free policy fitted on the
same subskills.

The paper's aim is a latent space, cultivated on easy subskills, that "accelerates imitation learning of complex,
hard-to-learn skills". Here that is measured in physics, on the complex skill, in frames. Per (task, seed) of the
paper protocol's runs (VAEs trained on the subskills only, one per objective):

- each objective's policy decoder is fitted for closed loop on the **subskills** (DART + DAgger,
  :mod:`svae_torchrl.reproduce.policy_dagger`: nothing of the complex skill is seen), and becomes a PPO actor with
  z held at the complex skill's **composed** z (the sum of its subskills' mean embeddings: the paper's claim made
  an initial condition). z is held, not learned by a high-level policy over z with the decoder frozen, because the
  closed-loop stage found the policy's actions barely depend on z (the z-free policy tracks as well as own z,
  docs/closed-loop.md): a high-level policy would have little to move, and the question is whether the whole
  subskill-trained policy is a better start;
- ``zfree_bc``: the same network fitted the same way on the same subskills with z at zero (does pre-training on the
  subskills help, whatever the latent space?);
- ``scratch``: the same network, fresh seeded weights, z at zero (the dataset's state normaliser kept).

Every contender trains with the project's PPO (:func:`svae_torchrl.rl.ppo.finetune`, DeepMimic's recipe: RSI, early
termination, its reward, exploration noise 0.05 a_norm std) for the same frame budget, with the same fresh critic
(DeepMimic's critic shape at 256-256 units, seeded, its state and value normalisation read from the skill's
DeepMimic critic) and the same evaluation starts: every ``eval_interval`` iterations the mean action from
``eval_starts`` seeded clip times for ``eval_seconds``, scored as reward summed over the run / steps of its full
horizon (a fall forfeits the rest). The shipped expert is scored from the same starts; a contender reaches the
target at the first evaluation scoring ``target`` (0.8) times the expert's. Runs that never reach it within the
budget are censored (``frames_to_target`` None) and compared by the area under their curve instead.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from mjhumanoid.experts import DeepMimicCritic
from mjhumanoid.experts.acting import expert_actor
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.objectives import CVAELoss
from svae_torchrl.reproduce.closed_loop import composed_latent
from svae_torchrl.reproduce.policy_dagger import DaggerConfig, finetune_policy, held_out_seeds, training_skills
from svae_torchrl.reproduce.presets import LearningSpeedSpec, default_expert, parse_expert
from svae_torchrl.rl.ppo import FinetuneConfig, evaluate_policy, finetune
from svae_torchrl.safe_files import read_json

__all__ = ["BASELINES", "LatentPolicy", "contender_curve", "fresh_critic", "learning_speed_job", "starting_policies"]

BASELINES = ("zfree_bc", "scratch")
CRITIC_SIZES = (256, 256)


class LatentPolicy(nn.Module):
    """The CVAE's policy decoder as a PPO actor: state -> pi's mean action with z held at ``z``; ``action_std``
    (DeepMimic's a_norm std) scales the exploration noise as it does for DeepMimic's actors."""

    z: Tensor
    action_std: Tensor

    def __init__(self, loss: CVAELoss, z: Tensor, action_std: Tensor) -> None:
        super().__init__()
        policy = loss.policy_network.module
        if z.shape != (policy.latent_dim,):
            raise ValueError(f"z must be [{policy.latent_dim}], got {tuple(z.shape)}")
        self.normalizer = copy.deepcopy(policy.normalizer)
        self.net = copy.deepcopy(policy.net)
        self.action_dim = policy.action_dim
        self.register_buffer("z", z.detach().clone().float())
        self.register_buffer("action_std", action_std.detach().clone().float())
        for p in self.parameters():
            p.requires_grad_(True)

    def forward(self, state: Tensor) -> Tensor:
        normalised = self.normalizer(state) if self.normalizer is not None else state
        z = self.z.expand(*state.shape[:-1], -1)
        return self.net(torch.cat([normalised, z], dim=-1))[..., :self.action_dim]


def fresh_critic(skill: str, seed: int) -> DeepMimicCritic:
    """The critic every contender starts with: DeepMimic's shape at :data:`CRITIC_SIZES`, seeded weights, and the
    state and value normalisation of ``skill``'s DeepMimic critic (statistics of the task, no learned values)."""
    reference = DeepMimicCritic.from_skill(skill)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        critic = DeepMimicCritic(reference.hidden0.in_features, CRITIC_SIZES)
    for name in ("state_mean", "state_std", "value_mean", "value_std"):
        getattr(critic, name).copy_(getattr(reference, name))
    return critic


def starting_policies(models: Mapping[str, tuple[CVAELoss, TrainConfig]], card: dict, task: str,
                      dagger: DaggerConfig, action_std: Tensor, seed: int) -> tuple[dict[str, LatentPolicy], dict]:
    """Every contender's starting actor (see the module doc) and the DAgger record of each fitted one. ``models``:
    objective -> (model, config) of the runs trained on the subskills; the baselines are built from the first."""
    policies, fits = {}, {}
    for objective, (loss, config) in models.items():
        skills = training_skills(config)
        if task in skills:
            raise ValueError(f"the {objective} run trained on {task}: the comparison needs subskill-only runs")
        tuned, fits[objective] = finetune_policy(loss, config, skills, dagger,
                                                 exclude_seeds=held_out_seeds(card, skills))
        policies[objective] = LatentPolicy(tuned, composed_latent(loss, config, card, task), action_std)
    base_loss, base_config = next(iter(models.values()))
    skills = training_skills(base_config)
    zero = torch.zeros(base_loss.policy_network.module.latent_dim)
    tuned, fits["zfree_bc"] = finetune_policy(base_loss, base_config, skills, dagger, zfree=True,
                                              exclude_seeds=held_out_seeds(card, skills))
    policies["zfree_bc"] = LatentPolicy(tuned, zero, action_std)
    scratch = LatentPolicy(base_loss, zero, action_std)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        for layer in scratch.net:
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()
    policies["scratch"] = scratch
    return policies, fits


def contender_curve(run_dir: Path) -> list[tuple[int, float]]:
    """(frames, score) at each evaluation of a PPO run folder's ``log.csv`` (iteration 0: the starting actor)."""
    with (run_dir / "log.csv").open() as f:
        return [(int(float(r["frames"])), float(r["score"])) for r in csv.DictReader(f) if r.get("score")]


def frames_to(curve: Sequence[tuple[int, float]], level: float) -> int | None:
    """The frames at the first evaluation scoring at least ``level``; None if none did (censored)."""
    return next((frames for frames, score in curve if score >= level), None)


def _ppo_config(spec: LearningSpeedSpec, task: str, seed: int, out_dir: Path) -> FinetuneConfig:
    return FinetuneConfig(skill=task, iterations=spec.iterations(), frames_per_batch=spec.frames_per_batch,
                          workers=1, envs_per_worker=spec.envs, actor_lr=spec.actor_lr, critic_lr=spec.critic_lr,
                          critic_warmup=spec.critic_warmup, exploration_rate=spec.exploration_rate,
                          eval_interval=spec.eval_interval, eval_seconds=spec.eval_seconds,
                          eval_random_starts=spec.eval_starts, seed=seed, out_dir=str(out_dir),
                          checkpoint_interval=spec.eval_interval * 5, progress=False)


def _train(config: FinetuneConfig, policy: LatentPolicy, critic: DeepMimicCritic) -> float:
    """PPO from ``policy`` and ``critic`` into ``config.out_dir`` (resumed from its checkpoint where one was left;
    a finished run is left as it is); returns its training seconds, as its card counts them."""
    out = Path(config.out_dir)
    card = out / "card.json"
    asked = {k: v for k, v in json.loads(json.dumps(dataclasses.asdict(config))).items() if k != "resume"}
    if card.is_file() and {k: v for k, v in read_json(card)["config"].items() if k != "resume"} == asked:
        return float(read_json(card)["wall_s"])
    resume = (out / "checkpoint.pt").is_file()
    finetune(dataclasses.replace(config, resume=resume), networks=(policy, critic))
    return float(read_json(card)["wall_s"])


def learning_speed_job(spec: LearningSpeedSpec, task: str, seed: int,
                       models: Mapping[str, tuple[CVAELoss, TrainConfig]], card: dict, dagger: DaggerConfig,
                       out: Path) -> dict:
    """One (task, seed): fit the starting policies, train every contender for the budget under ``out``, score the
    expert from the same starts; returns the record (curves, frames to the target, costs)."""
    started = time.perf_counter()
    name, _ = parse_expert(default_expert(task))
    expert = expert_actor(name, task)
    policies, fits = starting_policies(models, card, task, dagger, expert.action_std, seed)
    fit_s = time.perf_counter() - started
    contenders, expert_score, critic = {}, None, fresh_critic(task, seed)
    for contender, policy in policies.items():
        config = _ppo_config(spec, task, seed, out / f"{task}_seed{seed}" / contender)
        train_s = _train(config, policy, copy.deepcopy(critic))
        run_card = read_json(Path(config.out_dir) / "card.json")
        if expert_score is None:  # the same starts for every contender of this seed (the PPO seed sets them)
            runs = evaluate_policy(expert, task, run_card["eval_starts"], spec.eval_seconds)
            expert_score = float(np.mean([reward for _, reward in runs[1:]]))
        curve = contender_curve(Path(config.out_dir))
        contenders[contender] = {"curve": curve, "train_s": train_s, "run": config.out_dir,
                                 "frames_to_target": frames_to(curve, spec.target * expert_score),
                                 "start_ratio": curve[0][1] / expert_score,
                                 "final_ratio": curve[-1][1] / expert_score,
                                 "mean_ratio": float(np.mean([s for _, s in curve])) / expert_score}
    return {"task": task, "seed": seed, "expert": {"name": name, "score": expert_score},
            "target": spec.target, "budget_frames": spec.iterations() * spec.frames_per_batch,
            "dagger": fits, "fit_s": fit_s, "contenders": contenders, "seconds": time.perf_counter() - started}

