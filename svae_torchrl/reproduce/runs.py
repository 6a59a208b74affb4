"""Training stage: every (task, objective, seed) run as its own ``scripts/train.py`` process, ``workers`` at a time.

Each run writes ``train.log`` (its whole output) and, when it exits cleanly, ``done.json`` (its arguments and
wall time) beside its checkpoint and CSV logs. A run whose ``done.json`` holds the same arguments is skipped; one
with a checkpoint but no ``done.json`` (interrupted) continues with ``--resume``. A run that fails is recorded
with the tail of its log and does not stop the others.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import shlex
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from mjhumanoid.catalogue import load_catalogue
from svae_torchrl.config import TrainConfig
from svae_torchrl.presets import Preset
from svae_torchrl.run_folder import portable_args
from svae_torchrl.safe_files import atomic_write_json

__all__ = ["RunSpec", "RunResult", "plan_runs", "base_config", "run_all", "DONE"]

TRAIN_MODULE = "svae_torchrl.training"  # run as python -m, so an installed package needs no checkout
DONE, LOG, CHECKPOINT, SELECTED = "done.json", "train.log", "checkpoint.pt", "selected.pt"
#: Rough time per step relative to cvae at the default model (measured here): longest runs start first.
_RELATIVE_STEP_COST = {"cvae": 1.0, "composition_kl": 2.0, "variational_mi": 2.5, "nonvariational_mi": 3.0}
_TAIL_LINES = 12


@dataclass(frozen=True)
class RunSpec:
    """One training run: its identity, its folder and the ``scripts/train.py`` arguments (bar ``--resume``)."""

    task: str
    objective: str
    seed: int
    out_dir: Path
    args: tuple[str, ...]
    protocol: str = "main"  # "main", "zeroshot" or "bootstrap" (svae_torchrl.presets.Preset.protocols)
    variant: str = ""  # e.g. "@lmbda0.3" in a lambda sweep

    @property
    def label(self) -> str:
        """The objective as results name it: with its sweep variant."""
        return self.objective + self.variant

    @property
    def id(self) -> str:
        middle = "" if self.protocol == "main" else f"{self.protocol}/"
        return f"{self.task}/{middle}{self.label}/seed{self.seed}"


@dataclass(frozen=True)
class RunResult:
    spec: RunSpec
    status: str  # "done" (trained now), "skipped" (finished before) or "failed"
    wall_s: float  # this run's training time (for a skipped run: when it was trained)
    returncode: int = 0
    tail: str = ""  # last lines of the log of a failed run

    @property
    def finished(self) -> bool:
        return self.status != "failed"


def _base_args(preset: Preset, task: str, demos: Path) -> list[str]:
    subskills = ",".join(load_catalogue()[task].subskills)  # explicit: --complex_skill alone keeps the default's
    window = dict(preset.windows).get(task)
    controls = ",".join(preset.control_subskills(task))
    return ["--data", str(demos), "--complex_skill", task, "--subskills", subskills, "--steps", str(preset.steps),
            "--eval_interval", str(preset.eval_interval), "--progress", "false", *preset.train_args,
            *(["--complex_window", str(window)] if window else []),
            *(["--control_subskills", controls] if controls else [])]


def _variants(preset: Preset, objective: str) -> list[tuple[str, list[str]]]:
    """(label suffix, arguments) of each lambda of the sweep for a shaping objective; one plain run else."""
    if objective == "cvae" or not preset.lambdas:
        return [("", [])]
    return [(f"@lmbda{value:g}", ["--lmbda", f"{value:g}"]) for value in preset.lambdas]


def _protocol_args(preset: Preset, protocol: str, zeroshot_dir: Path) -> list[str]:
    steps = ["--steps", str(preset.protocol_steps)] if preset.protocol_steps else []
    if protocol == "zeroshot":  # no complex demo in training; tau~ from V (the complex posterior is not there)
        return [*steps, "--train_on_complex", "false", "--tau_source", "subskill_sum"]
    if protocol == "bootstrap":
        return [*steps, "--init_from", str(zeroshot_dir / SELECTED)]
    return []


def base_config(preset: Preset, task: str, demos: Path) -> TrainConfig:
    """The config every run of ``task`` shares (checks the preset's training arguments before any run starts)."""
    return TrainConfig.from_args(_base_args(preset, task, demos))


def plan_runs(preset: Preset, out: Path, demos: Path, overrides: Sequence[tuple[str, str]] = ()) -> list[RunSpec]:
    """Every run of the preset; ``overrides`` are (fnmatch pattern on the run id, extra train.py arguments)."""
    specs = []
    for protocol in preset.protocols:
        for task in preset.tasks:
            for objective in preset.objectives:
                if protocol != "main" and objective not in preset.zeroshot_objectives:
                    continue
                for variant, variant_args in _variants(preset, objective):
                    for seed in preset.seeds:
                        spec = RunSpec(task, objective, seed, Path(), (), protocol, variant)
                        run_dir = out / "runs" / Path(spec.id)
                        zeroshot_dir = out / "runs" / Path(RunSpec(task, objective, seed, Path(), (), "zeroshot",
                                                                   variant).id)
                        extra = [a for pattern, args in overrides if fnmatch.fnmatchcase(spec.id, pattern)
                                 for a in shlex.split(args)]
                        args = [*_base_args(preset, task, demos), "--objective", objective, "--seed", str(seed),
                                *variant_args, *_protocol_args(preset, protocol, zeroshot_dir),
                                "--out_dir", str(run_dir), *extra]
                        specs.append(dataclasses.replace(spec, out_dir=run_dir, args=tuple(args)))
    return specs


def _finished_before(spec: RunSpec) -> dict | None:
    """The run's ``done.json`` if it records these arguments (paths compared relative to the run folder)."""
    path = spec.out_dir / DONE
    try:
        done = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # absent or cut: not finished
    same = portable_args(done.get("args", []), spec.out_dir, stored=True) == portable_args(spec.args, spec.out_dir)
    return done if same else None


def _tail(path: Path, offset: int) -> str:
    """The last lines of a log, from byte ``offset`` on (this attempt's output only)."""
    with path.open("rb") as f:
        f.seek(offset)
        lines = f.read().decode(errors="replace").splitlines()
    return "\n".join(lines[-_TAIL_LINES:])


def execute(spec: RunSpec, env: Mapping[str, str]) -> RunResult:
    """Run (or resume, or skip) one training run in its own process."""
    done = _finished_before(spec)
    if done is not None:
        return RunResult(spec, "skipped", float(done["wall_s"]))
    spec.out_dir.mkdir(parents=True, exist_ok=True)  # a stale done.json stays until this run replaces it
    resume = ["--resume"] if (spec.out_dir / CHECKPOINT).is_file() else ["--overwrite"]
    cmd = [sys.executable, "-m", TRAIN_MODULE, *spec.args, *resume]
    start = time.perf_counter()
    with (spec.out_dir / LOG).open("a") as log:
        offset = log.tell()
        log.write(f"$ {shlex.join(cmd)}\n")
        log.flush()
        code = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(env)).returncode
    wall = time.perf_counter() - start
    if code:
        return RunResult(spec, "failed", wall, code, _tail(spec.out_dir / LOG, offset))
    done = {"args": portable_args(spec.args, spec.out_dir), "wall_s": wall, "resumed": resume == ["--resume"]}
    atomic_write_json(spec.out_dir / DONE, done)
    return RunResult(spec, "done", wall)


def run_all(specs: Sequence[RunSpec], workers: int, env: Mapping[str, str]) -> list[RunResult]:
    """Every run, ``workers`` processes at a time (the costliest first); bootstrap runs in a second wave, after
    the zero-shot runs they start from. Results in the order of ``specs``."""
    results: dict[str, RunResult] = {}
    waves = [[s for s in specs if s.protocol != "bootstrap"], [s for s in specs if s.protocol == "bootstrap"]]
    with tqdm(total=len(specs), desc="training runs", unit="run") as bar:
        for wave in waves:
            order = sorted(wave, key=lambda s: -_RELATIVE_STEP_COST.get(s.objective, 1.0))
            pool = ThreadPoolExecutor(max_workers=workers)
            try:
                futures = {pool.submit(execute, spec, env): spec for spec in order}
                for future in as_completed(futures):
                    spec = futures[future]
                    try:
                        result = future.result()
                    except Exception as err:  # an orchestration error in one run must not stop the others
                        result = RunResult(spec, "failed", 0.0, -1, f"{type(err).__name__}: {err}")
                    results[spec.id] = result
                    bar.write(_message(result))
                    bar.update(1)
            finally:  # on Ctrl-C start no further run (the running ones get the terminal's SIGINT themselves)
                pool.shutdown(wait=True, cancel_futures=True)
    return [results[s.id] for s in specs]


def _message(result: RunResult) -> str:
    spec = result.spec
    if result.status == "skipped":
        return f"[train] skip {spec.id}: finished before ({result.wall_s:.0f} s)"
    if result.status == "done":
        return f"[train] done {spec.id} in {result.wall_s:.1f} s"
    return f"[train] FAILED {spec.id} (exit {result.returncode}; log {spec.out_dir / LOG}):\n{result.tail}"
