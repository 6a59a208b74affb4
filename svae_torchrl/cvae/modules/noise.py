"""The one source of the CVAE's random draws: :func:`standard_normal`.

Alone, a draw comes from torch's global generator (so a seeded run is reproducible and resumable). In an
ensemble step (:mod:`svae_torchrl.cvae.ensemble`) the draws are made before the vmapped call, each member from
its own generator, and replayed inside it (:func:`replaying`): a member then gets the very numbers it would
have drawn trained alone. :func:`recording` lists the shapes a step draws, in order, so they can be made ahead.
"""

from __future__ import annotations

import contextvars
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
from torch import Tensor

__all__ = ["standard_normal", "recording", "replaying"]


class _Tape:
    def __init__(self, draws: Sequence[Tensor] | None) -> None:
        self.draws, self.shapes = draws, []

    def take(self, shape: tuple[int, ...], like: Tensor) -> Tensor:
        if self.draws is None:  # recording
            self.shapes.append(shape)
            return torch.randn(shape, dtype=like.dtype, device=like.device)
        if len(self.shapes) >= len(self.draws):
            raise RuntimeError(f"this step draws more than the {len(self.draws)} noise tensors made for it "
                               "(its draws differ from the recorded step's)")
        draw = self.draws[len(self.shapes)]
        if tuple(draw.shape) != shape:
            raise RuntimeError(f"noise draw {len(self.shapes)} has shape {tuple(draw.shape)}, but the step asks "
                               f"for {shape} (its draws differ from the recorded step's)")
        self.shapes.append(shape)
        return draw


_TAPE: contextvars.ContextVar[_Tape | None] = contextvars.ContextVar("noise_tape", default=None)


def standard_normal(shape: Sequence[int], like: Tensor) -> Tensor:
    """N(0, 1) draws of ``shape`` with ``like``'s dtype and device (the ensemble's, when one replays)."""
    tape = _TAPE.get()
    shape = tuple(int(n) for n in shape)
    if tape is None:
        return torch.randn(shape, dtype=like.dtype, device=like.device)
    return tape.take(shape, like)


@contextmanager
def recording() -> Iterator[list[tuple[int, ...]]]:
    """Draw as usual, and list the shape of every draw made inside (in order)."""
    tape = _Tape(None)
    token = _TAPE.set(tape)
    try:
        yield tape.shapes
    finally:
        _TAPE.reset(token)


@contextmanager
def replaying(draws: Sequence[Tensor]) -> Iterator[None]:
    """Inside, the draws are ``draws``, in order (each must have the shape asked for); all must be used."""
    tape = _Tape(draws)
    token = _TAPE.set(tape)
    try:
        yield
    finally:
        _TAPE.reset(token)
    if len(tape.shapes) != len(draws):
        raise RuntimeError(f"this step drew {len(tape.shapes)} of the {len(draws)} noise tensors made for it "
                           "(its draws differ from the recorded step's)")
