"""Files that cannot be half-written or poisoned: atomic text writes, checksummed raw tensor files, clear errors.

* :func:`atomic_write_text` / :func:`atomic_write_json`: a temporary file beside the target, flushed and
  ``fsync``-ed, then renamed over it, so a reader sees the old file or the new one, never a torn one.
* :func:`write_tensors` / :func:`read_tensors`: every leaf of a TensorDict as one raw little-endian C-order file
  (``next/state.memmap``: the layout TensorDict memmaps use) written with ``write(2)`` (never through a memory
  map, so a full disk is an ``OSError``, not a SIGBUS), described by a manifest of plain JSON (file, dtype,
  shape, bytes, SHA-256). Reading opens each file read-only (no symlinks, regular files only), checks its size,
  and hashes the very bytes it keeps in memory, so nothing is unpickled, no file is grown back or written, and
  what was verified is what is used.
* :class:`DiskFullError`: an ``OSError`` naming the file and the free space when a write runs out of room.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import stat
import tempfile
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["DiskFullError", "CorruptFileError", "atomic_write_bytes", "atomic_write_text", "atomic_write_json",
           "write_tensors",
           "read_tensors", "sha256_of", "free_bytes"]

_DTYPES = {"float32": torch.float32, "float64": torch.float64, "int64": torch.int64, "int32": torch.int32,
           "bool": torch.bool, "uint8": torch.uint8}
_NAMES = {v: k for k, v in _DTYPES.items()}
_FILE = re.compile(r"[A-Za-z0-9_]+(/[A-Za-z0-9_]+)*\.memmap")
_CHUNK = 1 << 22
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


class DiskFullError(OSError):
    """A write ran out of disk space (or quota); the message names the file and the free space."""


class CorruptFileError(ValueError):
    """A stored file does not match its manifest (missing, wrong size, wrong checksum, bad manifest entry)."""


def free_bytes(path: str | os.PathLike) -> int:
    """Free bytes on the file system holding ``path`` (or its nearest existing parent)."""
    path = Path(path).absolute()
    while not path.exists():
        path = path.parent
    return shutil.disk_usage(path).free


def _disk_full(path: Path, err: OSError) -> DiskFullError:
    return DiskFullError(err.errno, f"no space left on the device writing {path} ({free_bytes(path) / 1e6:.1f} MB "
                                    "free); free some space and rerun: finished work is kept")


def atomic_write_bytes(path: str | os.PathLike, data: bytes | memoryview) -> None:
    """Write ``data`` to ``path`` atomically: temporary file in the same folder, fsync, rename over ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(err, OSError) and err.errno in _NO_SPACE:
            raise _disk_full(path, err) from err
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` (UTF-8)."""
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | os.PathLike, value: object) -> None:
    """:func:`atomic_write_text` of ``value`` as indented JSON."""
    atomic_write_text(path, json.dumps(value, indent=1))


def sha256_of(data: bytes | memoryview) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_name(key: tuple[str, ...]) -> str:
    return "/".join(key) + ".memmap"


def write_tensors(td: TensorDictBase, folder: str | os.PathLike) -> dict:
    """Write every tensor leaf of ``td`` under the new folder ``folder`` (fsync-ed); returns the manifest
    ``{"num_rows": N, "fields": {"next/state": {"file", "dtype", "shape", "bytes", "sha256"}, ...}}``."""
    folder = Path(folder)
    folder.mkdir(parents=True)
    fields = {}
    leaves = [(k,) if isinstance(k, str) else tuple(k) for k in td.keys(include_nested=True, leaves_only=True)]
    for key in sorted(leaves):
        tensor = td.get(key).detach().cpu().contiguous()
        if tensor.dtype not in _NAMES:
            raise TypeError(f"{'/'.join(key)}: dtype {tensor.dtype} cannot be stored; use one of {sorted(_DTYPES)}")
        raw = memoryview(tensor.numpy()).cast("B")
        name = _file_name(key)
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            with open(path, "xb") as f:
                f.write(raw)
                f.flush()
                os.fsync(f.fileno())
        except OSError as err:
            if err.errno in _NO_SPACE:
                raise _disk_full(path, err) from err
            raise
        fields["/".join(key)] = {"file": name, "dtype": _NAMES[tensor.dtype], "shape": list(tensor.shape),
                                 "bytes": len(raw), "sha256": sha256_of(raw)}
    return {"num_rows": int(td.batch_size[0]) if td.batch_dims else 1, "fields": fields}


def _read_verified(folder: Path, name: str, spec: dict, where: str) -> torch.Tensor:
    """One field's file, checked against its manifest entry, as a tensor in memory."""
    if not isinstance(spec, dict) or not {"file", "dtype", "shape", "bytes", "sha256"} <= set(spec):
        raise CorruptFileError(f"{where}: the entry of {name!r} lacks file, dtype, shape, bytes or sha256")
    file, dtype, shape = spec["file"], spec["dtype"], spec["shape"]
    if not isinstance(file, str) or not _FILE.fullmatch(file) or file != f"{name}.memmap":
        raise CorruptFileError(f"{where}: {name!r} names the file {file!r}; only its own relative "
                               f"name {name}.memmap is allowed")
    if dtype not in _DTYPES:
        raise CorruptFileError(f"{where}: {name!r} has dtype {dtype!r}; allowed: {sorted(_DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0
                                              for n in shape):
        raise CorruptFileError(f"{where}: {name!r} has shape {shape!r}; expected a list of integers >= 0")
    itemsize = torch.empty((), dtype=_DTYPES[dtype]).element_size()
    expected = int(np.prod(shape, dtype=np.int64)) * itemsize
    path = folder / file
    if spec["bytes"] != expected:
        raise CorruptFileError(f"{where}: {name!r} claims {spec['bytes']} bytes but shape {shape} of {dtype} is "
                               f"{expected}")
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError as err:
        raise CorruptFileError(f"{path} is missing (listed in {where}); the dataset is incomplete") from err
    except OSError as err:
        raise CorruptFileError(f"{path} cannot be opened read-only as a regular file ({err})") from err
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(f.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise CorruptFileError(f"{path} is not a regular file")
        if info.st_size != expected:
            raise CorruptFileError(f"{path} is {info.st_size} bytes, {where} says {expected} (shape {shape}, "
                                   f"{dtype}): the file is truncated or was replaced")
        array = np.empty(shape, dtype=np.dtype(dtype))
        view = memoryview(array).cast("B") if expected else memoryview(b"")
        digest, done = hashlib.sha256(), 0
        while done < expected:
            n = f.readinto(view[done:done + _CHUNK])
            if not n:
                raise CorruptFileError(f"{path} ended after {done} of {expected} bytes while being read")
            digest.update(view[done:done + n])
            done += n
    if digest.hexdigest() != spec["sha256"]:
        raise CorruptFileError(f"{path} fails its SHA-256 check (listed in {where}): the bytes changed since it "
                               "was written; recollect this skill")
    if dtype == "bool" and expected and array.view(np.uint8).max() > 1:
        raise CorruptFileError(f"{path}: boolean entries other than 0 and 1")
    return torch.from_numpy(array)


def read_tensors(folder: str | os.PathLike, manifest: dict, *, where: str) -> TensorDict:
    """The TensorDict [num_rows] that :func:`write_tensors` wrote under ``folder``, every file checked against
    ``manifest`` (``where`` names the manifest in error messages)."""
    folder = Path(folder)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("fields"), dict) \
            or not isinstance(manifest.get("num_rows"), int) or manifest["num_rows"] < 0:
        raise CorruptFileError(f"{where}: the storage manifest needs 'num_rows' (int >= 0) and 'fields' (object)")
    rows = manifest["num_rows"]
    out = TensorDict({}, batch_size=[rows])
    for name, spec in manifest["fields"].items():
        tensor = _read_verified(folder, name, spec, where)
        if tensor.ndim < 1 or tensor.shape[0] != rows:
            raise CorruptFileError(f"{where}: {name!r} has {tuple(tensor.shape)} rows, the storage {rows}")
        out.set(tuple(name.split("/")), tensor)
    return out
