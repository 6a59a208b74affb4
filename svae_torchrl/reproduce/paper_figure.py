"""The paper's Figure 3 as the project runs it, drawn from results.json's ``paper_figure3`` entries.

The paper protocol trains on the subskills only and reaches the complex demonstrations solely through tau~
from the complex posterior, so the held-out generation error is read next to the diagnostics that explain it:
the MI bound, H(V) and the posterior's scale over training. One row per task, one colour per objective in every
panel; the curves are already on a common step grid (``[step, mean, value per seed...]`` rows), so nothing is
interpolated here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from itertools import cycle
from pathlib import Path

import numpy as np

from svae_torchrl.reproduce.figures import _save

__all__ = ["plot_paper_figure3"]

#: Size of one panel in inches; the figure is 4 panels wide and one panel high per task, saved at ``DPI``.
PANEL_SIZE = (5.0, 4.0)
DPI = 120
#: Fixed colours of the paper's objectives; any other objective takes the next of ``_OTHER_COLOURS``.
OBJECTIVE_COLOURS = {"cvae": "0.25", "variational_mi": "C0", "nonvariational_mi": "C1"}
_OTHER_COLOURS = ("C4", "C5", "C6", "C8", "C9", "C2", "C3")  # the default cycle less the fixed and baseline ones
#: results.json's ``paper_baselines`` key -> legend name and colour of its dashed line in the error panel.
BASELINES = (("hold_still", "hold-still", "tab:red"), ("dataset_mean", "dataset mean", "tab:green"))
#: Diagnostic panels: (``diagnostics`` key, title, y label).
DIAGNOSTICS = (("mi_bound", "MI bound", "MI bound (nats)"),
               ("entropy_v", "H(V)", "H(V) (nats)"),
               ("z_scale", "mean posterior scale", "mean posterior scale"))

Rows = Sequence[Sequence[float | None]]  # [[step, mean, value per seed...], ...]


def _colours(labels: Sequence[str]) -> dict[str, str]:
    others = cycle(_OTHER_COLOURS)
    return {label: OBJECTIVE_COLOURS.get(label) or next(others) for label in labels}


def _figures(task: Mapping[str, object]) -> dict[str, Mapping[str, object]]:
    """Objective label -> its ``paper_figure3`` entry (objectives without one left out)."""
    objectives: Mapping[str, Mapping[str, object]] = task.get("objectives") or {}
    return {label: entry["paper_figure3"] for label, entry in objectives.items() if entry.get("paper_figure3")}


def _draw(ax, rows: Rows, colour: str, label: str) -> None:
    """The mean column as a line and each seed's column as a thin translucent line; missing values skipped."""
    table = np.array(rows, dtype=float)  # None -> NaN
    steps = table[:, 0]
    for k, column in enumerate(table[:, 1:].T):
        keep = np.isfinite(column)
        mean = k == 0
        ax.plot(steps[keep], column[keep], color=colour, linewidth=1.8 if mean else 0.7, alpha=1.0 if mean else 0.35,
                label=label if mean else None)


def _finish(ax, title: str, ylabel: str) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("optimiser step")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "not logged", transform=ax.transAxes, ha="center", va="center", color="0.5")


def _legend_label(label: str, figure: Mapping[str, object]) -> str:
    """``label (n seeds, final x)``: the legend entry of an objective's error curve."""
    final = (figure.get("final") or {}).get("mean")
    parts = [f"{len(figure['seeds'])} seeds"] if figure.get("seeds") else []
    if final is not None and math.isfinite(final):
        parts.append(f"final {final:.3g}")
    return f"{label} ({', '.join(parts)})" if parts else label


def plot_paper_figure3(tasks: Mapping[str, Mapping[str, object]], path: str | Path) -> Path:
    """Figure 3 as a PNG: per task (with at least one objective's curve) a row of four panels over optimiser
    steps: held-out complex-demo generation error (mean over seeds and each seed, the hold-still and
    dataset-mean baselines dashed), the MI bound, H(V) and the mean posterior scale.

    ``tasks[task]`` = ``{"paper_baselines": {...}, "objectives": {label: {"paper_figure3": {...}}}}`` as in
    results.json; the figure is ``4 * PANEL_SIZE[0]`` by ``rows * PANEL_SIZE[1]`` inches at ``DPI``.
    """
    figures_of = {task: _figures(entry) for task, entry in tasks.items()}
    rows = {task: figures for task, figures in figures_of.items() if any(f.get("curve") for f in figures.values())}
    if not rows:
        raise ValueError(f"no paper_figure3 curve to plot in any task (tasks: {list(tasks)})")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = _colours(list(dict.fromkeys(label for figures in rows.values() for label in figures)))
    width, height = PANEL_SIZE
    fig, axes = plt.subplots(len(rows), 1 + len(DIAGNOSTICS), figsize=(width * (1 + len(DIAGNOSTICS)),
                                                                          height * len(rows)), squeeze=False)
    for (error_ax, *diagnostic_axes), (task, figures) in zip(axes, rows.items()):
        for label, figure in figures.items():
            if figure.get("curve"):
                _draw(error_ax, figure["curve"], colours[label], _legend_label(label, figure))
        baselines = tasks[task].get("paper_baselines") or {}
        for key, name, colour in BASELINES:
            value = baselines.get(key)
            if value is not None:
                error_ax.axhline(value, color=colour, linestyle="--", linewidth=1, label=f"{name} {value:.3g}")
        error_ax.set_yscale("log")
        _finish(error_ax, f"{task}: complex demos via the complex posterior", "held-out generation MSE (normalised)")
        for ax, (key, title, ylabel) in zip(diagnostic_axes, DIAGNOSTICS):
            for label, figure in figures.items():
                curve = (figure.get("diagnostics") or {}).get(key)
                if curve:
                    _draw(ax, curve, colours[label], label)
            _finish(ax, f"{task}: {title} over training", ylabel)
    fig.suptitle("Figure 3 (paper protocol): trained on the subskills; complex demos only through tau~ from the "
                 "complex posterior", fontsize=11)
    return _save(fig, path, dpi=DPI)
