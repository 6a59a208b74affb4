"""numba's on-disk cache of the package's kernels, cleared as a whole when any module that defines one changes.

numba keys a cached function on its own source file only. The kernels here call each other across modules
(``control_step.control_step_kernel`` runs physics, stable-PD, motion and reward kernels), so after an edit to one
module, a cached caller elsewhere would keep running the old code. On import, :func:`refresh` hashes every module
of the package that uses numba, in subpackages too (:func:`kernel_modules`: found by reading the sources, so a new
or moved kernel module is covered without a list to keep) and, when the hash differs from the one stored next to
the cache, deletes the cache files of every ``__pycache__`` in the package: everything then compiles once, from the
current sources.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

__all__ = ["kernel_modules", "refresh", "sources_digest"]

_STAMP = "numba-kernels.sha256"


def kernel_modules(package: Path) -> tuple[str, ...]:
    """The package's modules, in any subpackage, that import numba (all that can define or type compiled code), as
    paths relative to the package without ``.py`` (``"physics"``, ``"experts/kernels"``), sorted."""
    return tuple(sorted(path.relative_to(package).with_suffix("").as_posix() for path in package.rglob("*.py")
                        if path.stem != "kernel_cache" and "__pycache__" not in path.parts
                        and re.search(rb"^\s*(import|from) numba", path.read_bytes(), re.MULTILINE)))


def sources_digest(package: Path) -> str:
    """SHA-256 over the names and sources of :func:`kernel_modules`."""
    digest = hashlib.sha256()
    for name in kernel_modules(package):
        digest.update(name.encode() + b"\0" + (package / f"{name}.py").read_bytes())
    return digest.hexdigest()


def refresh(package: Path) -> bool:
    """Clear the numba files of every ``__pycache__`` in ``package`` if the kernel sources changed since they were
    written (the stamp lives in ``package/__pycache__``); True if it cleared them. Does nothing where that directory
    cannot be written (numba then caches elsewhere)."""
    cache = package / "__pycache__"
    stamp = cache / _STAMP
    digest = sources_digest(package)
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    try:
        cache.mkdir(exist_ok=True)
        for path in package.rglob("__pycache__/*.nb[ic]"):
            path.unlink(missing_ok=True)
        stamp.write_text(digest)
    except OSError:
        return False
    return True
