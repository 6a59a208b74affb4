"""Atomic, resumable checkpoints that load with ``torch.load(..., weights_only=True)``.

A checkpoint is a dict of tensors and plain Python values: the model's and the optimiser's state dicts, the
step, the config (:meth:`TrainConfig.to_dict`), the window samplers' states and every global random generator
(torch, numpy, python), stored as tensors and ints so that no arbitrary object is unpickled on load. It is
written to a temporary file beside the target and moved over it with ``os.replace``: a run killed while saving
leaves the previous checkpoint intact. It carries a SHA-256 digest of its content (every tensor's dtype, shape
and bytes, every plain value), recomputed on load, so one flipped byte inside a tensor is refused; a full disk
while saving is a :class:`~svae_torchrl.safe_files.DiskFullError`, and the previous checkpoint stays (the message
says whether there is one to resume from).
"""

from __future__ import annotations

import hashlib
import io
import os
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from svae_torchrl.safe_files import CorruptFileError, DiskFullError, atomic_write_bytes, free_bytes

DIGEST = "sha256"  # the payload entry holding the digest of everything else


def global_rng_state() -> dict[str, Any]:
    """torch's, numpy's and python's global generator states as tensors and plain values."""
    _, mt_keys, mt_pos, has_gauss, cached_gaussian = np.random.get_state()
    version, py_state, py_gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(mt_keys.astype(np.int64)), "pos": int(mt_pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached_gaussian)},
        "python": {"version": int(version), "state": torch.tensor(py_state, dtype=torch.int64), "gauss": py_gauss},
    }


def set_global_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`global_rng_state` captured."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(x) for x in p["state"].tolist()), p["gauss"]))


def _update_digest(digest: Any, value: Any) -> None:
    """Feed a canonical encoding of ``value`` (nested dicts, lists, tensors, plain values) into ``digest``."""
    if isinstance(value, torch.Tensor):
        tensor = value.detach().cpu().contiguous()
        digest.update(f"T{tensor.dtype}{tuple(tensor.shape)}".encode())
        digest.update(memoryview(tensor.reshape(-1).view(torch.uint8).numpy()) if tensor.numel() else b"")
    elif isinstance(value, Mapping):
        digest.update(f"D{len(value)}".encode())
        for key in sorted(value, key=repr):
            digest.update(repr(key).encode())
            _update_digest(digest, value[key])
    elif isinstance(value, (list, tuple)):
        digest.update(f"L{len(value)}".encode())
        for item in value:
            _update_digest(digest, item)
    elif value is None or isinstance(value, (bool, int, float, str)):
        digest.update(f"V{type(value).__name__}{value!r}".encode())
    else:
        raise TypeError(f"checkpoints hold tensors and plain values only, not {type(value).__name__}")


def payload_digest(payload: Mapping[str, Any]) -> str:
    """SHA-256 of ``payload`` without its :data:`DIGEST` entry."""
    digest = hashlib.sha256()
    _update_digest(digest, {k: v for k, v in payload.items() if k != DIGEST})
    return digest.hexdigest()


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Write ``payload`` with its digest to ``path`` atomically (temporary file in the same folder, then
    ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()  # serialised first: torch.save turns a write error into a bare RuntimeError
    torch.save({**payload, DIGEST: payload_digest(payload)}, buffer)
    previous = path.is_file()  # what a full disk leaves: the message must not promise a checkpoint that is not there
    try:
        atomic_write_bytes(path, buffer.getbuffer())
    except DiskFullError as err:
        kept = ("the previous checkpoint is intact: free space and rerun with --resume" if previous else
                "no checkpoint had been saved there yet, so there is nothing to resume: free space and start the "
                "run again (not with --resume)")
        raise DiskFullError(err.errno, f"no space left writing {path} ({free_bytes(path) / 1e6:.1f} MB free); "
                                       f"{kept}") from err


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (``weights_only=True``) and check its digest."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises RuntimeError, UnpicklingError, EOFError, ... on damaged files
        raise CorruptFileError(f"{path} cannot be read as a checkpoint ({type(err).__name__}: {err}); it is "
                               "damaged: delete it (and rerun without --resume) or restore a copy") from err
    if not isinstance(payload, dict) or DIGEST not in payload:
        raise CorruptFileError(f"{path} carries no {DIGEST} digest: it was not written by this version's "
                               "save_checkpoint; delete it and rerun without --resume")
    if payload_digest(payload) != payload[DIGEST]:
        raise CorruptFileError(f"{path} fails its {DIGEST} check: its content changed after it was written "
                               "(disk or copy damage, or an edit); delete it or restore a copy")
    return payload


def check_finite(state: Mapping[str, Any], where: str) -> None:
    """Raise naming the first floating tensor of a (nested) state dict with NaN or inf entries."""
    for key, value in state.items():
        if isinstance(value, Mapping):
            check_finite(value, f"{where}: {key}")
        elif isinstance(value, torch.Tensor) and value.is_floating_point() and not torch.isfinite(value).all():
            raise CorruptFileError(f"{where}: {key} holds non-finite values (NaN or inf)")
