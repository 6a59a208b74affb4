"""Files that cannot be half-written or poisoned: atomic text writes, checksummed raw tensor files, clear errors.

* :func:`atomic_write_text` / :func:`atomic_write_json`: a temporary file beside the target, flushed and
  ``fsync``-ed, then renamed over it, so a reader sees the old file or the new one, never a torn one.
* :func:`write_tensors` / :func:`read_tensors`: every leaf of a TensorDict as one raw little-endian C-order file
  (``next/state.memmap``: the layout TensorDict memmaps use) written with ``write(2)`` (never through a memory
  map, so a full disk is an ``OSError``, not a SIGBUS), described by a manifest of plain JSON (file, dtype,
  shape, bytes, SHA-256). Reading opens each file read-only and non-blocking (no symlinks; a FIFO, device or
  folder is refused without waiting on it), checks every declared size against the manifest, :data:`MAX_FILE_BYTES`
  and the available memory before allocating, and hashes the very bytes it keeps in memory (a file with holes is
  hashed streaming first, so a sparse file is refused before its size is allocated), so nothing is unpickled, no
  file is grown back or written, and what was verified is what is used.
* :func:`read_json` / :func:`loads_json`: JSON from a regular file, with a nesting depth limit, integers beyond
  64 bits read as floats (so type checks refuse them), every failure a :class:`CorruptFileError` naming the file.
* :class:`DiskFullError`: an ``OSError`` naming the file and the free space when a write runs out of room.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import re
import shutil
import stat
import tempfile
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["DiskFullError", "CorruptFileError", "MAX_FILE_BYTES", "MAX_JSON_BYTES", "MAX_JSON_DEPTH",
           "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "available_memory", "write_tensors",
           "read_json", "loads_json", "open_regular", "read_tensors", "sha256_of", "free_bytes"]

_DTYPES = {"float32": torch.float32, "float64": torch.float64, "int64": torch.int64, "int32": torch.int32,
           "bool": torch.bool, "uint8": torch.uint8}
_NAMES = {v: k for k, v in _DTYPES.items()}
_FILE = re.compile(r"[A-Za-z0-9_]+(/[A-Za-z0-9_]+)*\.memmap")
_CHUNK = 1 << 22
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
#: Ceilings of what a manifest may declare: one file's bytes, one dimension, the number of dimensions.
MAX_FILE_BYTES, _MAX_DIM, _MAX_NDIM = 1 << 38, 1 << 40, 8
#: Ceilings of a JSON file (cards, manifests, configs): its size and how deeply its arrays and objects nest.
MAX_JSON_BYTES, MAX_JSON_DEPTH = 1 << 28, 64
_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISLNK, "a symlink"))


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


def available_memory() -> int:
    """Bytes of memory the kernel says can be allocated without swapping (``MemAvailable``; else free pages)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 1 << 62  # unknown: no memory bound


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def open_regular(path: str | os.PathLike, *, follow: bool = True) -> tuple[int, os.stat_result]:
    """A read-only descriptor of the regular file ``path`` and its ``fstat``, opened non-blocking so a FIFO or
    device is refused at once instead of hanging the reader (``follow=False``: a symlink is refused too).
    Raises ``FileNotFoundError`` when nothing is there and :class:`CorruptFileError` saying what is there."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | (0 if follow else getattr(os, "O_NOFOLLOW", 0))
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise
    except OSError as err:
        kind = "a symlink" if err.errno == errno.ELOOP else f"unreadable ({err.strerror})"
        raise CorruptFileError(f"{path} cannot be opened read-only as a regular file: it is {kind}") from None
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode):
        os.close(fd)
        raise CorruptFileError(f"{path} cannot be opened read-only as a regular file: it is {_kind(info.st_mode)}")
    if hasattr(os, "set_blocking"):
        os.set_blocking(fd, True)
    return fd, info


def _json_int(text: str) -> int | float:
    """An integer of at most 18 digits (below 2**63) as an int, a longer one as a float (type checks refuse it)."""
    return int(text) if len(text.lstrip("-")) <= 18 else float(text)


def loads_json(text: str, where: str | os.PathLike, *, max_depth: int = MAX_JSON_DEPTH) -> object:
    """``text`` parsed as JSON, refusing nesting deeper than ``max_depth``; every failure (bad syntax, deep
    nesting, absurd numbers) is a :class:`CorruptFileError` naming ``where``."""
    brackets = np.frombuffer(_JSON_STRING.sub("", text).encode(), dtype=np.uint8)
    steps = (brackets == ord("[")).astype(np.int64) + (brackets == ord("{")) - (brackets == ord("]")) \
        - (brackets == ord("}"))
    depth = int(np.cumsum(steps).max()) if steps.size else 0
    if depth > max_depth:
        raise CorruptFileError(f"{where}: JSON nested {depth} deep, beyond the {max_depth} a valid file needs")
    try:
        return json.loads(text, parse_int=_json_int)
    except (ValueError, RecursionError, OverflowError) as err:  # JSONDecodeError is a ValueError
        raise CorruptFileError(f"{where} is not valid JSON ({err})") from None


def read_json(path: str | os.PathLike, *, max_bytes: int = MAX_JSON_BYTES) -> object:
    """The JSON value of the regular file ``path`` (see :func:`open_regular` and :func:`loads_json`), at most
    ``max_bytes`` long; ``FileNotFoundError`` if it is missing, else :class:`CorruptFileError` naming it."""
    fd, info = open_regular(path)
    with os.fdopen(fd, "rb") as f:
        if info.st_size > max_bytes:
            raise CorruptFileError(f"{path} is {info.st_size} bytes, beyond the {max_bytes} a JSON file here may be")
        raw = f.read(info.st_size + 1)  # not max_bytes: read(n) allocates n bytes up front
    try:
        text = raw.decode()
    except UnicodeDecodeError as err:
        raise CorruptFileError(f"{path} is not valid JSON ({err})") from None
    return loads_json(text, path)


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


def _checked_spec(folder: Path, name: str, spec: object, where: str) -> tuple[Path, str, list[int], int]:
    """(path, dtype, shape, bytes) of one manifest entry, every declared number checked before anything is read."""
    if not isinstance(spec, dict) or not {"file", "dtype", "shape", "bytes", "sha256"} <= set(spec):
        raise CorruptFileError(f"{where}: the entry of {name!r} lacks file, dtype, shape, bytes or sha256")
    file, dtype, shape = spec["file"], spec["dtype"], spec["shape"]
    if not isinstance(file, str) or not _FILE.fullmatch(file) or file != f"{name}.memmap":
        raise CorruptFileError(f"{where}: {name!r} names the file {file!r}; only its own relative "
                               f"name {name}.memmap is allowed")
    if dtype not in _DTYPES:
        raise CorruptFileError(f"{where}: {name!r} has dtype {dtype!r}; allowed: {sorted(_DTYPES)}")
    if not isinstance(shape, list) or len(shape) > _MAX_NDIM or not all(
            isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= _MAX_DIM for n in shape):
        raise CorruptFileError(f"{where}: {name!r} has shape {shape!r}; expected a list of at most {_MAX_NDIM} "
                               f"integers in 0..{_MAX_DIM}")
    expected = math.prod(shape) * torch.empty((), dtype=_DTYPES[dtype]).element_size()  # exact: no wrap-around
    if spec["bytes"] != expected:
        raise CorruptFileError(f"{where}: {name!r} claims {spec['bytes']!r} bytes but shape {shape} of {dtype} is "
                               f"{expected}")
    if expected > MAX_FILE_BYTES:
        raise CorruptFileError(f"{where}: {name!r} declares {expected} bytes, beyond the {MAX_FILE_BYTES} a "
                               "dataset file may hold")
    if not isinstance(spec["sha256"], str):
        raise CorruptFileError(f"{where}: {name!r} has sha256 {spec['sha256']!r}; expected a hex string")
    return folder / file, dtype, shape, expected


def _stream_digest(f, size: int, path: Path) -> str:
    """SHA-256 of the next ``size`` bytes of ``f``, read in chunks into one small buffer."""
    digest, buffer, done = hashlib.sha256(), bytearray(min(_CHUNK, size)), 0
    view = memoryview(buffer)
    while done < size:
        n = f.readinto(view[:min(_CHUNK, size - done)])
        if not n:
            raise CorruptFileError(f"{path} ended after {done} of {size} bytes while being read")
        digest.update(view[:n])
        done += n
    return digest.hexdigest()


def _read_verified(folder: Path, name: str, spec: dict, where: str) -> torch.Tensor:
    """One field's file, checked against its manifest entry, as a tensor in memory."""
    path, dtype, shape, expected = _checked_spec(folder, name, spec, where)
    try:
        fd, info = open_regular(path, follow=False)
    except FileNotFoundError as err:
        raise CorruptFileError(f"{path} is missing (listed in {where}); the dataset is incomplete") from err
    with os.fdopen(fd, "rb") as f:
        if info.st_size != expected:
            raise CorruptFileError(f"{path} is {info.st_size} bytes, {where} says {expected} (shape {shape}, "
                                   f"{dtype}): the file is truncated or was replaced")
        if expected and info.st_blocks * 512 < expected:  # holes (a sparse file): verify before allocating
            if _stream_digest(f, expected, path) != spec["sha256"]:
                raise CorruptFileError(f"{path} fails its SHA-256 check (listed in {where}; a file with holes, "
                                       "checked before reading it into memory): recollect this skill")
            f.seek(0)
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
    rows, fields = manifest["num_rows"], manifest["fields"]
    for name in fields:
        parts = name.split("/")
        clash = next(("/".join(parts[:i]) for i in range(1, len(parts)) if "/".join(parts[:i]) in fields), None)
        if clash is not None:
            raise CorruptFileError(f"{where}: entries {clash!r} and {name!r} clash (one cannot be both a tensor "
                                   "and a folder of tensors)")
    total = sum(_checked_spec(folder, name, spec, where)[3] for name, spec in fields.items())
    if total > (free := available_memory()):
        raise CorruptFileError(f"{where}: the storage declares {total / 1e9:.2f} GB, more than the "
                               f"{free / 1e9:.2f} GB of memory available to load it")
    out = TensorDict({}, batch_size=[rows])
    for name, spec in fields.items():
        tensor = _read_verified(folder, name, spec, where)
        if tensor.ndim < 1 or tensor.shape[0] != rows:
            raise CorruptFileError(f"{where}: {name!r} has {tuple(tensor.shape)} rows, the storage {rows}")
        out.set(tuple(name.split("/")), tensor)
    return out
