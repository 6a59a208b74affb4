"""A feedback policy on top of the clip: action = the clip's pose one control step ahead + a learned residual.

For clips DeepMimic ships no policy for (kick, spin, roll), PPO has to learn an imitation policy in mjhumanoid.
Learning the whole action from scratch costs DeepMimic tens of millions of samples; the clip already says where every
joint should go, and what open-loop tracking lacks is balance (:class:`TrackingExpert` soon falls:
docs/code-notes.md#residual_policy). :class:`ResidualPolicy` therefore outputs the tracker's action, read from a table
over the clip's phase (``state[..., 0]``, so the policy is still a function of DeepMimic's 197-D state alone), plus
DeepMimic's actor network, whose output layer starts at zero: at initialisation it is the tracker, and PPO learns only
the correction. The network's hidden layers and normalisers may be warm-started from any of DeepMimic's actors.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from mjhumanoid.experts.deepmimic_policy import DeepMimicPolicy
from mjhumanoid.experts.tracking import TrackingExpert

__all__ = ["FEEDFORWARD_SAMPLES", "ResidualPolicy"]

FEEDFORWARD_SAMPLES = 2048  # table entries over one cycle: nearest entry within 1.1 ms of clip time for spin


class ResidualPolicy(DeepMimicPolicy):
    """``forward(state) -> feedforward(phase) + DeepMimic actor(state)``; ``feedforward`` is a buffer
    ``[FEEDFORWARD_SAMPLES + 1, action_size]`` of the clip tracker's actions at phases ``k / FEEDFORWARD_SAMPLES``."""

    feedforward: Tensor

    def __init__(self, state_size: int = 197, action_size: int = 36, hidden_sizes: tuple[int, int] = (1024, 512),
                 samples: int = FEEDFORWARD_SAMPLES) -> None:
        super().__init__(state_size, action_size, hidden_sizes)
        self.register_buffer("feedforward", torch.zeros(samples + 1, action_size))

    @classmethod
    def for_clip(cls, clip: str, warm_start: DeepMimicPolicy | None = None,
                 samples: int = FEEDFORWARD_SAMPLES) -> ResidualPolicy:
        """The tracker of ``clip`` plus a zero residual; the network's hidden layers and normalisers copied from
        ``warm_start`` (one of DeepMimic's actors) or, without one, PyTorch's default initialisation with the
        normalisers of identity."""
        policy = cls(samples=samples) if warm_start is None else cls(
            warm_start.state_size, warm_start.action_size,
            (warm_start.hidden0.out_features, warm_start.hidden1.out_features), samples)
        if warm_start is not None:
            skipped = policy.load_state_dict(warm_start.state_dict(), strict=False)  # every entry but the table
            if skipped.unexpected_keys or skipped.missing_keys != ["feedforward"]:
                raise ValueError(f"warm start is not a DeepMimic actor: {skipped}")
        tracker = TrackingExpert(clip)
        times = np.linspace(0.0, tracker.clip.cycle_time, samples + 1)
        with torch.no_grad():
            policy.feedforward.copy_(torch.as_tensor(np.stack([tracker.action(t) for t in times])))
            policy.output.weight.zero_()
            policy.output.bias.copy_(-policy.action_mean / policy.action_std)  # network output 0 at the start
        return policy

    def residual(self, state: Tensor) -> Tensor:
        """The network's correction to the clip's action."""
        return super().forward(state)

    def forward(self, state: Tensor) -> Tensor:
        correction = self.residual(state)  # validates the state's type and shape
        samples = self.feedforward.shape[0] - 1
        index = torch.round(state[..., 0].clamp(0.0, 1.0) * samples).long()
        return self.feedforward[index] + correction
