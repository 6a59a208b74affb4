"""A reference-tracking expert for any clip: PD targets are the clip's pose at the time the action is reached.

The environment holds each action for one control step, so the action taken at clip time ``t`` asks for the
clip's pose at ``t + CONTROL_TIMESTEP``. The phase in the state (``state[..., 0]``) gives the clip time only
within a cycle, so the expert reads the clip time itself, which ``mjhumanoid.load(..., task_kwargs=
{"extra_observations": True})`` exposes as the observation ``"clip_time"``. Without root assistance the
character follows the clip briefly and then falls (open-loop tracking has no balance feedback; measured:
docs/code-notes.md#tracking).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import NestedKey
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from mjhumanoid.motion import Clip
from mjhumanoid.physics import ACTION_SIZE, Physics
from mjhumanoid.tasks import CONTROL_TIMESTEP, clip_pose_action

__all__ = ["TrackingExpert"]


class TrackingExpert(nn.Module):
    """``forward(clip_time[..., 1]) -> action[..., 36]``: the clip's pose one control step ahead, as PD targets."""

    def __init__(self, clip: str, lookahead: float = CONTROL_TIMESTEP) -> None:
        super().__init__()
        self._physics = Physics.from_scene()  # only for its DeepMimic <-> MuJoCo index maps
        self.clip = Clip.load(clip, self._physics.layout)
        self.lookahead = float(lookahead)

    def action(self, clip_time: float) -> np.ndarray:
        """36-D PD targets (float64) for an action taken at ``clip_time`` seconds into the clip."""
        return clip_pose_action(self._physics, self.clip, float(clip_time), self.lookahead)

    def forward(self, clip_time: Tensor) -> Tensor:
        if not isinstance(clip_time, Tensor) or clip_time.ndim == 0 or clip_time.shape[-1] != 1:
            shape = list(clip_time.shape) if isinstance(clip_time, Tensor) else type(clip_time).__name__
            raise ValueError(f"TrackingExpert expects clip times of shape [..., 1], got {shape}")
        times = clip_time.detach().to(torch.float64).reshape(-1).cpu().numpy()
        actions = np.stack([self.action(t) for t in times]) if len(times) else np.empty((0, ACTION_SIZE))
        out = torch.as_tensor(actions, dtype=torch.float32, device=clip_time.device)
        return out.reshape(*clip_time.shape[:-1], ACTION_SIZE)

    def as_tensordict_module(self, in_keys: NestedKey = "clip_time", out_keys: NestedKey = "action"
                             ) -> TensorDictModule:
        """Wrap as a TorchRL policy reading the clip time at ``in_keys`` and writing the action at ``out_keys``."""
        return TensorDictModule(self, in_keys=[in_keys], out_keys=[out_keys])
