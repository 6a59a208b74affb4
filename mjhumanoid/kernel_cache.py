"""numba's on-disk cache of the package's kernels, cleared as a whole when any module that defines one changes.

numba keys a cached function on its own source file only. The kernels here call each other across modules
(``tasks._step_outcome`` runs physics, motion and reward kernels; ``physics.act_kernel`` runs the stable-PD
kernel), so after an edit to one module, a cached caller elsewhere would keep running the old code. On import,
:func:`refresh` hashes the modules that define kernels and, when the hash differs from the one stored next to the
cache, deletes the cache files: everything then compiles once, from the current sources.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["KERNEL_MODULES", "refresh"]

#: The package's modules that define numba kernels.
KERNEL_MODULES = ("compiled_record", "mujoco_c", "stable_pd", "physics", "motion", "reward", "tasks")
_STAMP = "numba-kernels.sha256"


def sources_digest(package: Path) -> str:
    """SHA-256 over the sources of :data:`KERNEL_MODULES`, in that order."""
    digest = hashlib.sha256()
    for name in KERNEL_MODULES:
        digest.update((package / f"{name}.py").read_bytes())
    return digest.hexdigest()


def refresh(package: Path) -> bool:
    """Clear ``package/__pycache__``'s numba files if the kernel sources changed since they were written; True
    if it cleared them. Does nothing where that directory cannot be written (numba then caches elsewhere)."""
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
        for path in cache.glob("*.nb[ic]"):
            path.unlink(missing_ok=True)
        stamp.write_text(digest)
    except OSError:
        return False
    return True
