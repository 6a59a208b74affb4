"""Input checks shared by the modules: wrong shapes and non-finite values fail loudly, never silently."""

from __future__ import annotations

import torch
from torch import Tensor


def check_input(x: Tensor, name: str, *, last_dim: int, min_ndim: int = 1) -> None:
    """Raise ValueError unless x is a floating tensor of shape [..., last_dim] with >= min_ndim dims, all finite."""
    if not isinstance(x, Tensor) or not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {type(x).__name__} {getattr(x, 'dtype', '')}")
    if x.ndim < min_ndim or x.shape[-1] != last_dim:
        raise ValueError(
            f"{name} must have shape [..., {last_dim}] with at least {min_ndim} dimension(s), got {tuple(x.shape)}"
        )
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf values")
