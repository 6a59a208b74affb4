"""Training curves of PPO runs (svae_torchrl/rl/ppo.py): batch reward, falls per 1000 frames and the selection
score against frames, one line per run folder (a log's other columns, such as those of older runs, are ignored).

    python scripts/plot_finetune.py runs/kick runs/spin --out docs/images/expert_training.png
    python scripts/plot_finetune.py runs/kick runs/spin --max_frames 2 --out curves.png   # the first 2 M frames
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read_log(run: Path) -> list[dict[str, float]]:
    """The rows of ``run/log.csv`` as floats (empty cells, the iterations without an evaluation, as NaN)."""
    path = run / "log.csv"
    if not path.is_file():
        raise FileNotFoundError(f"no log.csv in {run}: give the out_dir of an svae-finetune run")
    with path.open() as f:
        return [{k: float(v) if v else float("nan") for k, v in row.items()} for row in csv.DictReader(f)]


def plot_runs(runs: dict[str, list[dict[str, float]]], out: Path, max_frames: float = float("inf")) -> Path:
    """The curves of ``runs`` (label -> log rows) up to ``max_frames`` million frames, to ``out``."""
    panels = [("batch_reward", "batch reward (per step)"),
              ("falls_per_kframe", "falls (and min_reward ends) per 1000 frames"),
              ("score", "selection score (mean action)")]
    fig, axes = plt.subplots(1, len(panels), figsize=(13, 3.6 + 0.25 * len(runs)))
    for label, rows in runs.items():
        rows = [r for r in rows[1:] if r["frames"] <= max_frames * 1e6]
        frames = [r["frames"] / 1e6 for r in rows]
        series = {"batch_reward": [r["batch_reward"] for r in rows],
                  "falls_per_kframe": [1000 * r["falls"] / (r["frames"] / r["iteration"]) for r in rows],
                  "score": [r["score"] for r in rows]}
        for ax, (key, _) in zip(axes, panels):
            xs, ys = zip(*[(x, y) for x, y in zip(frames, series[key]) if y == y]) if key == "score" else (
                frames, series[key])
            ax.plot(xs, ys, label=label, lw=1.2, marker="." if key == "score" else None)
    for ax, (_, title) in zip(axes, panels):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("frames (millions)")
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    legend_rows = -(-len(labels) // 3)  # the legend below the panels, three runs to a row, clear of every curve
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 3), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06 * legend_rows, 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (svae-finetune --out_dir)")
    parser.add_argument("--labels", nargs="+", default=None, help="one legend label per run (default: folder names)")
    parser.add_argument("--out", type=Path, required=True, help="image to write (.png)")
    parser.add_argument("--max_frames", type=float, default=float("inf"),
                        help="draw each run up to this many million frames (default: all)")
    args = parser.parse_args(argv)
    labels = args.labels or [run.name for run in args.runs]
    if len(labels) != len(args.runs):
        parser.error(f"{len(args.runs)} runs but {len(labels)} labels")
    try:
        runs = {label: read_log(run) for label, run in zip(labels, args.runs)}
    except FileNotFoundError as err:
        sys.exit(f"plot_finetune.py: {err}")
    print(f"wrote {plot_runs(runs, args.out, args.max_frames)}")


if __name__ == "__main__":
    main(sys.argv[1:])
