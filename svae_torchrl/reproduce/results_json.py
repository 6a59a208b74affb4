"""``OUT/results.json``: every run's held-out evaluation gathered per task and objective, paired statistics over
seeds against cvae, the verdict computed from them, and the issue's targets met or not.

Read from each finished run's ``final_eval.json`` (the validation-selected model on the test windows) and its
CSV logs (curves, ``train/grad_share*``). All MSEs are held-out normalised MSE unless a key says ``pose`` or
``raw``. Paired statistics: per seed, objective minus cvae; the mean difference with a seeded percentile
bootstrap 95% confidence interval (a description), and Wilcoxon's exact signed-rank p-values, two-sided and
one-sided each way. A reading rests on a one-sided test of size :data:`ALPHA` (the claim is directional): with
5 seeds "better" needs all 5 differences below 0 (p = 1/32), which a percentile interval of 5 values does not.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from svae_torchrl.cvae.mi_estimators import counterexample, estimator_check, scale_sweep
from svae_torchrl.cvae.run_folder import FINAL_EVAL
from svae_torchrl.reproduce.presets import PAPER_OBJECTIVES, Preset
from svae_torchrl.reproduce.runs import RunResult
from svae_torchrl.safe_files import atomic_write_json

__all__ = ["build_results", "curve", "curve_mean", "first_reaching", "headline_html", "paired", "results_html",
           "verdict_text"]

REFERENCE = "cvae"
BOOTSTRAP_RESAMPLES = 10_000
MIN_SEEDS = 5  # paired seeds a reading needs (at n = 5 Wilcoxon's smallest one-sided p is 1/32)
ALPHA = 0.05  # size of each one-sided signed-rank test a reading rests on
#: The verdict's measures: zero-shot MSE, and the bootstrap protocol's held-out curve mean. Iterations to the
#: threshold are reported with their statistics but left out: counted in evaluation intervals, they tie
#: (every objective at 75 steps on spinkick in the quick preset) and a tie reads as no evidence either way.
VERDICT_MEASURES = ("zero_shot_mse", "bootstrap_curve_mse")
#: The paper claim's measures (paper protocol): the selected model's held-out error, and the curve's area.
PAPER_MEASURES = ("final", "auc")
MI_CHECK_SAMPLES = 20_000  # Monte-Carlo draws of the estimator check (standard errors about 0.02 nats)


def curve(run: RunResult, name: str) -> tuple[list[int], list[float]]:
    """(steps, values) of one logged scalar of a run (empty when it was not logged)."""
    path = run.spec.out_dir / "logs" / "scalars" / f"{name}.csv"
    if not path.is_file():
        return [], []
    with path.open(newline="") as f:
        rows = [(int(float(s)), float(v)) for s, v in csv.reader(f)]
    return [s for s, _ in rows], [v for _, v in rows]


def curve_mean(steps: Sequence[int], values: Sequence[float]) -> float | None:
    """Mean of a held-out curve over its evaluations after step 0 (None: none): lower is faster and lower, and
    unlike iterations-to-threshold it is not quantised to the evaluation interval."""
    after = [v for s, v in zip(steps, values) if s > 0]
    return float(np.mean(after)) if after else None


def first_reaching(steps: Sequence[int], values: Sequence[float], level: float) -> int | None:
    """The first step whose value is at most ``level`` (None: never)."""
    return next((s for s, v in zip(steps, values) if v <= level), None)


def paired(differences: Sequence[float], *, seed: int = 0) -> dict[str, object]:
    """Mean of paired differences, its bootstrap 95% CI and Wilcoxon's signed-rank p-values: two-sided, and
    one-sided for a difference below 0 (``p_better``) and above 0 (``p_worse``)."""
    d = np.asarray([x for x in differences if x is not None and not math.isnan(x)], dtype=float)
    if d.size == 0:
        return {"n": 0, "mean_difference": None, "ci95": None, "wilcoxon_p": None, "p_better": None,
                "p_worse": None}
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, (BOOTSTRAP_RESAMPLES, d.size))].mean(1)
    tails = signed_rank_tails(d)
    return {"n": int(d.size), "mean_difference": float(d.mean()),
            "ci95": [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))],
            "wilcoxon_p": wilcoxon_p(d), "p_better": tails and tails[0], "p_worse": tails and tails[1],
            "differences": d.tolist()}


def wilcoxon_p(differences: np.ndarray) -> float | None:
    """Two-sided Wilcoxon signed-rank p-value (twice the smaller of :func:`signed_rank_tails`); None if all
    differences are zero."""
    tails = signed_rank_tails(differences)
    return None if tails is None else float(min(1.0, 2 * min(tails)))


def signed_rank_tails(differences: np.ndarray) -> tuple[float, float] | None:
    """One-sided Wilcoxon signed-rank p-values (P(T+ <= observed), P(T+ >= observed)), T+ the rank sum of the
    positive differences: small for differences mostly below 0, and above 0. Exact: zeros dropped, average
    ranks for ties, every sign assignment enumerated (up to 20 non-zero differences; a normal approximation with
    continuity correction beyond). None if all zero."""
    d = np.asarray(differences, dtype=float)
    d = d[d != 0]
    n = d.size
    if n == 0:
        return None
    order = np.argsort(np.abs(d))
    ranks = np.empty(n)
    ranks[order] = np.arange(1, n + 1)
    for value in np.unique(np.abs(d)):  # ties share their average rank
        tied = np.abs(d) == value
        ranks[tied] = ranks[tied].mean()
    observed = ranks[d > 0].sum()
    if n > 20:
        mean, sd = ranks.sum() / 2, math.sqrt((ranks ** 2).sum() / 4)
        below = 0.5 * math.erfc(-(observed - mean + 0.5) / sd / math.sqrt(2))  # normal P(T+ <= observed)
        above = 0.5 * math.erfc((observed - mean - 0.5) / sd / math.sqrt(2))
        return float(min(1.0, below)), float(min(1.0, above))
    signs = (np.arange(2 ** n)[:, None] >> np.arange(n)) & 1  # every subset of positive signs
    totals = signs @ ranks
    return float(np.mean(totals <= observed + 1e-9)), float(np.mean(totals >= observed - 1e-9))


def _reading(stat: dict[str, object]) -> str:
    """'better' when the one-sided signed-rank test of (objective - cvae) < 0 rejects at :data:`ALPHA`, 'worse'
    when the test the other way does, else 'inconclusive'; 'too few seeds' under :data:`MIN_SEEDS`."""
    if not stat.get("n"):
        return "not measured"
    if stat["n"] < MIN_SEEDS:
        return "too few seeds"
    if stat["p_better"] is None:  # every difference 0
        return "inconclusive"
    return "better" if stat["p_better"] <= ALPHA else "worse" if stat["p_worse"] <= ALPHA else "inconclusive"


def _final(run: RunResult) -> dict | None:
    path = run.spec.out_dir / FINAL_EVAL
    return json.loads(path.read_text()) if path.is_file() else None


def _per_seed(runs: Sequence[RunResult], key: str) -> dict[str, float]:
    out = {}
    for run in runs:
        final = _final(run)
        if final is not None and key in final["test"]:
            out[str(run.spec.seed)] = final["test"][key]
    return out


def _summary(per_seed: dict[str, float | None]) -> dict[str, object]:
    values = [v for v in per_seed.values() if v is not None]
    return {"mean": float(np.mean(values)) if values else None, "per_seed": per_seed}


def _grad_share(runs: Sequence[RunResult]) -> tuple[dict[str, float] | None, str]:
    """Mean over logged steps and seeds of every ``train/grad_share*`` scalar, or None and why."""
    shares: dict[str, list[float]] = {}
    for run in runs:
        folder = run.spec.out_dir / "logs" / "scalars" / "train"
        for path in sorted(folder.glob("grad_share*.csv")) + sorted(folder.glob("grad_share/*.csv")):
            name = path.relative_to(folder).with_suffix("").as_posix()
            shares.setdefault(name, []).extend(curve(run, f"train/{name}")[1])
    if not shares:
        return None, "no train/grad_share* scalar in the training logs (the training loop does not log it yet)"
    return {k: float(np.mean(v)) for k, v in shares.items()}, "mean over logged steps and seeds"


def build_results(preset: Preset, results: Sequence[RunResult], path: Path,
                  closed_loop: tuple[dict[str, dict], dict[str, dict]] = ({}, {}),
                  learning_speed: Mapping[str, dict] | None = None) -> dict:
    """Write ``path`` (results.json) and return it; ``closed_loop`` holds the closed-loop stage's tables per task
    and per subskill (:func:`svae_torchrl.reproduce.closed_loop_stage.closed_loop_results`), ``learning_speed``
    the learning-speed stage's per task
    (:func:`svae_torchrl.reproduce.learning_speed_stage.learning_speed_results`)."""
    finished = [r for r in results if r.finished]

    def runs_of(task: str, protocol: str, label: str) -> list[RunResult]:
        return [r for r in finished if (r.spec.task, r.spec.protocol, r.spec.label) == (task, protocol, label)]

    out: dict[str, object] = {
        "preset": preset.name,
        "protocol": {
            "metric": "held-out normalised generation MSE (test split; each entry's squared error over its "
                      "variance on the test windows), horizon = the encoded window; pose-only and raw beside it",
            "selection": "per run, the evaluation step with the lowest validation generation MSE",
            "bootstrap_threshold": preset.threshold,
            "paired_statistics": "objective - cvae per seed: mean, percentile-bootstrap 95% CI "
                                 f"({BOOTSTRAP_RESAMPLES} resamples, seed 0), Wilcoxon signed-rank p",
            "seeds": list(preset.seeds), "protocols": list(preset.protocols),
        },
        "tasks": {},
    }
    labels = list(dict.fromkeys(r.spec.label for r in results))
    for task in preset.tasks:
        main = [r for r in finished if r.spec.task == task and r.spec.protocol == "main"]
        paper = [r for r in finished if r.spec.task == task and r.spec.protocol == "paper"]
        finals = [f for f in (_final(r) for r in main or paper) if f is not None]
        if not finals:
            out["tasks"][task] = {"note": "no finished main or paper run with a final_eval.json"}
            continue
        entry: dict[str, object] = {
            "baselines": _baselines(finals), "horizon": finals[0]["horizon"],
            "test_windows": finals[0]["test_windows"], "held_out": all(f["held_out"] for f in finals),
            "data": finals[0]["splits"], "objectives": {},
        }
        if paper:
            entry["paper_baselines"] = _baselines([f for f in (_final(r) for r in paper) if f is not None])
        for label in labels:
            paper_runs = runs_of(task, "paper", label)
            if paper_runs:
                entry["objectives"].setdefault(label, {})["paper_figure3"] = _paper_entry(paper_runs)
            runs = runs_of(task, "main", label)
            if not runs:
                continue
            shots, boots = runs_of(task, "zeroshot", label), runs_of(task, "bootstrap", label)
            share, share_note = _grad_share(runs)
            curves = {kind: {str(r.spec.seed): curve(r, "eval/generation_mse_normalized") for r in group}
                      for kind, group in (("bootstrap", boots), ("scratch", runs))}
            steps_to = {kind: {seed: first_reaching(*c, preset.threshold) for seed, c in by_seed.items()}
                        for kind, by_seed in curves.items()}
            entry["objectives"].setdefault(label, {}).update({
                "generation_mse": _summary(_per_seed(runs, "generation_mse_normalized")),
                "generation_mse_pose": _summary(_per_seed(runs, "generation_mse_pose_normalized")),
                "generation_mse_raw": _summary(_per_seed(runs, "generation_mse")),
                "selected_step": {str(r.spec.seed): (_final(r) or {}).get("selected_step") for r in runs},
                "z_sensitivity": {"own": _summary(_per_seed(runs, "generation_mse_normalized")),
                                  "shuffled": _summary(_per_seed(runs, "z_shuffled_mse_normalized")),
                                  "zero": _summary(_per_seed(runs, "z_zero_mse_normalized")),
                                  "shuffled_from_another_episode": _summary(
                                      _per_seed(runs, "z_shuffled_other_episode"))["mean"]},
                "zero_shot_mse": _summary(_per_seed(shots, "composition_mse_normalized")) if shots else None,
                "zero_shot_controls": {
                    "wrong_subskills": _summary(_per_seed(shots, "composition_wrong_mse_normalized")),
                    "own_z": _summary(_per_seed(shots, "generation_mse_normalized"))} if shots else None,
                "iterations_to_threshold": steps_to if boots else {"scratch": steps_to["scratch"]},
                "bootstrap_curve_mse": _summary({seed: curve_mean(*c) for seed, c in curves["bootstrap"].items()})
                if boots else None,
                "grad_share": share, "grad_share_note": share_note,
            })
        entry["comparisons"] = _comparisons(entry["objectives"], preset, entry["baselines"])
        entry.update(closed_loop[0].get(task, {}))
        if task in (learning_speed or {}):
            entry["learning_speed"] = learning_speed[task]
        out["tasks"][task] = entry
    if closed_loop[1]:
        out["skills"] = closed_loop[1]
    out["verdict"] = {"paper_claim": _paper_claim(out["tasks"], preset),
                      "diagnostics": _verdict(out["tasks"], preset,
                                              [r.spec.label for r in results if r.spec.protocol != "paper"])}
    out["targets"] = _targets(out["tasks"])
    draws = {"samples": MI_CHECK_SAMPLES}  # docs/mi-estimators.md
    out["mi_estimator_check"] = {**estimator_check(**draws), "scale_sweep": scale_sweep(**draws),
                                 "counterexample": counterexample(math.sqrt(0.1), **draws)}
    atomic_write_json(path, out)
    return out


def _baselines(finals: Sequence[dict]) -> dict[str, float]:
    """The trivial baselines on the test windows, the mean over runs (a seed with its own split has its own)."""
    names = {"hold_still": "hold_still_mse_normalized", "dataset_mean": "dataset_mean_mse_normalized",
             "hold_still_pose": "hold_still_mse_pose_normalized",
             "dataset_mean_pose": "dataset_mean_mse_pose_normalized", "hold_still_raw": "hold_still_mse",
             "dataset_mean_raw": "dataset_mean_mse"}
    return {name: float(np.mean([f["test"][key] for f in finals])) for name, key in names.items()}


def _seed_grid(runs: Sequence[RunResult], name: str) -> list[list[float | None]]:
    """A logged scalar of every run on one step grid: rows ``[step, mean over seeds, value per seed...]`` (seeds
    in run order; None where a seed did not log that step); [] when no run logged it."""
    by_seed = [dict(zip(*curve(r, name))) for r in runs]
    rows = []
    for step in sorted(set().union(*by_seed)):
        values = [values_at.get(step) for values_at in by_seed]
        known = [v for v in values if v is not None]
        rows.append([step, float(np.mean(known)), *values])
    return rows


def _paper_entry(runs: Sequence[RunResult]) -> dict[str, object]:
    """Figure 3 of the paper protocol for one objective: the held-out complex-demo generation error (decoded
    from the complex posterior) over training; ``final`` = the validation-selected model's, ``auc`` = the mean
    of the curve after step 0 (its area over the steps, per evaluation); the MI bound, H(V) and the posterior
    scale over training beside it (the last MI bound per seed: None where the objective has none)."""
    runs = sorted(runs, key=lambda r: r.spec.seed)
    name = "eval/generation_mse_normalized"
    last_bound = {str(r.spec.seed): (curve(r, "train/mi_bound")[1] or [None])[-1] for r in runs}
    return {"seeds": [str(r.spec.seed) for r in runs], "curve": _seed_grid(runs, name),
            "final": _summary(_per_seed(runs, "generation_mse_normalized")),
            "auc": _summary({str(r.spec.seed): curve_mean(*curve(r, name)) for r in runs}),
            "mi_bound": _summary(last_bound),
            "diagnostics": {scalar: _seed_grid(runs, f"train/{scalar}") for scalar in ("mi_bound", "entropy_v",
                                                                                         "z_scale")}}


def _paper_headroom(tasks: dict[str, dict], label: str) -> dict[str, bool]:
    """Per task, whether ``label`` or cvae generates the held-out complex demos better than the dataset-mean
    baseline (median of the final errors over seeds): where neither does, neither has learnt the complex skill
    and their difference says nothing of the claim."""
    out = {}
    for task, entry in tasks.items():
        objectives, mean = entry.get("objectives", {}), entry.get("paper_baselines", {}).get("dataset_mean")
        finals = [objectives.get(o, {}).get("paper_figure3", {}).get("final", {}).get("per_seed", {})
                  for o in (label, REFERENCE)]
        if mean is not None and all(finals):
            out[task] = any(float(np.median([v for v in f.values() if _measured(v)] or [math.inf])) < mean
                            for f in finals)
    return out


def _paper_claim(tasks: dict[str, dict], preset: Preset) -> dict[str, dict]:
    """The paper's claim that the shaped objectives "attain better overall performance and train faster" than
    eq. 1, per shaped objective on the paper protocol: per task, the paired (objective - cvae) final held-out
    error and area under the held-out curve, each read by one-sided signed-rank tests of size :data:`ALPHA`
    both ways. One symmetric rule: 'supported' when every task x measure reads better, 'contradicted' when
    every one reads worse (each an intersection of tests, so of size ALPHA), else 'inconclusive' with the
    reason; a reading that cannot be tested (too few seeds, not measured) counts towards neither side."""
    out = {}
    for label in PAPER_OBJECTIVES[1:]:
        stats = {}
        for task, entry in tasks.items():
            objectives = entry.get("objectives", {})
            mine = objectives.get(label, {}).get("paper_figure3")
            ref = objectives.get(REFERENCE, {}).get("paper_figure3")
            if mine and ref:
                for measure in PAPER_MEASURES:
                    stats[f"{task}/{measure}"] = _pair(mine[measure]["per_seed"], ref[measure]["per_seed"], preset)
        if not stats:
            out[label] = {"reading": "not judged", "reason": f"no finished paper-protocol runs of {label} and "
                          f"{REFERENCE}", "seeds": 0, "tests": 0}
            continue
        readings = {k: s["reading"] for k, s in stats.items()}
        better = [k for k, r in readings.items() if r == "better"]
        worse = [k for k, r in readings.items() if r == "worse"]
        untestable = [k for k, r in readings.items() if r in ("too few seeds", "not measured")]
        headroom = _paper_headroom(tasks, label)
        n = min(s["n"] for s in stats.values())
        if len(better) == len(readings):
            reading, reason = "supported", f"better on every task and measure ({', '.join(better)})"
        elif len(worse) == len(readings):
            reading, reason = "contradicted", f"worse on every task and measure ({', '.join(worse)})"
        else:
            reading = "inconclusive"
            reason = "; ".join(part for part in (
                f"untestable: {', '.join(untestable)} (fewer than {MIN_SEEDS} paired seeds)" if untestable else "",
                f"better on {', '.join(better)}" if better else "", f"worse on {', '.join(worse)}" if worse else "",
                f"no difference shown on {', '.join(k for k, r in readings.items() if r == 'inconclusive')}"
                if "inconclusive" in readings.values() else "") if part)
        if not any(headroom.values()):
            reason += ("; no headroom: on no task does either side generate the held-out complex demos better than "
                       "the dataset-mean baseline, so the comparison cannot show what the claim is about")
        out[label] = {"reading": reading, "reason": reason, "seeds": n, "tests": 2 * len(stats), "headroom": headroom,
                      "smallest_possible_p": 0.5 ** n if n else None,
                      "effect": {k: s["mean_difference"] for k, s in stats.items()},
                      "ci": {k: s["ci95"] for k, s in stats.items()},
                      "p_better": {k: s["p_better"] for k, s in stats.items()},
                      "p_worse": {k: s["p_worse"] for k, s in stats.items()}, "measures": readings}
    return out


def _censored(value: int | None, preset: Preset) -> float:
    """Iterations to threshold, 'never' counted as one evaluation past the run's last step (censored)."""
    steps = preset.protocol_steps or preset.steps
    return float(value) if value is not None else float(steps + preset.eval_interval)


def _measured(value: float | None) -> bool:
    return value is not None and not math.isnan(value)


def _pair(mine: dict[str, float | None], theirs: dict[str, float | None], preset: Preset, *, censor: bool = False
          ) -> dict[str, object]:
    """Paired statistics of mine - theirs over the seeds both measured (censored iterations when ``censor``);
    ``seeds`` lists them and ``missing_seeds`` the preset's seeds left out (a crashed, unfinished or NaN run on
    either side), so a lost seed is seen, not silently dropped."""
    seeds = sorted(set(mine) & set(theirs), key=int)
    if censor:
        diffs = {s: _censored(mine[s], preset) - _censored(theirs[s], preset) for s in seeds}
    else:
        diffs = {s: mine[s] - theirs[s] for s in seeds if _measured(mine[s]) and _measured(theirs[s])}
    stat = paired(list(diffs.values()))
    return {**stat, "reading": _reading(stat), "seeds": list(diffs),
            "missing_seeds": [str(s) for s in preset.seeds if str(s) not in diffs]}


def _median(per_seed: dict[str, float | None], seeds: Sequence[str]) -> float | None:
    values = [per_seed[s] for s in seeds if s in per_seed and _measured(per_seed[s])]
    return float(np.median(values)) if values else None


def _zero_shot_headroom(mine: dict, ref: dict, baselines: dict[str, float], seeds: Sequence[str]
                        ) -> dict[str, object]:
    """Whether the zero-shot protocol can show a difference, from each side's medians over the paired
    ``seeds``. ``has_headroom``: at least one of the two subskill-only models generates the complex skill from
    its own z (the upper-bound control) better than the dataset-mean baseline; when neither does, decoding the
    subskill sum cannot do better either. ``composes``: at least one side's subskill sum decodes the complex
    skill better than both the dataset-mean baseline and the wrong subskill set; when neither does, the sums
    carry nothing of the complex skill and their difference is noise."""
    mean = baselines["dataset_mean"]
    sides = {}
    for name, entry in (("objective", mine), ("reference", ref)):
        controls = entry["zero_shot_controls"]
        own = _median(controls["own_z"]["per_seed"], seeds)
        composition = _median(entry["zero_shot_mse"]["per_seed"], seeds)
        wrong = _median(controls["wrong_subskills"]["per_seed"], seeds)
        sides[name] = {"own_z": own, "composition": composition, "wrong_subskills": wrong,
                       "composes": composition is not None and composition < mean
                       and (wrong is None or composition < wrong)}
    return {**sides, "dataset_mean": mean, "statistic": "median over the paired seeds",
            "has_headroom": any(v["own_z"] is not None and v["own_z"] < mean for v in sides.values()),
            "composes": any(v["composes"] for v in sides.values())}


def _comparisons(objectives: dict[str, dict], preset: Preset, baselines: dict[str, float]) -> dict[str, dict]:
    """Paired (objective - cvae) statistics per measure, over the seeds both have; a zero-shot measure without
    headroom or whose subskill sums compose on neither side (:func:`_zero_shot_headroom`) reads 'no headroom'
    or 'no composition' whatever its statistics."""
    ref = objectives.get(REFERENCE)
    if ref is None or "generation_mse" not in ref:
        return {}
    out = {}
    for label, entry in objectives.items():
        if label == REFERENCE or "generation_mse" not in entry:
            continue
        measures = {}
        measures["generation_mse"] = _pair(entry["generation_mse"]["per_seed"], ref["generation_mse"]["per_seed"],
                                           preset)
        if entry["zero_shot_mse"] and ref["zero_shot_mse"]:
            measures["zero_shot_mse"] = _pair(entry["zero_shot_mse"]["per_seed"], ref["zero_shot_mse"]["per_seed"],
                                              preset)
            headroom = _zero_shot_headroom(entry, ref, baselines, measures["zero_shot_mse"]["seeds"])
            measures["zero_shot_mse"]["headroom"] = headroom
            if not headroom["has_headroom"]:
                measures["zero_shot_mse"]["reading"] = "no headroom"
            elif not headroom["composes"]:
                measures["zero_shot_mse"]["reading"] = "no composition"
        if "bootstrap" in entry["iterations_to_threshold"] and "bootstrap" in ref["iterations_to_threshold"]:
            measures["iterations_to_threshold"] = _pair(entry["iterations_to_threshold"]["bootstrap"],
                                                        ref["iterations_to_threshold"]["bootstrap"], preset,
                                                        censor=True)
        if entry["bootstrap_curve_mse"] and ref["bootstrap_curve_mse"]:
            measures["bootstrap_curve_mse"] = _pair(entry["bootstrap_curve_mse"]["per_seed"],
                                                    ref["bootstrap_curve_mse"]["per_seed"], preset)
        out[label] = measures
    return out


_UNTESTABLE = {"no headroom": "zero-shot has no headroom", "no composition": "zero-shot sums do not compose"}


def _verdict(tasks: dict[str, dict], preset: Preset, labels: Sequence[str]) -> dict[str, object]:
    """The claim (a shaping objective beats cvae zero-shot and trains faster when bootstrapped: a lower mean
    held-out curve, :data:`VERDICT_MEASURES`), per objective of ``labels``, from the readings of every task x
    measure: 'supported' when all read 'better' and 'contradicted' when all that can be tested read 'worse'
    (each an intersection of one-sided tests of size :data:`ALPHA`, so the verdict has that size too); 'mixed'
    when some read better and some worse; else 'inconclusive', saying why: too few seeds, a zero-shot
    measure that cannot be tested (no headroom, no composition), missing measures, and which measures read
    better or worse. An objective with no statistics is 'not judged', with the reason."""
    expected = [f"{task}/{name}" for task in tasks for name in VERDICT_MEASURES]
    verdict = {}
    for label in labels:
        if label == REFERENCE:
            continue
        stats = {f"{task}/{name}": entry["comparisons"][label][name] for task, entry in tasks.items()
                 for name in VERDICT_MEASURES if name in entry.get("comparisons", {}).get(label, {})}
        if not stats:
            base = label.split("@")[0]
            why = ("no zero-shot form (its term needs complex demos)" if base == "composition_kl"
                   else "the preset runs no zero-shot runs of it" if base not in preset.zeroshot_objectives
                   else f"no finished zero-shot or bootstrap runs of it and of {REFERENCE}")
            verdict[label] = {"verdict": f"not judged: {why}", "n_seeds": 0, "statistics": {}}
            continue
        readings = {k: s["reading"] for k, s in stats.items()}
        better = [k for k in expected if readings.get(k) == "better"]
        worse = [k for k in expected if readings.get(k) == "worse"]
        untestable = sorted({_UNTESTABLE[r] for r in readings.values() if r in _UNTESTABLE})
        missing = [k for k in expected if k not in stats]
        if any(r in ("too few seeds", "not measured") for r in readings.values()):
            word = "inconclusive: too few seeds"
        elif len(better) == len(expected):
            word = "supported"
        elif better and worse:
            word = f"mixed: better on {', '.join(better)}; worse on {', '.join(worse)}"
        elif worse and len(worse) + sum(r in _UNTESTABLE for r in readings.values()) == len(expected):
            word = "contradicted" + (f" ({'; '.join(untestable)})" if untestable else "")
        else:
            reasons = [*untestable, *([f"missing {', '.join(missing)}"] if missing else []),
                       *([f"better on {', '.join(better)}"] if better else []),
                       *([f"worse on {', '.join(worse)}"] if worse else [])]
            word = "inconclusive" + (f": {'; '.join(reasons)}" if reasons else "")
        lost = {seed for s in stats.values() for seed in s.get("missing_seeds", [])}
        verdict[label] = {"verdict": word, "n_seeds": min(s["n"] for s in stats.values()),
                          "missing_seeds": sorted(lost, key=int),
                          "statistics": {k: {f: s[f] for f in ("mean_difference", "ci95", "wilcoxon_p", "p_better",
                                                                "p_worse", "n", "seeds", "reading", "headroom")
                                             if f in s}
                                         for k, s in stats.items()}}
    return verdict


def _targets(tasks: dict[str, dict]) -> dict[str, object]:
    """The issue's quick-preset targets: best objective <= 0.5 x hold-still and < dataset-mean on every task;
    own-z <= 0.8 x shuffled-z (for that best objective)."""
    out = {}
    for task, entry in tasks.items():
        if "objectives" not in entry or not entry["objectives"]:
            continue
        means = {k: v["generation_mse"]["mean"] for k, v in entry["objectives"].items()
                 if "generation_mse" in v and v["generation_mse"]["mean"] is not None}
        if not means:
            continue
        best = min(means, key=means.get)
        z = entry["objectives"][best]["z_sensitivity"]
        hold, mean = entry["baselines"]["hold_still"], entry["baselines"]["dataset_mean"]
        own, shuffled = z["own"]["mean"], z["shuffled"]["mean"]
        out[task] = {"best_objective": best, "best_generation_mse": means[best],
                     "ratio_to_hold_still": means[best] / hold, "below_half_hold_still": means[best] <= 0.5 * hold,
                     "below_dataset_mean": means[best] < mean,
                     "own_over_shuffled": own / shuffled if shuffled else None,
                     "own_below_0.8_shuffled": own <= 0.8 * shuffled if shuffled else None}
        if not shuffled:
            out[task]["z_test"] = ("not made: the test windows come from one episode, and a shuffled z is drawn "
                                   "from other episodes only; collect more episodes per skill")
    return out


def _fmt(value: object) -> str:
    return f"{value:.3g}" if isinstance(value, float) else "n/a" if value is None else str(value)


def verdict_text(summary: dict) -> str:
    """The verdict on the paper's claim (paper protocol), then the extensions' diagnostic verdict, from
    results.json's paired statistics."""
    claim = "; ".join(f"{k}: {v['reading']} ({v['reason']}; {v['seeds']} paired seed{'s' * (v['seeds'] != 1)}, "
                      f"{v['tests']} one-sided tests)" if v["seeds"] else f"{k}: {v['reading']} ({v['reason']})"
                      for k, v in summary["verdict"]["paper_claim"].items())
    diagnostics = "; ".join(f"{k}: {v['verdict']}" + (f" ({v['n_seeds']} paired seed{'s' * (v['n_seeds'] != 1)})"
                                                      if v["n_seeds"] else "")
                            for k, v in summary["verdict"]["diagnostics"].items())
    text = ("Verdict on the paper's claim, better and faster than eq. 1 (paper protocol: final held-out error "
            f"and area under the held-out curve, objective - cvae, paired over seeds): {claim or 'not judged'}")
    return text + (f". Diagnostics beyond the paper (zero-shot and bootstrap): {diagnostics}" if diagnostics else "")


def _shares_text(shares: dict[str, float] | None) -> str | None:
    """``{"rollout": 0.41, "mi": 0.23}`` as ``rollout 41%, mi 23%`` (largest first)."""
    if not shares:
        return None
    return ", ".join(f"{name} {value:.0%}" for name, value in sorted(shares.items(), key=lambda kv: -kv[1]))


def _per_seed_text(values: dict[str, object] | None) -> str | None:
    """``{"0": 100, "1": None}`` as ``seed 0: 100, seed 1: not reached``."""
    if not values:
        return None
    return ", ".join(f"seed {seed}: {'not reached' if v is None else _fmt(v)}" for seed, v in values.items())


def headline_html(summary: dict) -> str:
    """The report's first lines: the verdict, then per task each objective's held-out generation MSE beside the
    trivial baselines it must beat (hold the first state; predict the dataset mean)."""
    from html import escape

    parts = ["<h2>Headline</h2>", f'<p class="reading">{escape(verdict_text(summary))}</p>']
    for task, entry in summary["tasks"].items():
        if "objectives" not in entry:
            continue
        if "paper_baselines" in entry:
            b = entry["paper_baselines"]
            scores = ", ".join(f"{label} {_fmt(o['paper_figure3']['final']['mean'])} (curve mean "
                               f"{_fmt(o['paper_figure3']['auc']['mean'])})"
                               for label, o in entry["objectives"].items() if "paper_figure3" in o)
            parts.append(f"<p><b>{escape(task)}</b>, paper protocol (trained on the subskills): held-out complex-"
                         f"demo generation MSE from the complex posterior (normalised, mean over seeds) "
                         f"{escape(scores)}; baselines: hold-still {_fmt(b['hold_still'])}, dataset mean "
                         f"{_fmt(b['dataset_mean'])}.</p>")
        scores = ", ".join(f"{label} {_fmt(o['generation_mse']['mean'])}"
                           for label, o in entry["objectives"].items() if "generation_mse" in o)
        if scores:
            b = entry["baselines"]
            parts.append(f"<p><b>{escape(task)}</b>, trained on the task (beyond the paper): held-out generation "
                         f"MSE (normalised, mean over seeds) {escape(scores)}; baselines: hold-still "
                         f"{_fmt(b['hold_still'])}, dataset mean {_fmt(b['dataset_mean'])}.</p>")
    return "\n".join(parts)


def results_html(summary: dict) -> str:
    """The report's view of results.json: baselines, per-objective held-out measures, verdict and targets."""
    from html import escape

    parts = ["<h3>Held-out evaluation (results.json)</h3>"]
    head = ("objective", "generation (norm.)", "pose (norm.)", "raw", "own z", "shuffled z", "zero z",
            "zero-shot", "wrong subskills", "own z (zero-shot run)", "iterations to threshold (bootstrap)",
            "bootstrap curve mean", "encoder gradient share")
    for task, entry in summary["tasks"].items():
        if "objectives" not in entry:
            parts.append(f"<p>{escape(task)}: {escape(entry.get('note', ''))}</p>")
            continue
        b = entry["baselines"]
        parts.append(f"<p><b>{escape(task)}</b>: hold-still {_fmt(b['hold_still'])}, dataset-mean "
                     f"{_fmt(b['dataset_mean'])} (normalised); horizon {entry['horizon']} steps, "
                     f"{entry['test_windows']} test windows, held out: {entry['held_out']}.</p>")
        rows = []
        for label, o in entry["objectives"].items():
            if "generation_mse" not in o:
                continue
            zs, zc = o["zero_shot_mse"], o["zero_shot_controls"]
            boot = o["iterations_to_threshold"].get("bootstrap")
            cells = [label, o["generation_mse"]["mean"], o["generation_mse_pose"]["mean"],
                     o["generation_mse_raw"]["mean"], o["z_sensitivity"]["own"]["mean"],
                     o["z_sensitivity"]["shuffled"]["mean"], o["z_sensitivity"]["zero"]["mean"],
                     zs["mean"] if zs else None, zc["wrong_subskills"]["mean"] if zc else None,
                     zc["own_z"]["mean"] if zc else None, _per_seed_text(boot),
                     (o["bootstrap_curve_mse"] or {}).get("mean"),
                     _shares_text(o["grad_share"])]
            rows.append("<tr>" + "".join(f"<td>{escape(_fmt(c))}</td>" for c in cells) + "</tr>")
        if rows:
            parts.append('<table class="summary"><thead><tr>' + "".join(f"<th>{escape(h)}</th>" for h in head)
                         + "</tr></thead><tbody>" + "".join(rows) + "</tbody></table>")
        parts.append(_paper_table(entry))
        for key, what in (("closed_loop", "policy fitted on the task"),
                          ("closed_loop_composition", "policy fitted on the training skills only")):
            if key in entry:
                parts.append(closed_loop_html(f"{task}, closed loop ({what})", entry[key]))
        if "learning_speed" in entry:
            parts.append(learning_speed_html(task, entry["learning_speed"]))
    for skill, entry in summary.get("skills", {}).items():
        parts.append(closed_loop_html(f"{skill}, closed loop (policy fitted on the training skills)",
                                      entry["closed_loop"]))
    parts.append(f"<p>{escape(verdict_text(summary))}</p>")
    parts.append(_claim_table(summary["verdict"]["paper_claim"]))
    parts.append(_verdict_table(summary["verdict"]["diagnostics"]))
    parts.append(f"<p>Targets: {escape(json.dumps(summary['targets']))}</p>")
    return "".join(parts)


def closed_loop_html(title: str, table: dict) -> str:
    """One closed-loop table of results.json: a row per (objective, latent source), the z-free baseline and the
    expert, means over the seeds listed."""
    from html import escape

    head = ("policy", "success", "time up (s)", "min (s)", "reward", "reward / expert's", "pose error (cm)",
            "(deg)")
    named = [(f"{o} / {src}", row) for o, sources in table["objectives"].items() for src, row in sources.items()]
    named += [("zfree_bc", table["zfree_bc"]), (f"expert: {table['expert']['name']}", table["expert"])]
    rows = ["<tr>" + "".join(f"<td>{escape(_fmt(c))}</td>" for c in (
        name, row.get("success"), row.get("time_up"), row.get("time_up_min"), row.get("reward"),
        row.get("reward_ratio"), row.get("pose_error_cm"), row.get("pose_error_deg"))) + "</tr>"
        for name, row in named if row]
    return (f"<p><b>{escape(title)}</b>: {table['starts']} held-out RSI starts of {table['horizon_s']:g} s, seeds "
            f"{escape(', '.join(map(str, table['seeds'])))}.</p>" + '<table class="summary"><thead><tr>'
            + "".join(f"<th>{escape(h)}</th>" for h in head) + "</tr></thead><tbody>" + "".join(rows)
            + "</tbody></table>")


def learning_speed_html(task: str, table: dict) -> str:
    """results.json's learning-speed table of one task: a row per contender (frames to the target per seed, the
    evaluation score over the expert's at the start, at the end and averaged over the budget), then the paired
    differences of that average."""
    from html import escape

    head = ("start", "frames to target per seed", "reached", "score / expert's at start", "at end",
            "mean over the budget", "PPO s")
    rows = ["<tr>" + "".join(f"<td>{escape(_fmt(c))}</td>" for c in (
        name, _per_seed_text(c["frames_to_target"]), c["reached"], c["start_ratio"]["mean"], c["final_ratio"]["mean"],
        c["mean_ratio"]["mean"], c["train_s"])) + "</tr>" for name, c in table["contenders"].items()]
    pairs = "; ".join(f"{o} - {versus.removeprefix('vs_')}: {p['mean']:+.3f} ({p['seeds_better']}/{p['seeds']} "
                      f"seeds above, one-sided p {_fmt(p.get('p_above'))})"
                      for o, against in table["paired"].items() for versus, p in against.items())
    return (f"<p><b>{escape(task)}, learning speed</b>: PPO on {escape(task)} for {table['budget_frames']} frames; "
            f"target {table['target']:g}x the expert's ({escape(table['expert']['name'])}) score from the same "
            f"starts; seeds {escape(', '.join(table['seeds']))}. {escape(table['start'])}.</p>"
            '<table class="summary"><thead><tr>' + "".join(f"<th>{escape(h)}</th>" for h in head)
            + "</tr></thead><tbody>" + "".join(rows) + "</tbody></table>"
            f"<p>Mean score ratio over the budget, paired differences: {escape(pairs)}.</p>")


def _paper_table(entry: dict) -> str:
    """The paper protocol's numbers of one task: per objective, final and curve-mean held-out error per seed,
    and the last MI bound."""
    from html import escape

    rows = []
    for label, o in entry["objectives"].items():
        paper = o.get("paper_figure3")
        if paper:
            cells = [label, paper["final"]["mean"], _per_seed_text(paper["final"]["per_seed"]), paper["auc"]["mean"],
                     _per_seed_text(paper["auc"]["per_seed"]), paper["mi_bound"]["mean"]]
            rows.append("<tr>" + "".join(f"<td>{escape(_fmt(c))}</td>" for c in cells) + "</tr>")
    if not rows:
        return ""
    head = ("objective (paper protocol)", "final (selected model)", "per seed", "curve mean", "per seed",
            "last MI bound (nats)")
    return ('<table class="summary"><thead><tr>' + "".join(f"<th>{escape(h)}</th>" for h in head)
            + "</tr></thead><tbody>" + "".join(rows) + "</tbody></table>")


def _claim_table(claim: dict) -> str:
    """What the paper-claim verdict rests on: per objective and task x measure, the reading, the mean paired
    difference (objective - cvae), its CI and the one-sided p-values."""
    from html import escape

    measures = list(dict.fromkeys(k for v in claim.values() for k in v.get("measures", {})))
    if not measures:
        return ""
    rows = []
    for label, v in claim.items():
        cells = [escape(label), escape(v["reading"])]
        for m in measures:
            if m not in v.get("measures", {}):
                cells.append("")
                continue
            ci = v["ci"][m]
            cells.append(escape(f"{v['measures'][m]}: {_fmt(v['effect'][m])} [{_fmt(ci and ci[0])}, "
                                f"{_fmt(ci and ci[1])}] (p better {_fmt(v['p_better'][m])}, worse "
                                f"{_fmt(v['p_worse'][m])})"))
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    head = "".join(f"<th>{escape(m)}</th>" for m in ("objective", "paper claim", *measures))
    return f'<table class="summary"><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}</tbody></table>'


def _verdict_table(verdict: dict) -> str:
    """What each verdict rests on: per objective and task x measure, the reading, the mean paired difference
    (objective - cvae), the one-sided p-values and the seeds paired."""
    from html import escape

    measures = list(dict.fromkeys(k for v in verdict.values() for k in v["statistics"]))
    if not measures:
        return ""
    head = "".join(f"<th>{escape(m)}</th>" for m in ("objective", *measures))
    rows = []
    for label, v in verdict.items():
        cells = [escape(label)]
        for m in measures:
            s = v["statistics"].get(m)
            cells.append("" if s is None else escape(
                f"{s['reading']}: {_fmt(s['mean_difference'])} (p better {_fmt(s.get('p_better'))}, "
                f"worse {_fmt(s.get('p_worse'))}; n {s['n']})"))
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    return f'<table class="summary"><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}</tbody></table>'
