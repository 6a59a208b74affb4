"""The paper-protocol Figure 3: one row of four panels per task with a curve, and an error without any."""

from __future__ import annotations

import pytest
from matplotlib.image import imread

from svae_torchrl.reproduce.paper_figure import DPI, PANEL_SIZE, plot_paper_figure3

SEEDS = ["0", "1", "2"]
STEPS = (0, 100, 200, 300)


def _curve(start: float, rate: float) -> list[list[float | None]]:
    """``[step, mean, seed values...]`` rows; seed 2 misses its second evaluation."""
    rows = []
    for k, step in enumerate(STEPS):
        values = [start * (1 - rate) ** k * (1 + 0.1 * s) for s in range(len(SEEDS))]
        if k == 1:
            values[2] = None
        present = [v for v in values if v is not None]
        rows.append([step, sum(present) / len(present), *values])
    return rows


def _objective(start: float, rate: float, *, mi: bool) -> dict[str, object]:
    curve = _curve(start, rate)
    return {"paper_figure3": {
        "seeds": SEEDS,
        "curve": curve,
        "final": {"mean": curve[-1][1], "per_seed": dict(zip(SEEDS, curve[-1][2:]))},
        "auc": {},
        "diagnostics": {"mi_bound": _curve(2.0, -0.2) if mi else [], "entropy_v": _curve(3.0, 0.1) if mi else [],
                        "z_scale": _curve(0.5, 0.3)},
    }}


def _task() -> dict[str, object]:
    return {"paper_baselines": {"hold_still": 1.0, "dataset_mean": 0.8},
            "objectives": {"cvae": _objective(1.0, 0.2, mi=False), "variational_mi": _objective(0.9, 0.4, mi=True),
                           "nonvariational_mi": _objective(1.1, 0.3, mi=True), "no_figure": {"final": {}}}}


def _pixels(path) -> tuple[int, int]:
    height, width = imread(path).shape[:2]
    return height, width


def test_one_row_of_four_panels_per_task(tmp_path):
    width, height = round(4 * PANEL_SIZE[0] * DPI), round(PANEL_SIZE[1] * DPI)
    two = plot_paper_figure3({"spinkick": _task(), "backflip": _task()}, tmp_path / "figure3.png")
    assert two == tmp_path / "figure3.png"
    assert _pixels(two) == (2 * height, width)
    no_baselines = {"objectives": _task()["objectives"]}  # no dashed lines; the folder is created
    assert _pixels(plot_paper_figure3({"backflip": no_baselines}, tmp_path / "sub" / "one.png")) == (height, width)


def test_no_curve_raises(tmp_path):
    empty = {"spinkick": {"objectives": {"cvae": {"final": {}}}}, "backflip": {"objectives": {}}}
    with pytest.raises(ValueError, match="no paper_figure3 curve"):
        plot_paper_figure3(empty, tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()
