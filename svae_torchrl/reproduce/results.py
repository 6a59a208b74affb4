"""Figure stage: the finished runs' CSV logs -> Figure 3 analogue, the summary table and verdict, extra metrics."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from html import escape
from pathlib import Path

import numpy as np

from svae_torchrl.reproduce.figures import (
    HELDOUT_PANELS,
    EvalRecord,
    plot_heldout_figure,
    plot_mse_curves,
    records_from_scalar_logs,
    summarize,
)
from svae_torchrl.reproduce.results_json import curve
from svae_torchrl.reproduce.runs import RunResult

__all__ = ["records_of", "write_figure", "write_heldout_figure", "summary_html", "extra_metrics_html"]

#: Final evaluations the Figure 3 table leaves out: (scalar logged by training, column heading).
EXTRA_METRICS = (("eval/additivity_relative", "additivity (relative)"),
                 ("eval/physics_time_up", "policy in physics: time up (s)"),
                 ("eval/physics_mean_reward", "policy in physics: mean reward"),
                 ("eval/physics_state_mse", "policy in physics: state MSE"))


def _scalars(result: RunResult) -> Path:
    return result.spec.out_dir / "logs" / "scalars"


def records_of(results: Sequence[RunResult], protocol: str = "main") -> list[EvalRecord]:
    """Every evaluation of every finished run of ``protocol`` (held-out normalised MSE)."""
    return [r for res in results if res.finished and res.spec.protocol == protocol
            for r in records_from_scalar_logs(_scalars(res), task=res.spec.task, objective=res.spec.label,
                                              seed=res.spec.seed)]


def write_heldout_figure(results: Sequence[RunResult], summary: dict, path: Path) -> Path:
    """Figure 3 on held-out windows from the main runs' logs and results.json's baselines and z-sensitivity."""
    curves: dict[str, dict[str, dict[str, list]]] = {}
    for res in results:
        if res.finished and res.spec.protocol == "main":
            for scalar, _, _ in HELDOUT_PANELS:
                curves.setdefault(res.spec.task, {}).setdefault(scalar, {}).setdefault(res.spec.label, []).append(
                    curve(res, scalar))
    if not curves:
        return write_figure([], path)
    tasks = summary["tasks"]
    baselines = {t: e.get("baselines", {}) for t, e in tasks.items()}
    z = {t: {o: {k: entry["z_sensitivity"][k]["mean"] for k in ("own", "shuffled", "zero")}
             for o, entry in e["objectives"].items() if "z_sensitivity" in entry}
         for t, e in tasks.items() if "objectives" in e}
    return plot_heldout_figure(curves, baselines, z, path)


def write_figure(records: Sequence[EvalRecord], path: Path) -> Path:
    """The Figure 3 PNG, or a PNG saying why there is none when no run finished."""
    if records:
        return plot_mse_curves(records, path)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 2))
    ax.text(0.5, 0.5, "no finished training run: nothing to plot", ha="center", va="center")
    ax.axis("off")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def summary_html(records: Sequence[EvalRecord]) -> tuple[str, str]:
    """(HTML, markdown) of the table and the claim, or of the reason there is none."""
    try:
        summary = summarize(records)
    except ValueError as err:  # no records, or a task without its cvae runs
        text = f"No summary table: {err}."
        return f"<p>{escape(text)}</p>", text + "\n"
    return summary.to_html(), summary.to_markdown()


def _last(path: Path) -> float:
    if not path.is_file():
        return math.nan
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    return float(rows[-1][1]) if rows else math.nan


def extra_metrics_html(results: Sequence[RunResult], protocol: str = "main") -> str:
    """Mean over finished seeds of the final values of :data:`EXTRA_METRICS`, per (task, objective) of
    ``protocol``."""
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for res in results:
        if res.finished and res.spec.protocol == protocol:
            groups.setdefault((res.spec.task, res.spec.label), []).append(res)
    head = "".join(f"<th>{escape(h)}</th>" for h in ("task", "objective", "seeds", *(c for _, c in EXTRA_METRICS)))
    rows = []
    for (task, objective), runs in groups.items():
        cells = [task, objective, str(len(runs))]
        for name, _ in EXTRA_METRICS:
            values = [v for v in (_last(_scalars(r) / f"{name}.csv") for r in runs) if not math.isnan(v)]
            cells.append(f"{np.mean(values):.4g}" if values else "n/a")
        rows.append("<tr>" + "".join(f"<td>{escape(c)}</td>" for c in cells) + "</tr>")
    return (f'<h3>Final evaluation, beyond Figure 3</h3><table class="summary"><thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(rows)}</tbody></table>")
