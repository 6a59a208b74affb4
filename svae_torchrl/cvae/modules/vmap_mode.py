"""Whether the modules run inside the ensemble's ``torch.vmap`` (:mod:`svae_torchrl.cvae.ensemble`).

There a tensor's values cannot steer Python, and PyTorch has no batching rule for its fused LSTM; so inside
:func:`ensemble_call` the finite-value checks are skipped (shapes are still checked: the ensemble checks its
inputs before the call and its losses after), the encoder runs its LSTM unrolled over time (same weights, same
maths to rounding) and random draws come from the ensemble's :class:`~svae_torchrl.cvae.modules.noise.NoiseTape`.
"""

from __future__ import annotations

import contextvars
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["ensemble_call", "in_ensemble_call"]

_IN_ENSEMBLE = contextvars.ContextVar("in_ensemble_call", default=False)


@contextmanager
def ensemble_call() -> Iterator[None]:
    """Mark the code inside as running under the ensemble's vmap."""
    token = _IN_ENSEMBLE.set(True)
    try:
        yield
    finally:
        _IN_ENSEMBLE.reset(token)


def in_ensemble_call() -> bool:
    return _IN_ENSEMBLE.get()
