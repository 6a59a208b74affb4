"""Evaluation of a trained CVAE against demonstrations (the paper's Figure 3 and what it leaves out).

All measures are deterministic: latents are posterior means, rollouts feed back predicted means, the policy
acts with its mean action, and the physics is seeded; nothing draws from the global generators, so evaluating
during training does not change the training run.

- ``generation_mse``: decoder rollout (:meth:`ConditionalWaveNet.rollout`, cached) from each complex demo's
  first state under that demo's own encoding, against the demo's states s_2:T+1 (Figure 3).
- ``composition_mse``: the same rollout under z_1 + ... + z_M, the sum of the subskill embeddings (each the
  mean posterior mean over that subskill's demos): zero-shot composition.
- ``additivity_error``: ||mu_complex - sum_i mu_i|| over the skill embeddings above, and
  ``additivity_relative`` = that / (||mu_complex|| + ||sum_i mu_i||), in [0, 1] (0: exactly additive; 1: as far
  apart as two vectors of those lengths can be), so shrinking the whole latent space does not game it.
- ``physics_*``: the policy pi(a | s, z) run in mjhumanoid on the complex skill's clip, z the demo's encoding,
  started at the clip pose of the demo's first phase (state index 0): time until fall (s), mean reward, and
  state MSE against the demo over the steps both cover.

MSEs average over every state entry, the phase (index 0) included. ``generation_mse``, ``composition_mse`` and
``physics_state_mse`` are in raw state units (the paper's "MSE between generated and demonstration states",
whatever normaliser the model uses), so velocity entries (up to ~10) dominate them; ``generation_mse_normalized``
and ``composition_mse_normalized`` divide each entry's squared error by that entry's variance over the
evaluation set's complex demos (std floored at :data:`svae_torchrl.normalizer.DEFAULT_MIN_STD`), so every entry
counts alike. Both depend only on the demos, not on the model's own normaliser, so runs compare.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor

from svae_torchrl import keys
from svae_torchrl.normalizer import StateNormalizer
from svae_torchrl.objectives import CVAELoss

PHASE = 0  # index of the phase in DeepMimic's 197-D state
DEEPMIMIC_STATE_DIM, DEEPMIMIC_ACTION_DIM = 197, 36


@dataclass(frozen=True)
class EvalSet:
    """Fixed evaluation demonstrations: the first transitions of the first few episodes of each skill.

    complex: [N, T] complex-skill prefixes; rollouts generate T states from each first state.
    complex_encode: how many of those T transitions the encoder reads (the training window T_c).
    subskills: per subskill, [N_i, T_s] prefixes that the encoder reads.
    physics_demo: one whole complex episode [T] for the physics rollout, with its clip (None: no physics).
    """

    complex: TensorDictBase
    complex_encode: int
    subskills: tuple[TensorDictBase, ...]
    physics_demo: TensorDictBase | None = None
    clip: str | None = None

    @classmethod
    def from_episodes(cls, complex_episodes: Sequence[TensorDictBase],
                      subskill_episodes: Sequence[Sequence[TensorDictBase]], *, num_demos: int, rollout_steps: int,
                      complex_window: int, subskill_window: int, clip: str | None = None) -> EvalSet:
        """From each skill's episode list (as ``source.episodes()`` gives them), the first ``num_demos``."""
        complex_eps = list(complex_episodes)[:num_demos]
        if not complex_eps:
            raise ValueError("no complex-skill episodes to evaluate on")
        length = min(max(rollout_steps, complex_window), *(e.batch_size[0] for e in complex_eps))
        subskills = []
        for i, episodes in enumerate(subskill_episodes):
            eps = list(episodes)[:num_demos]
            if not eps:
                raise ValueError(f"no episodes for subskill {i}")
            sub_length = min(subskill_window, *(e.batch_size[0] for e in eps))
            subskills.append(torch.stack([e[:sub_length] for e in eps]))
        return cls(torch.stack([e[:length] for e in complex_eps]), min(complex_window, length), tuple(subskills),
                   complex_eps[0] if clip else None, clip)


@torch.no_grad()
def encode(loss: CVAELoss, windows: TensorDictBase) -> Tensor:
    """Posterior means of q(z | s_1:T), [N, L], for windows [N, T]."""
    return loss.encoder_network.module.encode(windows.get(keys.STATE))[0]


@torch.no_grad()
def generate(loss: CVAELoss, first_state: Tensor, z: Tensor, steps: int) -> Tensor:
    """The state decoder's mean rollout (cached WaveNet) from ``first_state`` [N, D] under ``z`` [N, L]:
    [N, steps + 1, D] raw states, the first state included."""
    return loss.state_decoder_network.module.rollout(first_state, z, steps)


def rollout_errors(loss: CVAELoss, windows: TensorDictBase, z: Tensor) -> Tensor:
    """Squared errors of the decoder's mean rollout from s_1 under z [N, L] against the demo's s_2:T+1,
    [N, T, D], raw units."""
    demo_next = windows.get(keys.NEXT_STATE)  # s_2 .. s_T+1
    generated = generate(loss, windows.get(keys.STATE)[:, 0], z, demo_next.shape[1])
    return (generated[:, 1:] - demo_next).pow(2)


def rollout_mse(loss: CVAELoss, windows: TensorDictBase, z: Tensor) -> Tensor:
    """Per-window MSE of :func:`rollout_errors`, [N]."""
    return rollout_errors(loss, windows, z).mean(dim=(1, 2))


def skill_embedding(loss: CVAELoss, windows: TensorDictBase) -> Tensor:
    """One embedding per skill: the mean of its demos' posterior means, [L]."""
    return encode(loss, windows).mean(0)


def additivity(complex_z: Tensor, subskill_z: Sequence[Tensor]) -> dict[str, float]:
    """||mu_c - sum_i mu_i|| and its normalised form (divided by ||mu_c|| + ||sum_i mu_i||, in [0, 1])."""
    total = torch.stack(list(subskill_z)).sum(0)
    error = float((complex_z - total).norm())
    scale = float(complex_z.norm() + total.norm())
    return {"additivity_error": error, "additivity_relative": error / scale if scale > 0 else 0.0}


@torch.no_grad()
def policy_in_physics(loss: CVAELoss, demo: TensorDictBase, clip: str, z: Tensor, *, seed: int = 0
                      ) -> dict[str, float]:
    """Run pi(a | s, z) (mean action, clipped to the action bounds) in mjhumanoid for the demo's length.

    The episode starts at the clip's pose and velocity at the demo's first phase, without RSI noise. Returns
    physics_time_up (s until a fall, or the demo's duration), physics_mean_reward and physics_state_mse
    (against the demo's states, over the steps survived).
    """
    import mjhumanoid  # physics only when asked for

    states, action_dim = demo.get(keys.STATE), demo.get(keys.ACTION).shape[-1]
    if states.shape[-1] != DEEPMIMIC_STATE_DIM or action_dim != DEEPMIMIC_ACTION_DIM:
        raise ValueError(f"physics evaluation needs DeepMimic's {DEEPMIMIC_STATE_DIM}-D states and "
                         f"{DEEPMIMIC_ACTION_DIM}-D actions, got {states.shape[-1]} and {action_dim}")
    steps = states.shape[0]
    env = mjhumanoid.load(clip, task_kwargs={"random": seed, "rsi": False},
                          environment_kwargs={"time_limit": (steps + 0.5) / 30.0})
    try:
        state = _start_at_phase(env, float(states[0, PHASE]))
        spec = env.action_spec()
        policy = loss.policy_network.module
        visited, rewards, fell = [state], [], False
        for _ in range(steps - 1):
            action, _ = policy(torch.as_tensor(state, dtype=torch.float32), z)
            timestep = env.step(np.clip(action.double().numpy(), spec.minimum, spec.maximum))
            rewards.append(float(timestep.reward))
            if timestep.last() and timestep.discount == 0.0:
                fell = True
                break
            state = timestep.observation["state"]
            visited.append(state)
    finally:
        env.close()
    generated = torch.as_tensor(np.asarray(visited), dtype=torch.float32)
    return {
        "physics_time_up": (len(rewards) if fell else steps) * env.control_timestep(),
        "physics_mean_reward": float(np.mean(rewards)) if rewards else 0.0,
        "physics_state_mse": float((generated - states[: len(generated)]).pow(2).mean()),
    }


def _start_at_phase(env, phase: float) -> np.ndarray:
    """Reset, then place the character at the clip's pose and velocity at ``phase``; returns its state."""
    env.reset()
    task, physics = env.task, env.physics
    task.start_time = phase * task.clip.cycle_time
    qpos = task.clip.qpos(task.start_time)
    with physics.reset_context():
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = task.clip.qvel(task.start_time)
    physics.set_pd_targets(physics.pd_targets_as_action(qpos))
    return task.get_observation(physics)["state"]


def evaluate(loss: CVAELoss, eval_set: EvalSet, *, seed: int = 0) -> dict[str, float]:
    """Every measure of this module on ``eval_set`` (physics only when it holds a physics demo)."""
    was_training = loss.training
    loss.eval()
    try:
        complex_windows = eval_set.complex
        own_z = encode(loss, complex_windows[:, : eval_set.complex_encode])
        subskill_z = [skill_embedding(loss, w) for w in eval_set.subskills]
        composed = torch.stack(subskill_z).sum(0).expand_as(own_z)
        states = complex_windows.get(keys.STATE)
        variance = StateNormalizer(states.shape[-1]).fit_(states).scale.pow(2)
        out = {}
        for name, z in (("generation", own_z), ("composition", composed)):
            errors = rollout_errors(loss, complex_windows, z)
            out[f"{name}_mse"] = float(errors.mean())
            out[f"{name}_mse_normalized"] = float((errors / variance).mean())
        out.update(additivity(own_z.mean(0), subskill_z))
        if eval_set.physics_demo is not None:
            out.update(policy_in_physics(loss, eval_set.physics_demo, eval_set.clip, own_z[0], seed=seed))
        return out
    finally:
        loss.train(was_training)
