"""Training-run folders that still work after a move or under another spelling (their lock:
:mod:`svae_torchrl.folder_lock`).

* :func:`portable_config`: a run's config values with its paths (``out_dir``, ``data``, ``init_from``) written
  relative to the run folder, so a run recorded as ``--out /abs/dir`` is the same run as ``--out dir`` from the
  parent, and a moved output folder (with its dataset inside) is still the same run.
* :func:`dataset_fingerprint`: what identifies a dataset independently of where it lies: the SHA-256s its card
  records for the skills used.
* :data:`RUN_OUTPUT`, :func:`used_output`: everything a training run writes in its folder, and which of it an
  earlier run left there (a fresh run refuses to start over any of it without --resume or --overwrite).
* :func:`run_log_files`: the log files a run writes under ``logs/`` (what ``--overwrite`` deletes and a resume
  truncates), so a user's own file in ``logs/`` is never touched.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from svae_torchrl.rl.data import read_card

__all__ = ["CHECKPOINT", "FINAL_EVAL", "LOGS", "LOG_GROUPS", "PATH_FIELDS", "RUN_OUTPUT", "SELECTED",
           "dataset_fingerprint", "portable_config", "run_log_files", "used_output"]

#: What a training run leaves in its folder besides its logs.
CHECKPOINT = "checkpoint.pt"  # the latest state (model, optimiser, generators, sampler, training seconds)
SELECTED = "selected.pt"  # weights of the evaluation with the lowest validation generation MSE
FINAL_EVAL = "final_eval.json"  # the selected model on the test windows (written when a run finishes)
LOGS = "logs"  # TorchRL's logger: CSV under logs/scalars/<group>/<name>.csv, or TensorBoard's event files
LOG_GROUPS = ("train", "eval", "validation")  # the first part of every scalar name a run logs
#: Everything ``train`` writes in ``out_dir`` (besides its ``.lock``), in the order an error lists them.
RUN_OUTPUT = (CHECKPOINT, SELECTED, FINAL_EVAL, LOGS)
PATH_FIELDS = ("out_dir", "data", "init_from")  # the TrainConfig fields that are paths


def portable_config(values: Mapping[str, object], run_dir: str | os.PathLike, *, stored: bool = False
                    ) -> dict[str, object]:
    """A config's ``values`` as JSON types (tuples as lists), with the non-empty :data:`PATH_FIELDS` as paths
    relative to ``run_dir``, so two spellings or a moved folder compare equal. Relative paths are read from the
    current directory, or from ``run_dir`` when ``stored`` (values that this function wrote before)."""
    base = Path(run_dir).resolve()
    out = json.loads(json.dumps(dict(values)))
    for key in PATH_FIELDS:
        if out.get(key):
            value = base / out[key] if stored else Path(out[key])
            out[key] = os.path.relpath(value.resolve(), base)
    return out


def dataset_fingerprint(root: str | os.PathLike, skills: Sequence[str]) -> str:
    """The dataset's identity for ``skills``: SHA-256 over the checksums its card records (not its path)."""
    card = read_card(root)["skills"]
    record = {s: sorted((k, f["sha256"]) for k, f in card[s]["storage"]["fields"].items())
              for s in skills if s in card and "storage" in card[s]}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def used_output(folder: str | os.PathLike, names: Sequence[str] = RUN_OUTPUT) -> list[str]:
    """Which of ``names`` (files or folders; default everything a run writes) exist in ``folder`` (a dangling
    symlink counts: it is there)."""
    return [n for n in names if os.path.lexists(Path(folder) / n)]


def run_log_files(folder: str | os.PathLike) -> list[Path]:
    """The files a run's logger wrote under ``folder/logs``: CSV scalars of the run's groups
    (``logs/scalars/{train,eval,validation}/**.csv``) and TensorBoard event files (``logs/events.out.tfevents.*``);
    regular files only, symlinks never followed."""
    logs = Path(folder) / LOGS
    found = [*logs.glob("events.out.tfevents.*")]
    for group in LOG_GROUPS:
        root = logs / "scalars" / group
        if root.is_dir() and not root.is_symlink():
            found += root.rglob("*.csv")
    return sorted(p for p in found if p.is_file() and not p.is_symlink())
