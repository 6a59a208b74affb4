"""Evaluation rollouts: a policy from many clip start times at once, on the vector env, one batched forward a step.

:func:`rollout` starts one humanoid of :class:`~mjhumanoid.vector.VectorImitation` at each given clip time and
runs ``policy`` on all of them together, with no root assist and no auto-reset: each run lasts until it falls (or
diverges) or reaches its horizon, which is ``seconds`` or, for a clip that does not loop (kick), the time left
until the clip's end if that is shorter (the same episode end as a fresh start would get from
``mjhumanoid.load(clip, task_kwargs={"start_time": t}, environment_kwargs={"time_limit": horizon})``).

A run's record is then that dm_control env's episode under the same policy, bit for bit, when the policy gives each
row of a batch what it gives the row alone: wrap a network in :class:`RowByRow` for that (a batched matrix product
rounds differently from a single row's, and over seconds of contact-rich motion such differences grow into other
trajectories). ``tests/test_rollout.py`` checks both.

The policy reads the entries named in ``reads``, in that order, as tensors with a leading row dimension:
``"state"`` (N, 197) float32, DeepMimic's state as the networks take it; ``"clip_time"`` (N, 1) float64, the clip
time of that state in s (the tracking expert's input: the phase in the state is the time within a cycle only).
It returns PD targets (N, 36), a tensor or array of any float dtype, executed as float64.

>>> import torch
>>> from mjhumanoid.rollout import rollout
>>> stand = lambda state: torch.zeros(len(state), 36)
>>> [r.fell for r in rollout(stand, "walk", [0.0, 0.5], seconds=2.0)]
[True, True]
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from mjhumanoid.physics import ACTION_SIZE
from mjhumanoid.vector import VectorImitation, horizon_seconds

__all__ = ["INPUTS", "RolloutRecord", "RowByRow", "horizon_seconds", "rollout"]

#: Entries a rollout policy may read (``reads``): see the module doc.
INPUTS = ("state", "clip_time")


@dataclass(frozen=True)
class RolloutRecord:
    """One run of :func:`rollout`."""

    start_time: float  # clip time of the first state, s
    horizon_steps: int  # control steps of the run had it stayed up
    steps: int  # control steps it took
    time_up: float  # simulated time until it ended (the fall, or the horizon), s
    fell: bool  # ended by a fall contact or a physics divergence before its horizon
    reward_sum: float  # imitation reward summed over the steps taken

    @property
    def reward(self) -> float:
        """Reward summed over the run divided by ``horizon_steps``: a fall forfeits the reward it did not earn."""
        return self.reward_sum / self.horizon_steps

    @property
    def reward_while_up(self) -> float:
        """Mean reward per step taken."""
        return self.reward_sum / self.steps

    def as_dict(self) -> dict[str, float | int | bool]:
        return {**asdict(self), "reward": self.reward, "reward_while_up": self.reward_while_up}


class RowByRow(nn.Module):
    """Applies ``module`` to each row of a batch on its own: a row's result is then the unbatched call's bit for
    bit, whatever the batch (a batched matrix product rounds differently), so that results do not depend on how
    many envs ran together."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() == 1:
            return self.module(x)
        rows = x.reshape(-1, x.shape[-1])
        out = torch.stack([self.module(row) for row in rows])
        return out.reshape(*x.shape[:-1], out.shape[-1])


def rollout(policy: Callable[..., Tensor | np.ndarray], clip: str, start_times: Sequence[float], seconds: float, *,
            reads: Sequence[str] = ("state",), progress: bool = False, desc: str | None = None
            ) -> list[RolloutRecord]:
    """Run ``policy`` from each clip time of ``start_times`` on ``clip`` for up to ``seconds`` (see the module
    doc); one record per start, in order. ``progress`` shows a bar over the control steps."""
    starts = [float(t) for t in start_times]
    if not starts:
        raise ValueError("rollout needs at least one start time")
    if not (seconds > 0 and math.isfinite(seconds)):
        raise ValueError(f"seconds must be positive and finite, got {seconds}")
    reads = tuple(reads)
    if not reads or any(name not in INPUTS for name in reads):
        raise ValueError(f"reads must name entries among {', '.join(INPUTS)}; got {reads}")
    n = len(starts)
    vec = VectorImitation(clip, n, seeds=[0] * n, time_limit=float("inf"), task_kwargs={"rsi": False})
    vec.reset(start_times=starts)
    control_timestep = vec.envs[0].control_timestep()
    task_clip = vec.envs[0].task.clip
    # dm_control's time limit: the episode ends at the first step count >= time_limit / control_timestep
    limits = np.array([math.ceil(horizon_seconds(task_clip, t, seconds) / control_timestep) for t in starts])
    running = np.ones(n, bool)
    steps = np.zeros(n, np.int64)
    reward_sum, time_up = np.zeros(n), np.zeros(n)
    fell = np.zeros(n, bool)
    actions = np.zeros((n, ACTION_SIZE))
    with torch.no_grad(), tqdm(total=int(limits.max()), desc=desc or f"rollout {clip}", unit="step",
                               disable=not progress, leave=False) as bar:
        while running.any():
            out = policy(*(_read(vec, name) for name in reads))
            out = out.detach().cpu().numpy() if isinstance(out, Tensor) else np.asarray(out)
            if out.shape != actions.shape:
                raise ValueError(f"the policy returned actions of shape {out.shape}, expected {actions.shape}")
            actions[running] = out[running]  # a finished run holds its last action while the others go on
            vec.step(actions)
            steps += running
            reward_sum[running] += vec.reward[running]
            ended = running & ((steps >= limits) | vec.terminated)
            fell |= ended & (steps < limits)  # at the horizon the time limit takes precedence, as in dm_control
            for i in np.flatnonzero(ended):
                time_up[i] = vec.envs[i].physics.data.time
            running &= ~ended
            bar.update(1)
    return [RolloutRecord(start_time=starts[i], horizon_steps=int(limits[i]), steps=int(steps[i]),
                          time_up=float(time_up[i]), fell=bool(fell[i]), reward_sum=float(reward_sum[i]))
            for i in range(n)]


def _read(vec: VectorImitation, name: str) -> Tensor:
    """The policy input ``name`` of every row (copies: the vector env writes its arrays in place)."""
    if name == "state":
        return torch.from_numpy(vec.state).to(torch.float32)
    return torch.from_numpy(vec.clip_time.copy()).unsqueeze(-1)
