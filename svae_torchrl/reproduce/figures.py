"""The paper's Figure 3 analogue and its table: MSE(generated, demonstration) over training, per objective.

Input is a flat list of :class:`EvalRecord`, one per evaluation of one run (task, objective, seed), read from
a training log by :func:`records_from_csv` (one CSV with a header) or :func:`records_from_scalar_logs`
(TorchRL's ``CSVLogger`` folder, one ``step,value`` file per scalar). Seeds of one (task, objective) are put on
a common iteration grid (the union of their evaluation steps inside the range they all cover, linear
interpolation) for the mean and spread; the table also works per seed.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

__all__ = [
    "EvalRecord",
    "DEFAULT_COLUMNS",
    "TRAINING_SCALARS",
    "records_from_csv",
    "records_from_scalar_logs",
    "plot_mse_curves",
    "Stat",
    "SummaryRow",
    "Summary",
    "summarize",
    "HELDOUT_PANELS",
    "plot_heldout_figure",
]

REFERENCE = "cvae"  # the paper's original objective (eq. 1)


@dataclass(frozen=True)
class EvalRecord:
    """One evaluation of one training run."""

    task: str  # complex skill, e.g. "spinkick"
    objective: str  # "cvae" (eq. 1), "variational_mi" (eq. 6), "nonvariational_mi" (eq. 7), "composition_kl"
    seed: int
    iteration: int  # training iterations (gradient steps) done when evaluated
    mse: float  # MSE between the decoder's rollout and the demonstration states of the complex skill
    composition_mse: float = math.nan  # the same for decode(sum of subskill embeddings), zero-shot
    additivity: float = math.nan  # ||mu_complex - sum_i mu_i||


#: EvalRecord field -> column of a training-log CSV with a header row.
DEFAULT_COLUMNS: Mapping[str, str] = {
    "iteration": "step",
    "mse": "eval/mse",
    "composition_mse": "eval/composition_mse",
    "additivity": "eval/additivity",
}
#: EvalRecord field -> scalar name that ``svae_torchrl.cvae.training`` logs (TorchRL CSVLogger: scalars/<name>.csv).
TRAINING_SCALARS: Mapping[str, str] = {
    "mse": "eval/generation_mse_normalized",
    "composition_mse": "eval/composition_mse_normalized",
    "additivity": "eval/additivity_error",
}
_OPTIONAL = ("composition_mse", "additivity")


def _float(text: str) -> float:
    return float(text) if text.strip() else math.nan


def records_from_csv(
    path: str | os.PathLike, *, task: str, objective: str, seed: int, columns: Mapping[str, str] = DEFAULT_COLUMNS
) -> list[EvalRecord]:
    """Records of one run from a CSV with a header; rows without an MSE (training-only rows) are skipped.

    ``columns`` maps ``iteration`` and ``mse`` (required) and ``composition_mse``, ``additivity`` (optional:
    NaN when absent) to column names.
    """
    path = Path(path)
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        for field in ("iteration", "mse"):
            if columns.get(field) not in header:
                raise ValueError(f"{path}: no column {columns.get(field)!r} for {field}; columns are {header}")
        out = []
        for row in reader:
            mse = _float(row[columns["mse"]])
            if math.isnan(mse):
                continue
            extra = {k: _float(row[columns[k]]) for k in _OPTIONAL if columns.get(k) in header}
            out.append(EvalRecord(task, objective, seed, int(float(row[columns["iteration"]])), mse, **extra))
    return out


def _read_scalar(path: Path) -> dict[int, float]:
    with path.open(newline="") as f:
        return {int(float(step)): float(value) for step, value in csv.reader(f)}


def records_from_scalar_logs(
    folder: str | os.PathLike, *, task: str, objective: str, seed: int, names: Mapping[str, str] = TRAINING_SCALARS
) -> list[EvalRecord]:
    """Records of one run from TorchRL ``CSVLogger`` scalar files (``folder/<name>.csv``, rows ``step,value``).

    ``folder`` is the logger's ``scalars`` directory; ``names`` maps ``mse`` (required), ``composition_mse``
    and ``additivity`` (optional) to scalar names.
    """
    folder = Path(folder)
    mse_file = folder / f"{names['mse']}.csv"
    if not mse_file.is_file():
        raise FileNotFoundError(f"no scalar log {mse_file} (for mse)")
    mse = _read_scalar(mse_file)
    extra = {k: _read_scalar(folder / f"{names[k]}.csv") for k in _OPTIONAL
             if k in names and (folder / f"{names[k]}.csv").is_file()}
    return [EvalRecord(task, objective, seed, step, value, **{k: v.get(step, math.nan) for k, v in extra.items()})
            for step, value in sorted(mse.items())]


def _group(records: Iterable[EvalRecord]) -> dict[str, dict[str, dict[int, list[EvalRecord]]]]:
    """task -> objective -> seed -> records sorted by iteration (tasks and objectives in first-seen order)."""
    out: dict[str, dict[str, dict[int, list[EvalRecord]]]] = {}
    for r in records:
        out.setdefault(r.task, {}).setdefault(r.objective, {}).setdefault(r.seed, []).append(r)
    if not out:
        raise ValueError("no records")
    for objectives in out.values():
        for seeds in objectives.values():
            for seed, runs in seeds.items():
                runs.sort(key=lambda r: r.iteration)
                if len({r.iteration for r in runs}) != len(runs):
                    raise ValueError(f"{runs[0].task}/{runs[0].objective}/seed {seed}: repeated iterations")
    return out


def _curves(seeds: Mapping[int, list[EvalRecord]]) -> tuple[np.ndarray, np.ndarray]:
    """Iteration grid and MSE ``(seeds, grid)`` of one (task, objective), seeds interpolated onto the grid."""
    lo = max(runs[0].iteration for runs in seeds.values())
    hi = min(runs[-1].iteration for runs in seeds.values())
    grid = np.array(sorted({r.iteration for runs in seeds.values() for r in runs if lo <= r.iteration <= hi}))
    mse = np.stack([np.interp(grid, [r.iteration for r in runs], [r.mse for r in runs]) for runs in seeds.values()])
    return grid, mse


def plot_mse_curves(
    records: Iterable[EvalRecord],
    path: str | os.PathLike,
    *,
    spread: Literal["minmax", "std"] = "minmax",
    log_scale: bool = True,
) -> Path:
    """Figure 3 analogue as a PNG: one panel per task, one line per objective (mean over seeds) with a band
    (min to max, or mean +- std, over seeds)."""
    if spread not in ("minmax", "std"):
        raise ValueError(f"spread must be 'minmax' or 'std', got {spread!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = _group(records)
    objectives = list(dict.fromkeys(o for objs in groups.values() for o in objs))
    colours = {o: f"C{k}" for k, o in enumerate(objectives)}
    fig, axes = plt.subplots(1, len(groups), figsize=(5.0 * len(groups), 3.8), squeeze=False)
    for ax, (task, objs) in zip(axes[0], groups.items()):
        for objective, seeds in objs.items():
            grid, mse = _curves(seeds)
            mean = mse.mean(0)
            if spread == "minmax":
                low, high = mse.min(0), mse.max(0)
            else:
                low, high = mean - mse.std(0), mean + mse.std(0)
            ax.plot(grid, mean, color=colours[objective], label=f"{objective} ({len(seeds)} seeds)")
            ax.fill_between(grid, low, high, color=colours[objective], alpha=0.2, linewidth=0)
        ax.set_title(task)
        ax.set_xlabel("training iteration")
        ax.set_ylabel("MSE (generated vs demonstration)")
        if log_scale:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    band = "min-max" if spread == "minmax" else "+-1 std"
    fig.suptitle(f"State MSE over training: mean and {band} over seeds", fontsize=10)
    return _save(fig, path, dpi=120)


@dataclass(frozen=True)
class Stat:
    """Mean and standard deviation (ddof 0) over the ``n`` seeds that have a value."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Iterable[float]) -> Stat:
        v = np.array([x for x in values if not math.isnan(x)], dtype=np.float64)
        return cls(float(v.mean()), float(v.std()), len(v)) if len(v) else cls(math.nan, math.nan, 0)

    def __str__(self) -> str:
        std = self.std if self.std > 1e-9 * abs(self.mean) else 0.0  # rounding noise of equal values
        return "n/a" if self.n == 0 else f"{self.mean:.4g} ± {std:.2g}"


@dataclass(frozen=True)
class SummaryRow:
    """One (task, objective) of the table; statistics over seeds."""

    task: str
    objective: str
    seeds: int
    final_mse: Stat  # last evaluation of each seed
    iterations_to_reference: Stat  # first iteration with MSE <= the reference's mean final MSE (seeds reaching it)
    mean_curve_iterations: float  # the same on the seed-mean curve (NaN: never reached); decides "faster"
    composition_mse: Stat  # last value of each seed
    additivity: Stat  # last value of each seed


@dataclass(frozen=True)
class Summary:
    """The table and a sentence reading its seed means against the reference: a description, not a test (the
    verdict on the paper's claim comes from paired statistics over seeds, in the reproduction's results.json)."""

    rows: tuple[SummaryRow, ...]
    reference: str
    reading: str

    _HEADER = ("task", "objective", "seeds", "final MSE", "iterations to {ref}'s final MSE", "composition MSE",
               "additivity error")

    def _cells(self) -> list[list[str]]:
        out = []
        for r in self.rows:
            it = r.iterations_to_reference
            reach = "not reached" if it.n == 0 else f"{it.mean:.0f} ± {it.std:.0f} ({it.n}/{r.seeds} seeds)"
            out.append([r.task, r.objective, str(r.seeds), str(r.final_mse), reach, str(r.composition_mse),
                        str(r.additivity)])
        return out

    def header(self) -> list[str]:
        return [h.format(ref=self.reference) for h in self._HEADER]

    def to_markdown(self) -> str:
        lines = ["| " + " | ".join(self.header()) + " |", "|" + "---|" * len(self._HEADER)]
        lines += ["| " + " | ".join(c) + " |" for c in self._cells()]
        return "\n".join(lines) + f"\n\n{self.reading}\n"

    def to_html(self) -> str:
        from html import escape

        head = "".join(f"<th>{escape(h)}</th>" for h in self.header())
        body = "".join("<tr>" + "".join(f"<td>{escape(c)}</td>" for c in row) + "</tr>" for row in self._cells())
        return (f'<table class="summary"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>\n'
                f'<p class="reading">{escape(self.reading)}</p>')


def _save(fig, path: str | Path, *, dpi: int) -> Path:
    """Lay out, write (parents created) and close a matplotlib figure; returns its path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _first_reaching(iterations: Sequence[int] | np.ndarray, mse: Sequence[float] | np.ndarray, level: float) -> float:
    hit = np.flatnonzero(np.asarray(mse) <= level)
    return float(np.asarray(iterations)[hit[0]]) if hit.size else math.nan


def _last_value(runs: list[EvalRecord], field: str) -> float:
    values = [getattr(r, field) for r in runs if not math.isnan(getattr(r, field))]
    return values[-1] if values else math.nan


def summarize(records: Iterable[EvalRecord], *, reference: str = REFERENCE) -> Summary:
    """The table per (task, objective) and the reading of its means against the reference's.

    For each other objective on a task: whether its mean final MSE is below the reference's, and whether its
    seed-mean curve reaches the reference's mean final MSE at an earlier iteration than the reference's own
    seed-mean curve does (the paper's "train faster and end lower", read off the means, spread ignored: not a
    verdict). Every task needs the reference.
    """
    groups = _group(records)
    rows, readings = [], []
    for task, objs in groups.items():
        if reference not in objs:
            raise ValueError(f"task {task!r} has no {reference!r} runs to compare with; objectives: {list(objs)}")
        level = Stat.of(runs[-1].mse for runs in objs[reference].values()).mean
        task_rows = {}
        for objective, seeds in objs.items():
            grid, mse = _curves(seeds)
            task_rows[objective] = SummaryRow(
                task=task,
                objective=objective,
                seeds=len(seeds),
                final_mse=Stat.of(runs[-1].mse for runs in seeds.values()),
                iterations_to_reference=Stat.of(
                    _first_reaching([r.iteration for r in runs], [r.mse for r in runs], level)
                    for runs in seeds.values()),
                mean_curve_iterations=_first_reaching(grid, mse.mean(0), level),
                composition_mse=Stat.of(_last_value(runs, "composition_mse") for runs in seeds.values()),
                additivity=Stat.of(_last_value(runs, "additivity") for runs in seeds.values()),
            )
        ref = task_rows[reference]
        for objective, row in task_rows.items():
            rows.append(row)
            if objective == reference:
                continue
            lower = row.final_mse.mean < ref.final_mse.mean
            reached, ref_reached = row.mean_curve_iterations, ref.mean_curve_iterations
            when = (f"never reaches {reference}'s final MSE" if math.isnan(reached) else
                    f"reaches {reference}'s final MSE {'sooner' if reached < ref_reached else 'no sooner'} "
                    f"({reached:.0f} vs {ref_reached:.0f} iterations)")
            readings.append(f"on {task}, {objective} ends {'lower' if lower else 'higher'} "
                            f"({row.final_mse} vs {ref.final_mse}) and {when}")
    return Summary(tuple(rows), reference, _reading(reference, readings))


def _reading(reference: str, readings: list[str]) -> str:
    stem = (f"Seed means against {reference} (a reading of the means with their spread, not a verdict: the "
            "verdict on the paper's claim is the reproduction's, from paired statistics over seeds)")
    if not readings:
        return f"{stem}: no objective other than {reference} was run."
    return f"{stem}: " + "; ".join(readings) + "."


#: Panels of the held-out Figure 3: (scalar logged by training, axis label, baseline keys of results.json).
HELDOUT_PANELS = (("eval/generation_mse_normalized", "held-out normalised MSE", ("hold_still", "dataset_mean")),
                  ("eval/generation_mse_pose_normalized", "pose-only normalised MSE",
                   ("hold_still_pose", "dataset_mean_pose")),
                  ("eval/generation_mse", "raw MSE (all 197 entries)", ("hold_still_raw", "dataset_mean_raw")))


Curve = tuple[Sequence[int], Sequence[float]]  # (steps, values) of one seed


def plot_heldout_figure(curves: Mapping[str, Mapping[str, Mapping[str, Sequence[Curve]]]],
                        baselines: Mapping[str, Mapping[str, float]],
                        z_sensitivity: Mapping[str, Mapping[str, Mapping[str, float | None]]],
                        path: str | os.PathLike) -> Path:
    """Figure 3 on held-out windows: per task a row of panels (normalised, pose-only, raw MSE over training,
    mean and min-max over seeds, the hold-still and dataset-mean baselines as dashed lines) and a z-sensitivity
    bar panel (own z, another demo's z, z = 0, per objective).

    ``curves[task][scalar][objective]`` = per seed (steps, values); ``baselines[task]`` = results.json's
    baselines; ``z_sensitivity[task][objective]`` = {"own", "shuffled", "zero"} means.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(curves)
    if not tasks:
        raise ValueError("no curves to plot")
    fig, axes = plt.subplots(len(tasks), len(HELDOUT_PANELS) + 1, figsize=(18, 4.2 * len(tasks)), squeeze=False)
    objectives = list(dict.fromkeys(o for t in tasks for panel in curves[t].values() for o in panel))
    colours = {o: f"C{k}" for k, o in enumerate(objectives)}
    for row, task in zip(axes, tasks):
        for ax, (scalar, label, base_keys) in zip(row, HELDOUT_PANELS):
            for objective, seeds in curves[task].get(scalar, {}).items():
                seeds = [s for s in seeds if len(s[0])]
                if not seeds:
                    continue
                grid = np.array(sorted(set.intersection(*(set(s[0]) for s in seeds))))
                values = np.stack([np.interp(grid, s[0], s[1]) for s in seeds])
                ax.plot(grid, values.mean(0), color=colours[objective], label=f"{objective} ({len(seeds)} seeds)")
                ax.fill_between(grid, values.min(0), values.max(0), color=colours[objective], alpha=0.2,
                                linewidth=0)
            for key, style in zip(base_keys, ("--", ":")):
                value = baselines.get(task, {}).get(key)
                if value is not None:
                    ax.axhline(value, color="k", linestyle=style, linewidth=1,
                               label=f"{key.split('_')[0]}-{key.split('_')[1]} baseline {value:.3g}")
            ax.set_title(f"{task}: {label}", fontsize=10)
            ax.set_xlabel("training iteration")
            ax.set_yscale("log")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        ax = row[-1]
        names = list(z_sensitivity.get(task, {}))
        for k, (kind, hatch) in enumerate((("own", ""), ("shuffled", "//"), ("zero", ".."))):
            heights = [z_sensitivity[task][o].get(kind) or 0.0 for o in names]
            ax.bar(np.arange(len(names)) + (k - 1) * 0.27, heights, width=0.27, hatch=hatch,
                   color=[colours.get(o, "C0") for o in names], edgecolor="k", label=f"{kind} z")
        hold = baselines.get(task, {}).get("hold_still")
        if hold is not None:
            ax.axhline(hold, color="k", linestyle="--", linewidth=1, label="hold-still")
        ax.set_xticks(np.arange(len(names)), names, rotation=20, fontsize=7)
        ax.set_title(f"{task}: z-sensitivity (held-out normalised MSE)", fontsize=10)
        ax.legend(fontsize=7)
    fig.suptitle("Figure 3 on held-out test windows (horizon = encoded window): mean and min-max over seeds",
                 fontsize=11)
    return _save(fig, path, dpi=100)
