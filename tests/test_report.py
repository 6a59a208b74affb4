"""Figure 3 analogue, its table and verdict, and the report page as headless Chromium loads it from disk."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
from html import escape
from pathlib import Path

import cv2
import numpy as np
import pytest
from matplotlib.image import imread
from torchrl.record.loggers import CSVLogger

from mjhumanoid.motion import Clip
from mjhumanoid.render import render_comparison
from svae_torchrl.reproduce.figures import (
    HELDOUT_PANELS,
    EvalRecord,
    Stat,
    plot_heldout_figure,
    plot_mse_curves,
    records_from_csv,
    records_from_scalar_logs,
    summarize,
)
from svae_torchrl.reproduce.report import write_report
from svae_torchrl.reproduce.results_json import curve_mean, first_reaching, paired

#: (objective, seed) -> MSE at iterations 0, 100, 200 on one task.
CURVES = {
    ("cvae", 0): (1.0, 0.5, 0.2), ("cvae", 1): (1.0, 0.6, 0.4),  # final 0.3 +- 0.1; mean curve hits 0.3 at 200
    ("variational_mi", 0): (0.8, 0.3, 0.1), ("variational_mi", 1): (0.8, 0.25, 0.1),  # lower, at 0.3 by 100
    ("nonvariational_mi", 0): (1.0, 0.5, 0.35), ("nonvariational_mi", 1): (1.0, 0.6, 0.45),  # higher, never
}


def _records(objectives: tuple[str, ...], task: str = "spinkick") -> list[EvalRecord]:
    return [EvalRecord(task, o, s, 100 * k, mse, composition_mse=2 * mse, additivity=0.1 * (s + 1))
            for (o, s), curve in CURVES.items() if o in objectives for k, mse in enumerate(curve)]


def test_records_from_torchrl_scalar_logs_and_from_a_csv(tmp_path):
    logger = CSVLogger(exp_name="logs", log_dir=str(tmp_path))
    for step in (0, 50, 100):
        logger.log_scalar("train/loss", 1.0, step=step)
        if step % 100 == 0:
            logger.log_scalar("eval/generation_mse_normalized", 0.5 / (step + 1), step=step)
            logger.log_scalar("eval/additivity_error", 0.25, step=step)
    records = records_from_scalar_logs(tmp_path / "logs" / "scalars", task="backflip", objective="cvae", seed=3)
    assert [(r.iteration, r.mse, r.additivity) for r in records] == [(0, 0.5, 0.25), (100, 0.5 / 101, 0.25)]
    assert all(math.isnan(r.composition_mse) and (r.task, r.objective, r.seed) == ("backflip", "cvae", 3)
               for r in records)
    with pytest.raises(FileNotFoundError, match="generation_mse"):
        records_from_scalar_logs(tmp_path, task="t", objective="cvae", seed=0)

    log = tmp_path / "run.csv"
    log.write_text("it,loss,mse,comp\n0,3.0,0.9,1.8\n10,2.0,,\n20,1.0,0.4,0.7\n")
    records = records_from_csv(log, task="t", objective="cvae", seed=0,
                               columns={"iteration": "it", "mse": "mse", "composition_mse": "comp"})
    assert [(r.iteration, r.mse, r.composition_mse) for r in records] == [(0, 0.9, 1.8), (20, 0.4, 0.7)]
    with pytest.raises(ValueError, match="no column 'step' for iteration"):
        records_from_csv(log, task="t", objective="cvae", seed=0)


def test_summary_numbers_and_the_verdict():
    summary = summarize(_records(("cvae", "variational_mi", "nonvariational_mi")))
    rows = {r.objective: r for r in summary.rows}
    assert rows["cvae"].final_mse == Stat(pytest.approx(0.3), pytest.approx(0.1), 2)
    assert rows["cvae"].iterations_to_reference == Stat(200.0, 0.0, 1)  # seed 1 ends above the mean
    assert rows["cvae"].mean_curve_iterations == 200.0
    assert rows["variational_mi"].iterations_to_reference == Stat(100.0, 0.0, 2)
    assert rows["variational_mi"].composition_mse == Stat(pytest.approx(0.2), 0.0, 2)
    assert rows["variational_mi"].additivity == Stat(pytest.approx(0.15), pytest.approx(0.05), 2)
    assert rows["nonvariational_mi"].iterations_to_reference.n == 0
    assert math.isnan(rows["nonvariational_mi"].mean_curve_iterations)
    # The sentence reads the means, with their spread, and passes no verdict.
    assert ("on spinkick, variational_mi ends lower (0.1 ± 0 vs 0.3 ± 0.1) and reaches cvae's final MSE sooner "
            "(100 vs 200 iterations)") in summary.reading
    assert ("on spinkick, nonvariational_mi ends higher (0.4 ± 0.05 vs 0.3 ± 0.1) and never reaches cvae's final "
            "MSE") in summary.reading
    assert "not a verdict" in summary.reading and "holds" not in summary.reading
    assert "not reached" in summary.to_markdown() and "100 ± 0 (2/2 seeds)" in summary.to_markdown()
    assert "no objective other than cvae" in summarize(_records(("cvae",))).reading
    with pytest.raises(ValueError, match="no 'cvae' runs"):
        summarize(_records(("variational_mi",)))


def test_figure_has_one_panel_per_task_and_a_line_per_objective(tmp_path):
    records = _records(("cvae", "variational_mi")) + _records(("cvae", "variational_mi"), task="backflip")
    path = plot_mse_curves(records, tmp_path / "figure3.png", spread="std")
    image = imread(path)[..., :3]
    assert image.shape == (456, 1200, 3)  # 10 x 3.8 inches at 120 dpi: two panels
    for colour in ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05)):  # matplotlib's C0 and C1 lines, in both halves
        hits = np.all(np.abs(image - colour) < 0.06, axis=-1)
        assert hits[:, :600].sum() > 100 and hits[:, 600:].sum() > 100
    with pytest.raises(ValueError, match="spread"):
        plot_mse_curves(records, tmp_path / "x.png", spread="iqr")


_PROBE = """<script>
let reported = false;
function report() {
  if (reported) return;
  reported = true;
  const videos = [...document.querySelectorAll('video')].map(v => ({
    readyState: v.readyState, videoWidth: v.videoWidth, error: v.error ? v.error.code : null}));
  const out = document.createElement('pre');
  out.id = 'probe';
  out.textContent = JSON.stringify({figure: document.getElementById('figure').naturalWidth, videos});
  document.body.appendChild(out);
}
window.addEventListener('load', () => {
  const waits = [...document.querySelectorAll('video')].map(v => v.readyState >= 2 ? null : new Promise(done => {
    v.addEventListener('loadeddata', done); v.addEventListener('error', done);}));
  Promise.all(waits).then(report);
  setTimeout(report, 8000);
});
</script>"""


def _open_in_chromium(page: Path, profile: Path) -> dict:
    """Load a copy of the page with a probe script in headless Chromium; the probe's findings."""
    chromium = shutil.which("chromium")
    assert chromium, "chromium is missing: scripts/setup_env.sh installs it"
    probed = page.with_name("probed_" + page.name)
    probed.write_text(page.read_text().replace("</body>", _PROBE + "</body>"))
    result = subprocess.run(
        [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--mute-audio", f"--user-data-dir={profile}",
         "--virtual-time-budget=10000", "--dump-dom", probed.as_uri()],
        capture_output=True, text=True, timeout=90,
    )
    found = re.search(r'<pre id="probe">(.*?)</pre>', result.stdout)
    assert found, f"no probe output; chromium stderr: {result.stderr[-2000:]}"
    return json.loads(found.group(1))


@pytest.fixture(scope="module")
def assets(layout, tmp_path_factory) -> dict[str, Path]:
    """A real figure, a VP9 comparison video of two clips, and an mp4v video (which browsers cannot decode)."""
    folder = tmp_path_factory.mktemp("assets")
    clips = {n: Clip.load(n, layout).qpos(np.arange(0, 0.4, 1 / 30)) for n in ("walk", "spinkick")}
    video = render_comparison(folder / "walk_spinkick.mp4", clips, width=160, height=120, progress=False)
    mp4v = folder / "mp4v.mp4"
    writer = cv2.VideoWriter(str(mp4v), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 48))
    for k in range(10):
        writer.write(np.full((48, 64, 3), 20 * k, np.uint8))
    writer.release()
    figure = plot_mse_curves(_records(("cvae", "variational_mi")), folder / "figure3.png")
    return {"figure": figure, "video": video, "mp4v": mp4v}


def test_self_contained_report_plays_in_chromium(assets, tmp_path):
    summary = summarize(_records(("cvae", "variational_mi")))
    page = write_report(tmp_path / "report", assets["figure"], summary,
                        {"demonstration | generated": assets["video"], "mp4v control": assets["mp4v"]},
                        "First paragraph.\n\nSecond <paragraph> & more.")
    html = page.read_text()
    assert html.count("data:video/mp4;base64,") == 2 and "data:image/png;base64," in html
    assert "Second &lt;paragraph&gt; &amp; more." in html and escape(summary.reading) in html
    assert sorted(p.name for p in page.parent.iterdir()) == ["report.html"]  # nothing else needed
    probe = _open_in_chromium(page, tmp_path / "profile")
    assert probe["figure"] == 600  # one task: one 5-inch panel at 120 dpi
    vp9, control = probe["videos"]
    assert vp9["readyState"] >= 2 and vp9["videoWidth"] == 320 and vp9["error"] is None
    assert control["readyState"] < 2 and control["error"] == 4  # MEDIA_ERR_SRC_NOT_SUPPORTED: the probe can fail


def test_report_with_assets_beside_it_plays_in_chromium(assets, tmp_path):
    page = write_report(tmp_path / "report", assets["figure"], "<p>table</p>", {"clip": assets["video"]},
                        ["one note"], embed_limit_mb=0)
    assert (page.parent / "assets" / assets["video"].name).is_file() and "base64" not in page.read_text()
    probe = _open_in_chromium(page, tmp_path / "profile")
    assert probe["figure"] == 600 and probe["videos"][0]["readyState"] >= 2
    with pytest.raises(FileNotFoundError):
        write_report(tmp_path / "r2", tmp_path / "missing.png", "", {}, "")
    with pytest.raises(ValueError, match="unsupported asset type"):
        write_report(tmp_path / "r3", page, "", {}, "")


def test_a_report_written_over_planted_links_replaces_the_links_and_leaves_the_users_files(assets, tmp_path):
    """report.html and an asset copied beside it are written to files of their own, never through a link."""
    out = tmp_path / "report"
    (out / "assets").mkdir(parents=True)
    user_page, user_video = tmp_path / "notes.txt", tmp_path / "holiday.mp4"
    user_page.write_text("my notes")
    user_video.write_bytes(b"my video")
    (out / "report.html").symlink_to(user_page)
    (out / "assets" / assets["video"].name).symlink_to(user_video)
    page = write_report(out, assets["figure"], "<p>table</p>", {"clip": assets["video"]}, "", embed_limit_mb=0)
    assert not page.is_symlink() and "<p>table</p>" in page.read_text()
    copied = out / "assets" / assets["video"].name
    assert not copied.is_symlink() and copied.read_bytes() == assets["video"].read_bytes()
    assert user_page.read_text() == "my notes" and user_video.read_bytes() == b"my video"


def test_heldout_figure_draws_baselines_and_a_z_sensitivity_panel(tmp_path):
    steps = [0, 25, 50]
    objectives = ("cvae", "composition_kl")
    curves = {task: {scalar: {o: [(steps, [3.0, 2.0, 1.0 + s]) for s in (0.0, 0.2)] for o in objectives}
                     for scalar, _, _ in HELDOUT_PANELS} for task in ("spinkick", "backflip")}
    baselines = {task: {"hold_still": 2.2, "dataset_mean": 1.0, "hold_still_pose": 1.5, "dataset_mean_pose": 1.0,
                        "hold_still_raw": 14.0, "dataset_mean_raw": 6.0} for task in curves}
    z = {task: {o: {"own": 1.0, "shuffled": 1.5, "zero": 2.0} for o in ("cvae", "composition_kl")} for task in curves}
    path = plot_heldout_figure(curves, baselines, z, tmp_path / "fig.png")
    image = imread(path)
    assert image.shape[0] >= 2 * 400 and image.shape[1] >= 1800  # 2 task rows x 4 panels
    with pytest.raises(ValueError, match="no curves"):
        plot_heldout_figure({}, {}, {}, tmp_path / "none.png")


def test_paired_statistics_describe_the_difference_with_its_interval_and_exact_tails():
    better = paired([-0.3, -0.2, -0.25, -0.35, -0.28])
    assert better["ci95"][1] < 0 and better["mean_difference"] == pytest.approx(-0.276)
    assert better["wilcoxon_p"] == pytest.approx(0.0625)  # n = 5, all negative: the smallest two-sided p
    assert better["p_better"] == pytest.approx(1 / 32) and better["p_worse"] == 1.0
    mixed = paired([-0.3, 0.2, -0.1, 0.25])
    assert mixed["ci95"][0] < 0 < mixed["ci95"][1]
    assert paired([None, float("nan")])["n"] == 0
    assert first_reaching([0, 25, 50], [2.0, 0.9, 0.5], 1.0) == 25 and first_reaching([0], [2.0], 1.0) is None
    assert curve_mean([0, 25, 50], [2.0, 0.9, 0.5]) == pytest.approx(0.7) and curve_mean([0], [2.0]) is None


def test_a_reading_needs_five_seeds_and_a_test_of_its_size():
    """'better' rests on the one-sided exact signed-rank test at 0.05, not on the percentile interval, which
    at n = 5 lies below 0 for 3 of 5 seeds better (p = 0.125-0.31): with 5 seeds, all 5 must be better."""
    from svae_torchrl.reproduce.results_json import _reading
    assert _reading(paired([0.3, 0.2])) == "too few seeds"
    assert _reading(paired([-0.3, -0.2, -0.25, -0.35, -0.28])) == "better"
    assert _reading(paired([0.3, 0.2, 0.25, 0.35, 0.28])) == "worse"
    for d in ([-5, -5, -5, 0.1, 0.1], [-3, -2, -1, 0.2, 0.1], [-1, -1, -1, -1, 0.5]):
        stat = paired(d)
        assert stat["ci95"][1] < 0 and stat["p_better"] > 0.05 and _reading(stat) == "inconclusive", d
    # Its size under no effect: about 1/32 per side at n = 5 (the percentile interval read 7-8% per side).
    rng = np.random.default_rng(1)
    readings = [_reading(paired(rng.normal(0, 1, 5))) for _ in range(400)]
    assert readings.count("better") / 400 < 0.06 and readings.count("worse") / 400 < 0.06


def test_exact_wilcoxon_matches_scipy():
    scipy_stats = pytest.importorskip("scipy.stats", reason="scipy (dev extra) cross-checks the exact test")
    from svae_torchrl.reproduce.results_json import signed_rank_tails, wilcoxon_p
    rng = np.random.default_rng(0)
    for n in (3, 5, 8, 12):
        d = rng.normal(0.3, 1.0, n)
        assert wilcoxon_p(d) == pytest.approx(scipy_stats.wilcoxon(d).pvalue, rel=1e-9), n
        # One-sided each way; scipy's statistic is the positive-rank sum too.
        below, above = signed_rank_tails(d)
        assert below == pytest.approx(scipy_stats.wilcoxon(d, alternative="less").pvalue, rel=1e-9), n
        assert above == pytest.approx(scipy_stats.wilcoxon(d, alternative="greater").pvalue, rel=1e-9), n
    assert wilcoxon_p(np.zeros(4)) is None and signed_rank_tails(np.zeros(4)) is None


def _objective(zero_shot: list[float], own_z: float, boot: list[int], curve: list[float],
               wrong: float = 2.5) -> dict:
    seeds = [str(s) for s in range(len(zero_shot))]
    return {"generation_mse": {"per_seed": dict(zip(seeds, [0.4] * len(seeds)))},
            "zero_shot_mse": {"per_seed": dict(zip(seeds, zero_shot))},
            "zero_shot_controls": {"own_z": {"per_seed": dict.fromkeys(seeds, own_z)},
                                   "wrong_subskills": {"per_seed": dict.fromkeys(seeds, wrong)}},
            "iterations_to_threshold": {"bootstrap": dict(zip(seeds, boot))},
            "bootstrap_curve_mse": {"per_seed": dict(zip(seeds, curve))}}


def _judge(cvae: dict, other: dict, preset, baselines: dict, tasks=("spinkick",)) -> tuple[dict, dict]:
    from svae_torchrl.reproduce.results_json import _comparisons, _verdict
    comparisons = _comparisons({"cvae": cvae, "variational_mi": other}, preset, baselines)
    tasks = {task: {"comparisons": comparisons} for task in tasks}
    return comparisons["variational_mi"], _verdict(tasks, preset, ["cvae", "variational_mi"])["variational_mi"]


CVAE_SHOTS, MI_SHOTS = [2.02, 2.05, 2.01, 2.04, 2.03], [2.0, 2.03, 1.99, 2.02, 2.01]
CVAE_CURVE, MI_CURVE = [0.9, 0.95, 0.92, 0.91, 0.93], [0.85, 0.9, 0.88, 0.86, 0.87]


def test_a_zero_shot_difference_without_headroom_or_composition_is_no_evidence():
    """Subskill-only models that cannot generate the complex skill even from its own z (own-z control above the
    dataset-mean baseline) leave the subskill sum nothing to win; sums that decode no better than the dataset
    mean or a wrong subskill set carry nothing of it. Either way a consistent 0.02 there is not 'better'."""
    from svae_torchrl.reproduce.presets import PRESETS
    from svae_torchrl.reproduce.results_json import _verdict_table

    preset = PRESETS["quick"].replace(seeds=(0, 1, 2, 3, 4))
    baselines = {"hold_still": 2.1, "dataset_mean": 1.0}
    for own_z, reading, verdict in ((2.0, "no headroom", "inconclusive: zero-shot has no headroom; better on "
                                     "spinkick/bootstrap_curve_mse"),
                                    (0.5, "no composition", "inconclusive: zero-shot sums do not compose; better on "
                                     "spinkick/bootstrap_curve_mse")):
        measures, result = _judge(_objective(CVAE_SHOTS, own_z, [75] * 5, CVAE_CURVE),
                                  _objective(MI_SHOTS, own_z, [75] * 5, MI_CURVE), preset, baselines)
        zero_shot = measures["zero_shot_mse"]
        assert zero_shot["ci95"][1] < 0 and zero_shot["p_better"] == pytest.approx(1 / 32)
        assert zero_shot["reading"] == reading and zero_shot["headroom"]["has_headroom"] == (own_z < 1.0)
        assert not zero_shot["headroom"]["composes"]
        # Iterations to the threshold tie (one evaluation interval is their resolution); the curve mean does not.
        assert measures["iterations_to_threshold"]["mean_difference"] == 0
        assert measures["bootstrap_curve_mse"]["reading"] == "better"
        assert result["verdict"] == verdict and result["n_seeds"] == 5 and result["missing_seeds"] == []
        assert result["statistics"]["spinkick/zero_shot_mse"]["headroom"]["objective"]["own_z"] == own_z
        table = _verdict_table({"variational_mi": result})  # the report's view of what the verdict rests on
        assert f"<td>{reading}: -0.02 (p better 0.0312, worse 1; n 5)</td>" in table
    # Sums that beat the dataset mean and the wrong set: a difference there is evidence, and all 5 seeds agree.
    measures, result = _judge(_objective([x - 1.5 for x in CVAE_SHOTS], 0.4, [75] * 5, CVAE_CURVE),
                              _objective([x - 1.5 for x in MI_SHOTS], 0.4, [75] * 5, MI_CURVE), preset, baselines)
    assert measures["zero_shot_mse"]["reading"] == "better" and result["verdict"] == "supported"


def test_verdict_words_follow_every_task_and_measure():
    """'contradicted' only when every testable measure reads worse, 'mixed' when readings disagree, and a lost
    seed is counted, not dropped: it leaves too few seeds."""
    from svae_torchrl.reproduce.presets import PRESETS

    preset = PRESETS["quick"].replace(seeds=(0, 1, 2, 3, 4))
    baselines = {"hold_still": 2.1, "dataset_mean": 1.0}
    good = [x - 1.5 for x in CVAE_SHOTS]
    worse_shots, worse_curve = [x + 0.05 for x in good], [x + 0.05 for x in CVAE_CURVE]
    cvae = _objective(good, 0.4, [75] * 5, CVAE_CURVE)
    _, result = _judge(cvae, _objective(worse_shots, 0.4, [75] * 5, worse_curve), preset, baselines,
                       tasks=("spinkick", "backflip"))
    assert result["verdict"] == "contradicted"
    _, result = _judge(cvae, _objective(worse_shots, 0.4, [75] * 5, MI_CURVE), preset, baselines)
    assert result["verdict"].startswith("mixed: better on spinkick/bootstrap_curve_mse; worse on spinkick/zero")
    no_headroom = _objective(good, 2.0, [75] * 5, CVAE_CURVE)
    _, result = _judge(no_headroom, _objective(worse_shots, 2.0, [75] * 5, worse_curve), preset, baselines)
    assert result["verdict"] == "contradicted (zero-shot has no headroom)"
    lost = _objective(worse_shots, 0.4, [75] * 5, worse_curve)
    lost["bootstrap_curve_mse"]["per_seed"]["4"] = float("nan")  # a diverged bootstrap run
    measures, result = _judge(cvae, lost, preset, baselines)
    assert measures["bootstrap_curve_mse"]["missing_seeds"] == ["4"] and measures["bootstrap_curve_mse"]["n"] == 4
    assert result["verdict"] == "inconclusive: too few seeds" and result["n_seeds"] == 4
    assert result["missing_seeds"] == ["4"]


def test_an_objective_without_statistics_is_not_judged_and_says_why():
    from svae_torchrl.reproduce.presets import PRESETS
    from svae_torchrl.reproduce.results_json import _verdict

    preset = PRESETS["quick"]
    verdict = _verdict({"spinkick": {"comparisons": {}}}, preset, ["cvae", "composition_kl", "variational_mi"])
    assert verdict["composition_kl"]["verdict"] == "not judged: no zero-shot form (its term needs complex demos)"
    assert verdict["variational_mi"]["verdict"].startswith("not judged: no finished zero-shot or bootstrap runs")
    assert "cvae" not in verdict


def _paper_tasks(cvae: list[float], other: list[float], *, auc_shift: float = 0.0) -> dict:
    """Two tasks whose paper-protocol entries give cvae and variational_mi these final errors per seed (the areas
    are the finals plus ``auc_shift`` for variational_mi)."""
    def entry(finals: list[float], shift: float) -> dict:
        per_seed = {str(i): v for i, v in enumerate(finals)}
        return {"paper_figure3": {"final": {"per_seed": per_seed},
                                  "auc": {"per_seed": {k: v + shift for k, v in per_seed.items()}}}}
    return {task: {"objectives": {"cvae": entry(cvae, 0.0), "variational_mi": entry(other, auc_shift)},
                   "paper_baselines": {"dataset_mean": 1.5}} for task in ("spinkick", "backflip")}


def test_the_paper_claim_reads_one_symmetric_rule_and_untestable_readings_count_towards_neither_side():
    """Supported needs every task x measure better, contradicted every one worse (each a one-sided signed-rank
    test at 0.05: with 5 seeds all 5 differences of one sign); anything else is inconclusive, saying why."""
    from svae_torchrl.reproduce.presets import PRESETS
    from svae_torchrl.reproduce.results_json import _paper_claim

    preset = PRESETS["quick"]
    base = [1.0, 1.1, 0.9, 1.05, 0.95]
    better = [v - 0.1 - 0.01 * i for i, v in enumerate(base)]
    worse = [v + 0.1 + 0.01 * i for i, v in enumerate(base)]
    claim = _paper_claim(_paper_tasks(base, better), preset)["variational_mi"]
    assert claim["reading"] == "supported" and claim["seeds"] == 5 and claim["tests"] == 8
    assert claim["p_better"]["spinkick/final"] == pytest.approx(1 / 32) == claim["smallest_possible_p"]
    assert claim["effect"]["backflip/auc"] < 0 and claim["ci"]["backflip/auc"][1] < 0
    assert _paper_claim(_paper_tasks(base, worse), preset)["variational_mi"]["reading"] == "contradicted"
    # Better finals but a worse area: inconclusive, both named.
    mixed = _paper_claim(_paper_tasks(base, better, auc_shift=0.3), preset)["variational_mi"]
    assert mixed["reading"] == "inconclusive" and "better on spinkick/final" in mixed["reason"]
    assert "worse on spinkick/auc" in mixed["reason"]
    # Four seeds cannot be tested: better on every one still reads inconclusive, not supported.
    few = _paper_claim(_paper_tasks(base[:4], better[:4]), preset)["variational_mi"]
    assert few["reading"] == "inconclusive" and "untestable" in few["reason"] and few["seeds"] == 4
    assert _paper_claim({"spinkick": {"objectives": {}}}, preset)["nonvariational_mi"]["reading"] == "not judged"
    # Neither side below the dataset mean on any task: said in the reason, whatever the tests read.
    tasks = _paper_tasks(base, better)
    for entry in tasks.values():
        entry["paper_baselines"]["dataset_mean"] = 0.5
    blind = _paper_claim(tasks, preset)["variational_mi"]
    assert blind["headroom"] == {"spinkick": False, "backflip": False} and "no headroom" in blind["reason"]
    assert claim["headroom"] == {"spinkick": True, "backflip": True} and "no headroom" not in claim["reason"]
