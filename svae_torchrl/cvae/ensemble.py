"""K models of one objective trained as one batched computation: an :class:`EnsembleStep`.

The members' parameters (and buffers: each member's fitted normalisers) are stacked on a leading dimension
(``TensorDict.from_modules``) and one ``torch.vmap``-ed call of the objective computes every member's losses
(:mod:`~svae_torchrl.cvae.modules.vmap_mode`: value checks skipped inside, made on the stacked input; the
encoder's LSTM unrolled). One Adam over the stacked parameters is K Adams (its update is elementwise); gradients
are clipped per member. Each member keeps its own generator: the step's Gaussian draws are made before the call,
member by member from its own torch generator state, and replayed inside
(:mod:`~svae_torchrl.cvae.modules.noise`), so a member computes what the same seed computes trained alone, up to
the order of float operations (``tests/test_ensemble.py``).

    step = EnsembleStep(losses, lr=5e-3, max_grad_norm=1.0, rng_states=[...])
    out = step([batches_k.sample(32) for batches_k in member_batches])  # TensorDict [K] of loss terms

Whether it pays depends on the machine: ``benchmarks/train_throughput.py`` measures it (docs/benchmarks.md).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from svae_torchrl.cvae.modules.noise import recording, replaying
from svae_torchrl.cvae.modules.vmap_mode import ensemble_call
from svae_torchrl.cvae.objectives import CVAELoss

__all__ = ["EnsembleStep"]


class EnsembleStep:
    """One optimiser step of K same-shaped objectives at once.

    Args:
        losses: K objectives of one class and size (their weights and buffers are copied into the stack; the
            modules themselves are left as they are: :meth:`member_state_dict` gives a member's trained weights).
        lr: Adam's learning rate (shared).
        max_grad_norm: each member's gradient norm is clipped to it (0: no clipping).
        rng_states: each member's torch generator state (``torch.get_rng_state()`` where its solo run would
            be at its first step); advanced as the members draw.
    """

    def __init__(self, losses: Sequence[CVAELoss], *, lr: float, max_grad_norm: float,
                 rng_states: Sequence[Tensor]) -> None:
        if len(losses) < 1 or len(rng_states) != len(losses):
            raise ValueError(f"need one generator state per member, got {len(losses)} members and "
                             f"{len(rng_states)} states")
        if len({type(loss) for loss in losses}) != 1:
            raise ValueError(f"an ensemble trains one objective, got {sorted({type(x).__name__ for x in losses})}")
        shapes = [{k: tuple(v.shape) for k, v in loss.state_dict().items()} for loss in losses]
        if any(s != shapes[0] for s in shapes[1:]):
            raise ValueError("the members' models differ in size; an ensemble stacks models of one size")
        self.size, self.max_grad_norm = len(losses), max_grad_norm
        self.template = copy.deepcopy(losses[0])  # its own weights are swapped out by the stack in each call
        self.params = TensorDict.from_modules(*losses, as_module=True)
        self.state_keys = list(losses[0].state_dict())
        self.leaves = [self.params.get(tuple(name.split("."))) for name, _ in losses[0].named_parameters()]
        self.optimiser = torch.optim.Adam(self.leaves, lr=lr)
        self.rng_states = [state.clone() for state in rng_states]
        self._draw_shapes: list[tuple[int, ...]] | None = None
        self._vmapped = torch.vmap(self._member_losses, in_dims=(0, 0, 0), randomness="error")

    def _member_losses(self, params: TensorDictBase, batch: TensorDictBase, draws: list[Tensor]) -> TensorDictBase:
        with params.to_module(self.template), ensemble_call(), replaying(draws):
            out = self.template(batch)
        return out.select(*out.keys())

    def _record_draws(self, batch: TensorDictBase) -> list[tuple[int, ...]]:
        """The shapes one step draws, in order: member 0's forward pass once, alone, its generator untouched."""
        saved = torch.get_rng_state()
        try:
            with torch.no_grad(), self.params[0].to_module(self.template), recording() as shapes:
                self.template(batch)
        finally:
            torch.set_rng_state(saved)
        return shapes

    def _draws(self) -> list[Tensor]:
        """This step's draws, each member's from its own generator state, stacked: [K, *shape] each."""
        saved, per_member = torch.get_rng_state(), []
        try:
            for k in range(self.size):
                torch.set_rng_state(self.rng_states[k])
                per_member.append([torch.randn(shape) for shape in self._draw_shapes])
                self.rng_states[k] = torch.get_rng_state()
        finally:
            torch.set_rng_state(saved)
        return [torch.stack(draws) for draws in zip(*per_member, strict=True)]

    def __call__(self, batches: Sequence[TensorDictBase]) -> TensorDictBase:
        """Each member's batch in, one Adam step for all; returns the members' loss terms, a TensorDict [K]
        (detached; ``"loss"`` is each member's total)."""
        if len(batches) != self.size:
            raise ValueError(f"need one batch per member ({self.size}), got {len(batches)}")
        if self._draw_shapes is None:
            self._draw_shapes = self._record_draws(batches[0])
        stacked = torch.stack(list(batches))
        for key, value in stacked.items(include_nested=True, leaves_only=True):
            if value.is_floating_point() and not torch.isfinite(value).all():
                raise ValueError(f"a member's batch: {key!r} contains NaN or inf values")
        out = self._vmapped(self.params, stacked, self._draws())
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        if not torch.isfinite(total).all():
            bad = torch.nonzero(~torch.isfinite(total)).flatten().tolist()
            raise FloatingPointError(f"non-finite loss for member(s) {bad}")
        self.optimiser.zero_grad()
        total.sum().backward()  # member k's loss reaches only its own slice of the stack
        if self.max_grad_norm:
            self._clip_per_member()
        self.optimiser.step()
        out = out.detach()
        out.set("loss", total.detach())
        return out

    def _clip_per_member(self) -> None:
        """``clip_grad_norm_`` for each member: its gradient scaled to norm <= max_grad_norm."""
        grads = [p.grad for p in self.leaves if p.grad is not None]
        norms = torch.stack([g.flatten(1).pow(2).sum(1) for g in grads]).sum(0).sqrt()  # [K]
        coef = (self.max_grad_norm / (norms + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.mul_(coef.view(-1, *[1] * (g.ndim - 1)))

    def member_state_dict(self, k: int) -> dict[str, Tensor]:
        """Member k's weights and buffers, as its solo model's ``state_dict()`` has them."""
        member = self.params[k].flatten_keys(".")
        return {name: member.get(name).detach().clone() for name in self.state_keys}
