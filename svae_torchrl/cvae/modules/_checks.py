"""Input checks shared by the modules: wrong shapes and non-finite values fail loudly, never silently."""

from __future__ import annotations

import torch
from torch import Tensor

from svae_torchrl.cvae.modules.vmap_mode import in_ensemble_call


def all_finite(x: Tensor) -> bool:
    """Whether every value of x is finite (True without looking inside the ensemble's vmap, see
    :mod:`~svae_torchrl.cvae.modules.vmap_mode`)."""
    return in_ensemble_call() or bool(torch.isfinite(x).all())


def check_input(x: Tensor, name: str, *, last_dim: int, min_ndim: int = 1) -> None:
    """Raise ValueError unless x is a floating tensor of shape [..., last_dim] with >= min_ndim dims, all finite."""
    if not isinstance(x, Tensor) or not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {type(x).__name__} {getattr(x, 'dtype', '')}")
    if x.ndim < min_ndim or x.shape[-1] != last_dim:
        raise ValueError(
            f"{name} must have shape [..., {last_dim}] with at least {min_ndim} dimension(s), got {tuple(x.shape)}"
        )
    if not all_finite(x):
        raise ValueError(f"{name} contains NaN or inf values")
