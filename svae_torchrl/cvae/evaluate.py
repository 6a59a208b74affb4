"""Evaluation of a trained CVAE against held-out demonstration windows (the paper's Figure 3 and what it leaves out).

All measures are deterministic: latents are posterior means, rollouts feed back predicted means, the policy
acts with its mean action, and the physics is seeded; nothing draws from the global generators, so evaluating
during training does not change the training run. The windows (:class:`EvalSet`) are non-overlapping cuts of
episodes the caller holds out (the test split for what is reported, the validation split for selection); the
rollout horizon is the encoded window.

- ``generation_*``: decoder rollout (:meth:`ConditionalWaveNet.rollout`, cached) from each window's first state
  under that window's own encoding, against its states s_2:T+1 (Figure 3).
- ``z_shuffled_*`` / ``z_zero_*``: the same under another episode's window encoding / under z = 0: if they are
  no worse than ``generation_*``, z is ignored. A window of the same episode is never the shuffled z (it may
  share the moment's skill and phase, so it would hide an ignored z): when every window comes from one
  episode, ``z_shuffled_*`` are absent and ``z_shuffled_other_episode`` is 0 (else 1): the z test cannot be
  made on that split; ``eval_episodes`` counts the episodes the windows come from.
- ``composition_*``: the rollout under z_1 + ... + z_M, the sum of the subskill embeddings (each the mean
  posterior mean over that subskill's windows): zero-shot composition; ``composition_wrong_*`` the same for the
  control set of other skills.
- ``hold_still_*`` (repeat s_1) and ``dataset_mean_*`` (predict the training split's mean state): the trivial
  baselines on the same windows; a model above them has learned nothing.
- ``additivity_error``: ||mu_complex - sum_i mu_i||, and ``additivity_relative`` = that / (||mu_complex|| +
  ||sum_i mu_i||), in [0, 1], so shrinking the whole latent space does not game it.
- ``physics_*``: the policy pi(a | s, z) run in mjhumanoid on the complex skill's clip from the longest held-out
  episode's first phase: time until fall (s), mean reward, state MSE against the demo.

Each rollout measure comes three ways: ``*_mse_normalized`` (the headline: each entry's squared error over
that entry's variance on the evaluation windows, std floored at
:data:`svae_torchrl.cvae.normalizer.DEFAULT_MIN_STD`, so every entry counts alike and predicting the windows' own
mean scores about 1), ``*_mse_pose_normalized`` (the same over the pose entries only: phase, root height, link
positions and quaternions) and ``*_mse`` (raw state units, velocity-dominated). None depends on the model's
own normaliser, so runs compare.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor

from mjhumanoid.physics import ACTION_SIZE, STATE_SIZE
from mjhumanoid.tasks import CONTROL_TIMESTEP
from svae_torchrl import keys
from svae_torchrl.cvae.batches import episode_windows
from svae_torchrl.cvae.normalizer import StateNormalizer
from svae_torchrl.cvae.objectives import CVAELoss

PHASE = 0  # index of the phase in DeepMimic's 197-D state
POSE_DIM = 2 + 15 * 7  # phase, root height, then 15 links' position (3) and quaternion (4); velocities follow


@dataclass(frozen=True)
class EvalSet:
    """Fixed evaluation windows, cut from held-out episodes (the caller picks the split).

    complex: [N, T] complex-skill windows; the encoder reads all T transitions and the rollout generates T states
    from each first state (horizon = the encoded window). complex_episode: [N] which episode each window is from
    (shuffled-z pairs windows of different episodes). subskills: per subskill, [N_i, T_s] windows whose mean
    posterior mean is that subskill's embedding. wrong_subskills: the same for a control set of skills that are
    not the complex skill's subskills (empty: no control). mean_state: [D] the training split's mean complex
    state (the dataset-mean baseline predicts it at every step; None: the windows' own mean). physics_demo: one
    whole held-out complex episode [T] for the physics rollout, with its clip (None: no physics).
    """

    complex: TensorDictBase
    complex_episode: Tensor
    subskills: tuple[TensorDictBase, ...]
    wrong_subskills: tuple[TensorDictBase, ...] = ()
    mean_state: Tensor | None = None
    physics_demo: TensorDictBase | None = None
    clip: str | None = None

    @property
    def horizon(self) -> int:
        return int(self.complex.batch_size[-1])

    @classmethod
    def from_episodes(cls, complex_episodes: Sequence[TensorDictBase],
                      subskill_episodes: Sequence[Sequence[TensorDictBase]], *, complex_window: int,
                      subskill_window: int, max_windows: int = 64,
                      wrong_subskill_episodes: Sequence[Sequence[TensorDictBase]] = (),
                      mean_state: Tensor | None = None, clip: str | None = None) -> EvalSet:
        """Non-overlapping windows of every episode given (at most ``max_windows`` per skill, spread evenly);
        an episode shorter than its window gives none."""
        complex_eps = list(complex_episodes)
        if not complex_eps:
            raise ValueError("no complex-skill episodes to evaluate on")
        cut = [(i, w) for i, e in enumerate(complex_eps) for w in episode_windows(e, complex_window)]
        if not cut:
            raise ValueError(f"no complex-skill episode has {complex_window} steps (lengths "
                             f"{[e.batch_size[0] for e in complex_eps]}): shorten the window or collect longer")
        cut = _spread(cut, max_windows)

        def stacked(groups: Sequence[Sequence[TensorDictBase]], what: str) -> tuple[TensorDictBase, ...]:
            out = []
            for i, episodes in enumerate(groups):
                windows = [w for e in episodes for w in episode_windows(e, subskill_window)]
                if not windows:
                    raise ValueError(f"no {what} {i} episode has {subskill_window} steps")
                out.append(torch.stack(_spread(windows, max_windows)))
            return tuple(out)

        return cls(torch.stack([w for _, w in cut]), torch.tensor([i for i, _ in cut]),
                   stacked(subskill_episodes, "subskill"), stacked(wrong_subskill_episodes, "control skill"),
                   mean_state, max(complex_eps, key=lambda e: e.batch_size[0]) if clip else None, clip)


def _spread(items: list, limit: int) -> list:
    """At most ``limit`` of ``items``, evenly spaced (all of them when there are fewer)."""
    if len(items) <= limit:
        return items
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, limit).round()]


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
    if states.shape[-1] != STATE_SIZE or action_dim != ACTION_SIZE:
        raise ValueError(f"physics evaluation needs DeepMimic's {STATE_SIZE}-D states and "
                         f"{ACTION_SIZE}-D actions, got {states.shape[-1]} and {action_dim}")
    steps = states.shape[0]
    env = mjhumanoid.load(clip, task_kwargs={"random": seed, "rsi": False},
                          environment_kwargs={"time_limit": (steps + 0.5) * CONTROL_TIMESTEP})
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


def pose_dims(state_dim: int) -> slice:
    """The pose entries of a state: phase, root height and the links' positions and quaternions of DeepMimic's
    197-D state (the velocities follow); every entry for other state sizes."""
    return slice(0, POSE_DIM) if state_dim == STATE_SIZE else slice(0, state_dim)


def _scores(errors: Tensor, variance: Tensor, prefix: str) -> dict[str, float]:
    """Normalised (the headline), pose-only normalised and raw MSE of squared errors [N, T, D]."""
    normalized = errors / variance
    pose = pose_dims(errors.shape[-1])
    return {f"{prefix}_mse_normalized": float(normalized.mean()),
            f"{prefix}_mse_pose_normalized": float(normalized[..., pose].mean()),
            f"{prefix}_mse": float(errors.mean())}


def baselines(eval_set: EvalSet) -> dict[str, float]:
    """The trivial predictors on the evaluation windows, scored like the model: hold the first state still for
    the whole horizon, and predict the dataset mean state at every step."""
    windows = eval_set.complex
    states, demo_next = windows.get(keys.STATE), windows.get(keys.NEXT_STATE)
    variance = eval_variance(eval_set)
    mean = eval_set.mean_state if eval_set.mean_state is not None else states.reshape(-1, states.shape[-1]).mean(0)
    hold = (states[:, :1] - demo_next).pow(2)
    return {**_scores(hold, variance, "hold_still"), **_scores((mean - demo_next).pow(2), variance, "dataset_mean")}


def eval_variance(eval_set: EvalSet) -> Tensor:
    """Per-entry variance of the evaluation windows' states (std floored at DEFAULT_MIN_STD): normalised MSEs
    divide by it, so predicting the windows' own mean scores 1."""
    return _window_variance(eval_set.complex)


def _window_variance(windows: TensorDictBase) -> Tensor:
    states = windows.get(keys.STATE)
    return StateNormalizer(states.shape[-1]).fit_(states).scale.pow(2)


def _other_episode(episode: Tensor) -> Tensor | None:
    """For each window, the index of the next window (cyclically) from another episode; None when every window
    is from one episode (no shuffled z can be drawn from another demonstration)."""
    n = len(episode)
    if n == 0 or bool((episode == episode[0]).all()):
        return None
    out = torch.empty(n, dtype=torch.long)
    for i in range(n):
        out[i] = next((i + k) % n for k in range(1, n) if episode[(i + k) % n] != episode[i])
    return out


def evaluate(loss: CVAELoss, eval_set: EvalSet, *, seed: int = 0, physics: bool = True) -> dict[str, float]:
    """Every measure of this module on ``eval_set``: generation (own z), z-sensitivity (another episode's z,
    z = 0), zero-shot composition (sum of subskill embeddings, and of the control set's), additivity, the
    trivial baselines, and physics (when ``physics`` and the set holds a physics demo)."""
    was_training = loss.training
    loss.eval()
    try:
        windows = eval_set.complex
        variance = eval_variance(eval_set)
        own_z = encode(loss, windows)
        subskill_z = [skill_embedding(loss, w) for w in eval_set.subskills]
        other = _other_episode(eval_set.complex_episode)
        latents = {"generation": own_z, **({"z_shuffled": own_z[other]} if other is not None else {}),
                   "z_zero": torch.zeros_like(own_z),
                   "composition": torch.stack(subskill_z).sum(0).expand_as(own_z)}
        if eval_set.wrong_subskills:
            wrong = torch.stack([skill_embedding(loss, w) for w in eval_set.wrong_subskills]).sum(0)
            latents["composition_wrong"] = wrong.expand_as(own_z)
        out = {}
        for name, z in latents.items():
            out.update(_scores(rollout_errors(loss, windows, z), variance, name))
        out["z_shuffled_other_episode"] = float(other is not None)  # 0: no z test on this split
        out["eval_episodes"] = float(len(eval_set.complex_episode.unique()))
        out.update(additivity(own_z.mean(0), subskill_z))
        out.update(baselines(eval_set))
        if physics and eval_set.physics_demo is not None:
            out.update(policy_in_physics(loss, eval_set.physics_demo, eval_set.clip, own_z[0], seed=seed))
        return out
    finally:
        loss.train(was_training)


def generation_score(loss: CVAELoss, eval_set: EvalSet, *, on_subskills: bool = False) -> float:
    """Normalised generation MSE under the windows' own encodings (what model selection minimises): on the
    complex-skill windows, or with ``on_subskills`` the mean over the subskills of it on each subskill's windows
    (normalised by their own variance), so that a run trained without the complex skill is selected without
    its demos too."""
    was_training = loss.training
    loss.eval()
    try:
        if not on_subskills:
            errors = rollout_errors(loss, eval_set.complex, encode(loss, eval_set.complex))
            return float((errors / eval_variance(eval_set)).mean())
        return float(np.mean([float((rollout_errors(loss, w, encode(loss, w)) / _window_variance(w)).mean())
                              for w in eval_set.subskills]))
    finally:
        loss.train(was_training)
