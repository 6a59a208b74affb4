"""The job runner the reproduction's per-(task, seed) stages share (closed loop, learning speed): each job its own
``python -m MODULE JOB.json OUT.json`` process, ``workers`` at a time, its log beside its record; then only the
records made under the current key are returned, so a job that crashed this time never leaves an older run's
record in results.json."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from svae_torchrl.safe_files import atomic_write_json, read_json

__all__ = ["run_jobs", "spec_from_json"]


def spec_from_json(cls: type, fields: Mapping[str, object]):
    """A frozen spec dataclass from its JSON form (lists back to tuples)."""
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


def run_jobs(jobs: Sequence[dict], keys: Mapping[str, dict], folder: Path, module: str, workers: int,
             env: Mapping[str, str], label: str) -> tuple[dict[str, dict], list[str]]:
    """Run ``jobs`` (each with a ``"target"`` record path) as processes of ``module``; returns the records in
    ``folder`` whose key is the current one (``keys``: record stem -> key), and a note per crashed job."""

    def run(job: dict) -> str | None:
        target = Path(job["target"])
        job_file, log = target.with_suffix(".job.json"), target.with_suffix(".log")
        atomic_write_json(job_file, job)
        with open(log, "w") as stream:
            done = subprocess.run([sys.executable, "-m", module, str(job_file), str(target)], env=dict(env),
                                  stdout=stream, stderr=subprocess.STDOUT, check=False)
        if done.returncode:
            tail = " | ".join(log.read_text(errors="replace").splitlines()[-6:])
            return f"{label.upper().replace(' ', '-')} JOB {target.stem} crashed (exit {done.returncode}): {tail}"
        print(f"[{label}] wrote {target.name}", flush=True)
        return None

    with ThreadPoolExecutor(max_workers=workers) as pool:
        notes = [n for n in pool.map(run, jobs) if n]
    records = {}
    for stem, key in keys.items():
        path = folder / f"{stem}.json"
        record = read_json(path) if path.is_file() else None
        if record is not None and record.get("key") == key:
            records[stem] = record
    return records, notes
