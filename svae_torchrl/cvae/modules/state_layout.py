"""What makes a generated state a valid state: DeepMimic's 197-D layout, its unit quaternions and its phase.

A decoder rolled out free-running drifts off the set of states the character can be in: link quaternions
lose their unit norm (measured in the first reproduction: docs/code-notes.md#state_layout) and the phase leaves
[0, 1). :class:`StateLayout` says where those entries are and maps a state back onto that set:

- every link quaternion (w, x, y, z) is divided by its norm and its sign flipped so that w >= 0, DeepMimic's
  convention (the state's quaternions are in the root's heading frame, as pybullet's ``getState()`` and
  :meth:`mjhumanoid.physics.Physics.deepmimic_state` build them);
- the phase is wrapped to [0, 1). The decoder *predicts* the phase (it is not told which clip it is
  generating, so it cannot advance the phase by the clip's rate); the wrap keeps the prediction a phase.
  Differences of phases (:meth:`StateLayout.difference`) are wrapped to [-0.5, 0.5), so a step across the
  end of a cycle (0.99 -> 0.01) is a small step (+0.02), not a jump of -0.98.

Both maps are differentiable almost everywhere (the norm and the remainder), so training rollouts use them too.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mjhumanoid.physics import STATE_SIZE

DEEPMIMIC_PHASE = 0  # index of the phase
DEEPMIMIC_NUM_LINKS = 15
_FIRST_LINK = 2  # each link's 7 pose entries start here: com (3), then quaternion w, x, y, z (4)
_LINK_POSE = 7
MIN_QUATERNION_NORM = 1e-6  # guards the division; a predicted quaternion this short carries no orientation


class StateLayout(nn.Module):
    """Where a state's phase and unit quaternions are, and the maps that keep generated states valid.

    Args:
        dim: width of a state.
        phase_index: index of an entry in [0, 1) that wraps around (None: no phase).
        quaternion_starts: index of each quaternion's w (its x, y, z follow).

    A layout with neither is the identity (:meth:`project` returns the state, :meth:`difference` subtracts).
    """

    quaternion_index: Tensor

    def __init__(self, dim: int, *, phase_index: int | None = None, quaternion_starts: tuple[int, ...] = ()) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"dim must be positive, got {dim}")
        if phase_index is not None and not 0 <= phase_index < dim:
            raise ValueError(f"phase_index {phase_index} is outside a {dim}-D state")
        if any(not 0 <= s <= dim - 4 for s in quaternion_starts):
            raise ValueError(f"quaternion starts {quaternion_starts} do not fit a {dim}-D state")
        index = torch.tensor(quaternion_starts, dtype=torch.long)[:, None] + torch.arange(4)
        if phase_index is not None and phase_index in index.flatten().tolist():
            raise ValueError(f"phase_index {phase_index} lies inside a quaternion")
        self.dim, self.phase_index = dim, phase_index
        self.register_buffer("quaternion_index", index, persistent=False)  # [Q, 4]

    @classmethod
    def deepmimic(cls) -> StateLayout:
        """DeepMimic's 197-D humanoid state (phase, root height, link poses, link velocities: as
        :meth:`mjhumanoid.physics.Physics.deepmimic_state` builds it)."""
        starts = tuple(_FIRST_LINK + _LINK_POSE * k + 3 for k in range(DEEPMIMIC_NUM_LINKS))
        return cls(STATE_SIZE, phase_index=DEEPMIMIC_PHASE, quaternion_starts=starts)

    @property
    def is_identity(self) -> bool:
        return self.phase_index is None and self.quaternion_index.numel() == 0

    def project(self, state: Tensor) -> Tensor:
        """state [..., dim] with unit quaternions (w >= 0) and the phase in [0, 1); a new tensor."""
        self._check(state)
        if self.is_identity:
            return state
        if self.quaternion_index.numel():
            q = state[..., self.quaternion_index]  # [..., Q, 4]
            norm = q.norm(dim=-1, keepdim=True).clamp_min(MIN_QUATERNION_NORM)
            sign = torch.where(q[..., :1] < 0, -1.0, 1.0).to(q.dtype)
            # a new tensor, out of place: vmap has a batching rule for index_copy, not for index_copy_
            out = state.index_copy(-1, self.quaternion_index.flatten(), (sign * q / norm).flatten(-2))
        else:
            out = state.clone()  # a new tensor: the phase is written into it below
        if self.phase_index is not None:
            out[..., self.phase_index] = torch.remainder(state[..., self.phase_index], 1.0)
        return out

    def difference(self, state: Tensor, reference: Tensor) -> Tensor:
        """state - reference, [..., dim], with the phase entry wrapped to [-0.5, 0.5)."""
        self._check(state)
        delta = state - reference
        if self.phase_index is None:
            return delta
        p = self.phase_index
        wrapped = torch.remainder(delta[..., p] + 0.5, 1.0) - 0.5
        return torch.cat([delta[..., :p], wrapped.unsqueeze(-1), delta[..., p + 1:]], dim=-1)

    def _check(self, state: Tensor) -> None:
        if state.shape[-1] != self.dim:
            raise ValueError(f"a {self.dim}-D state layout got states of shape {tuple(state.shape)}")

    def extra_repr(self) -> str:
        return f"dim={self.dim}, phase_index={self.phase_index}, quaternions={self.quaternion_index.shape[0]}"
