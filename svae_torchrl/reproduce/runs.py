"""Training stage: every (task, objective, seed) run as its own ``python -m svae_torchrl.cvae.training`` process,
``workers`` at a time, or each started by a Ray task (``ray_init``: a local Ray, or a cluster's nodes sharing this
checkout and ``out``), each from a typed config file.

Each run's :class:`~svae_torchrl.cvae.config.TrainConfig` is planned in process (the preset's and the command line's
overrides checked there, a run with an invalid one recorded as failed with the reason) and written to
``config.json`` in its folder: the record of the run, which ``python -m svae_torchrl.cvae.training --config
<run>/config.json`` reads back (paths in it are absolute). The run writes ``train.log`` (its whole output) and,
when it exits cleanly, ``done.json`` (the config that finished, its paths relative to the run folder, and its wall
time; for a bootstrap run, the SHA-256 of the weights it started from). A run whose ``done.json`` holds the
same config (and starting weights) is skipped; one with a checkpoint but no ``done.json``
(interrupted) continues with ``--resume``. A run that fails is recorded with the tail of its log and does not
stop the others.
"""

from __future__ import annotations

import dataclasses
import errno
import fnmatch
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from tqdm import tqdm

from svae_torchrl.checkpoint import load_checkpoint
from svae_torchrl.config_cli import override, write_config_file
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.run_folder import CHECKPOINT, PATH_FIELDS, SELECTED, portable_config
from svae_torchrl.folder_lock import UnusableFolderError
from svae_torchrl.reproduce.presets import Preset
from svae_torchrl.rl.ray_backend import ray_tasks
from svae_torchrl.safe_files import atomic_write_json, sha256_of

__all__ = ["RunSpec", "RunResult", "plan_runs", "base_config", "run_all", "DONE", "CONFIG"]

TRAIN_MODULE = "svae_torchrl.cvae.training"  # run as python -m, so an installed package needs no checkout
DONE, LOG, CONFIG = "done.json", "train.log", "config.json"
#: Rough time per step relative to cvae at the default model (measured here): longest runs start first.
_RELATIVE_STEP_COST = {"cvae": 1.0, "composition_kl": 2.0, "variational_mi": 2.5, "nonvariational_mi": 3.0}
_TAIL_LINES = 12


@dataclass(frozen=True)
class RunSpec:
    """One training run: its identity, its folder and its config (``resume`` / ``overwrite`` are chosen when it
    runs). A run whose overrides were invalid has no config and ``error`` says why."""

    task: str
    objective: str
    seed: int
    out_dir: Path
    config: TrainConfig | None
    protocol: str = "main"  # "paper", "main", "zeroshot" or "bootstrap" (svae_torchrl.reproduce.presets.PROTOCOLS)
    variant: str = ""  # e.g. "@lmbda0.3" in a lambda sweep
    error: str = ""

    @property
    def label(self) -> str:
        """The objective as results name it: with its sweep variant."""
        return self.objective + self.variant

    @property
    def id(self) -> str:
        middle = "" if self.protocol == "main" else f"{self.protocol}/"
        return f"{self.task}/{middle}{self.label}/seed{self.seed}"

    def record(self) -> dict[str, object]:
        """The config as ``done.json`` keeps it: JSON types, paths relative to the run folder."""
        return portable_config(self.config.to_dict(), self.out_dir)

    @property
    def parent_id(self) -> str | None:
        """The zero-shot run a bootstrap run starts from (None for the other protocols)."""
        if self.protocol != "bootstrap":
            return None
        return RunSpec(self.task, self.objective, self.seed, Path(), None, "zeroshot", self.variant).id


@dataclass(frozen=True)
class RunResult:
    spec: RunSpec
    status: str  # "done" (trained now), "skipped" (finished before) or "failed"
    wall_s: float  # this run's training time (for a skipped run: when it was trained)
    returncode: int = 0
    tail: str = ""  # last lines of the log of a failed run
    train_s: float | None = None  # training seconds over all the run's starts (None: unknown, see _train_s)

    @property
    def finished(self) -> bool:
        return self.status != "failed"

    @property
    def where(self) -> str:
        """Where a failure's details are: the exit status and log, or that the run never started."""
        if self.spec.config is None:
            return "not started: its config is invalid"
        return f"exit {self.returncode}; log {self.spec.out_dir / LOG}"


def base_config(preset: Preset, task: str, demos: Path) -> TrainConfig:
    """The config every run of ``task`` shares: the preset's budget, its ``train`` overrides, the task's
    window and zero-shot control set (raises for an invalid override before any run starts)."""
    config = TrainConfig(data=str(demos), complex_skill=task, steps=preset.steps, eval_interval=preset.eval_interval,
                         progress=False)
    config = override(config, preset.train)
    window = dict(preset.windows).get(task)
    return dataclasses.replace(config, complex_window=window or config.complex_window,
                               control_subskills=preset.control_subskills(task) or config.control_subskills)


def _variants(preset: Preset, objective: str) -> list[tuple[str, dict[str, float]]]:
    """(label suffix, config changes) of each lambda of the sweep for a shaping objective; one plain run else."""
    if objective == "cvae" or not preset.lambdas:
        return [("", {})]
    return [(f"@lmbda{value:g}", {"lmbda": float(value)}) for value in preset.lambdas]


def _protocol_changes(preset: Preset, protocol: str, seed: int, zeroshot_dir: Path) -> dict[str, object]:
    if protocol == "paper":  # section 4: the subskills reconstructed; the complex demos only through tau~ from
        # their posterior (eqs. 6, 7); each seed its own episode split, so seeds replicate the data too
        return {"reconstruct": ("subskills",), "tau_source": "complex_posterior", "split_seed": seed}
    steps = {"steps": preset.protocol_steps} if preset.protocol_steps else {}
    if protocol == "zeroshot":  # no complex demo in training; tau~ from V (the complex posterior is not there)
        return {**steps, "train_on_complex": False, "tau_source": "subskill_sum"}
    if protocol == "bootstrap":
        return {**steps, "init_from": str(zeroshot_dir / SELECTED)}
    return {}


def _absolute_paths(config: TrainConfig) -> TrainConfig:
    """``config`` with its paths absolute, so its file means the same from any directory."""
    return dataclasses.replace(config, **{k: str(Path(getattr(config, k)).absolute())
                                          for k in PATH_FIELDS if getattr(config, k)})


def plan_runs(preset: Preset, out: Path, demos: Path,
              overrides: Sequence[tuple[str, Mapping[str, object]]] = ()) -> list[RunSpec]:
    """Every run of the preset; ``overrides`` are (fnmatch pattern on the run id, {TrainConfig field: value} on
    top)."""
    specs = []
    bases = {task: base_config(preset, task, demos) for task in preset.tasks}
    for protocol in preset.protocols:
        for task in preset.tasks:
            for objective in preset.objectives:
                if protocol in ("zeroshot", "bootstrap") and objective not in preset.zeroshot_objectives:
                    continue
                if protocol == "paper" and objective not in preset.paper_runs():
                    continue
                for variant, variant_changes in _variants(preset, objective):
                    for seed in preset.seeds:
                        spec = RunSpec(task, objective, seed, Path(), None, protocol, variant)
                        run_dir = out / "runs" / Path(spec.id)
                        zeroshot_dir = out / "runs" / Path(RunSpec(task, objective, seed, Path(), None, "zeroshot",
                                                                   variant).id)
                        extra = {k: v for pattern, changes in overrides if fnmatch.fnmatchcase(spec.id, pattern)
                                 for k, v in changes.items()}
                        try:
                            base = override(bases[task], preset.objective_train.get(objective, {}))
                            config = dataclasses.replace(
                                base, objective=objective, seed=seed, **variant_changes,
                                **_protocol_changes(preset, protocol, seed, zeroshot_dir), out_dir=str(run_dir))
                            config = _absolute_paths(override(config, extra))
                        except ValueError as err:
                            specs.append(dataclasses.replace(spec, out_dir=run_dir,
                                                             error=f"invalid training config: {err}"))
                        else:
                            specs.append(dataclasses.replace(spec, out_dir=run_dir, config=config))
    return specs


def _recorded_config(done: Mapping[str, object], run_dir: Path) -> dict[str, object] | None:
    """The config a ``done.json`` records; one written before runs had config files records the train.py
    arguments (paths relative to the run folder), read back as that config."""
    if "config" in done:
        return portable_config(done["config"], run_dir, stored=True)
    try:
        return portable_config(TrainConfig.from_args(done["args"]).to_dict(), run_dir, stored=True)
    except (KeyError, TypeError, ValueError):
        return None


def _init_digest(config: TrainConfig) -> str | None:
    """SHA-256 of the weights a run starts from (``init_from``; None without, or when the file is absent)."""
    path = Path(config.init_from) if config.init_from else None
    return sha256_of(path.read_bytes()) if path is not None and path.is_file() else None


def _finished_before(spec: RunSpec) -> dict | None:
    """The run's ``done.json`` if it records this config (paths compared relative to the run folder) and, for a
    run that starts from other weights, those same weights (a retrained zero-shot parent retrains its
    bootstrap run)."""
    try:
        done = json.loads((spec.out_dir / DONE).read_text())
    except (OSError, json.JSONDecodeError):
        return None  # absent or cut: not finished
    if not isinstance(done, dict) or _recorded_config(done, spec.out_dir) != spec.record():
        return None
    return done if done.get("init_from_sha256") == _init_digest(spec.config) else None


def _tail(path: Path, offset: int) -> str:
    """The last lines of a log, from byte ``offset`` on (this attempt's output only)."""
    with path.open("rb") as f:
        f.seek(offset)
        lines = f.read().decode(errors="replace").splitlines()
    return "\n".join(lines[-_TAIL_LINES:])


def _open_log(path: Path) -> IO[str]:
    """``path`` opened for appending, never through a link (a linked ``train.log`` is refused, naming it)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise UnusableFolderError(f"{path} is a symlink; a run writes its log only to a file of its own: "
                                      "remove the link and rerun") from None
        raise
    return os.fdopen(fd, "a")


def execute(spec: RunSpec, env: Mapping[str, str]) -> RunResult:
    """Run (or resume, or skip) one training run in its own process, from its ``config.json``."""
    if spec.config is None:  # refused before anything ran: what the folder holds stays as it is
        return RunResult(spec, "failed", 0.0, 2, spec.error)
    done = _finished_before(spec)
    if done is not None:
        return RunResult(spec, "skipped", float(done["wall_s"]), train_s=_train_s(done))
    config = write_config_file(spec.config, spec.out_dir / CONFIG)  # a stale done.json stays until replaced
    resume = "--resume" if (spec.out_dir / CHECKPOINT).is_file() else "--overwrite"
    cmd = [sys.executable, "-m", TRAIN_MODULE, "--config", str(config), resume]
    start = time.perf_counter()
    with _open_log(spec.out_dir / LOG) as log:
        offset = log.tell()
        log.write(f"$ {shlex.join(cmd)}\n")
        log.flush()
        code = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(env)).returncode
    wall = time.perf_counter() - start
    if code:
        return RunResult(spec, "failed", wall, code, _tail(spec.out_dir / LOG, offset))
    done = {"config": spec.record(), "wall_s": wall, "resumed": resume == "--resume",
            "init_from_sha256": _init_digest(spec.config),
            "train_s": load_checkpoint(spec.out_dir / CHECKPOINT).get("train_s")}  # the final step's checkpoint
    atomic_write_json(spec.out_dir / DONE, done)
    return RunResult(spec, "done", wall, train_s=_train_s(done))


def _train_s(done: Mapping[str, object]) -> float | None:
    """A finished run's training seconds over all its starts, as its final checkpoint recorded them (None: one
    start was from a checkpoint written before they were); for a run finished before then, its one start's wall
    time, or None if it was resumed (the earlier starts' time is lost)."""
    if "train_s" in done:
        return done["train_s"]
    return None if done.get("resumed") else float(done["wall_s"])


@contextmanager
def _threads(workers: int) -> Iterator[Callable[..., Future]]:
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        yield pool.submit
    finally:  # on Ctrl-C start no further run (the running ones get the terminal's SIGINT themselves)
        pool.shutdown(wait=True, cancel_futures=True)


def run_all(specs: Sequence[RunSpec], workers: int, env: Mapping[str, str], *, ray_init: dict | None = None
            ) -> list[RunResult]:
    """Every run, ``workers`` processes at a time (the costliest first), or as Ray tasks of one CPU each with
    ``ray_init`` (``ray.init`` arguments, :func:`~svae_torchrl.rl.ray_backend.ray_init_config`: as many at a time as
    the cluster has CPUs); bootstrap runs in a second wave, after the zero-shot runs they start from (one whose
    zero-shot run failed is reported failed, not started). Results in the order of ``specs``."""
    results: dict[str, RunResult] = {}
    waves = [[s for s in specs if s.protocol != "bootstrap"], [s for s in specs if s.protocol == "bootstrap"]]
    executor = _threads(workers) if ray_init is None else ray_tasks(ray_init)
    with tqdm(total=len(specs), desc="training runs", unit="run") as bar, executor as submit:
        for wave in waves:
            orphans = [s for s in wave if s.parent_id is not None
                       and not (s.parent_id in results and results[s.parent_id].finished)]
            for spec in orphans:  # never from the stale or partial weights a failed parent may have left
                results[spec.id] = RunResult(spec, "failed", 0.0, -1,
                                             f"not started: its zero-shot run {spec.parent_id} did not finish")
                bar.write(_message(results[spec.id]))
                bar.update(1)
            order = sorted((s for s in wave if s.id not in results),
                           key=lambda s: -_RELATIVE_STEP_COST.get(s.objective, 1.0))
            # a Ray task's working directory is not this one: the run's folder is passed absolute
            futures = {submit(execute, dataclasses.replace(spec, out_dir=spec.out_dir.absolute()), env): spec
                       for spec in order}
            for future in as_completed(futures):
                spec = futures[future]
                try:
                    result = dataclasses.replace(future.result(), spec=spec)
                except Exception as err:  # an orchestration error in one run must not stop the others
                    result = RunResult(spec, "failed", 0.0, -1, f"{type(err).__name__}: {err}")
                results[spec.id] = result
                bar.write(_message(result))
                bar.update(1)
    return [results[s.id] for s in specs]


def _message(result: RunResult) -> str:
    spec = result.spec
    if result.status == "skipped":
        return f"[train] skip {spec.id}: finished before ({result.wall_s:.0f} s)"
    if result.status == "done":
        return f"[train] done {spec.id} in {result.wall_s:.1f} s"
    return f"[train] FAILED {spec.id} ({result.where}):\n{result.tail}"
