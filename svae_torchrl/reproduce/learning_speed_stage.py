"""Learning-speed stage of the reproduction (issue 35, item 4): one job per (task, seed of
``preset.learning_speed.seeds``), each its own ``python -m`` process (the spec's ``workers`` at a time), over the
paper protocol's runs (trained on the subskills only) of every objective; the job is
:func:`svae_torchrl.reproduce.learning_speed.learning_speed_job`.

Each job writes ``learning_speed/<task>_seed<k>.json`` (its record and the key it was made under: the runs' configs
and selected weights' digests, the dataset card's and the stage's settings but its seed list; a rerun with the same
key skips it, so adding seeds runs only theirs)
and its PPO run folders under ``learning_speed/<task>_seed<k>/<contender>/`` (an interrupted job resumes them).
``learning_speed_results`` turns the records into results.json's ``tasks.<task>.learning_speed`` and
``plot_learning_speed`` draws ``learning_speed.png`` (the curves, per contender, mean and range over the seeds).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from svae_torchrl.cvae.run_folder import SELECTED
from svae_torchrl.reproduce.closed_loop import load_run
from svae_torchrl.reproduce.closed_loop_stage import dagger_config
from svae_torchrl.reproduce.learning_speed import BASELINES, learning_speed_job
from svae_torchrl.reproduce.presets import ClosedLoopSpec, LearningSpeedSpec, Preset
from svae_torchrl.reproduce.results_json import signed_rank_tails
from svae_torchrl.reproduce.runs import RunResult
from svae_torchrl.reproduce.stage_jobs import run_jobs, spec_from_json
from svae_torchrl.rl.data import read_card
from svae_torchrl.safe_files import atomic_write_json, read_json, sha256_of

__all__ = ["learning_speed_results", "plot_learning_speed", "run_learning_speed"]

FOLDER = "learning_speed"


def _job(job: dict) -> dict:
    """One (task, seed) job (see the module doc); returns its record."""
    torch.set_num_threads(1)
    models = {}
    for objective, run in job["runs"].items():
        loss, config, _ = load_run(run)
        models[objective] = (loss, dataclasses.replace(config, data=job["demos"]))
    dagger = dagger_config(spec_from_json(ClosedLoopSpec, job["closed_loop"]), job["seed"])
    return learning_speed_job(spec_from_json(LearningSpeedSpec, job["spec"]), job["task"], job["seed"], models,
                              read_card(Path(job["demos"])), dagger, Path(job["target"]).parent)


def main(argv: list[str] | None = None) -> None:
    """``python -m svae_torchrl.reproduce.learning_speed_stage JOB.json OUT.json``: run one job (the pipeline's)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("job", type=Path)
    parser.add_argument("out", type=Path)
    args = parser.parse_args(argv)
    job = read_json(args.job)
    atomic_write_json(args.out, {"key": job["key"], **_job(job)})


def _jobs(preset: Preset, results: Sequence[RunResult], demos: Path, out: Path
          ) -> tuple[list[dict], dict[str, dict], list[str]]:
    """The jobs to run (record missing or made under another key), every current job's key by record stem, and
    notes."""
    spec = preset.learning_speed
    finished = {(r.spec.task, r.spec.objective, r.spec.seed): r for r in results
                if r.finished and r.spec.protocol == "paper" and not r.spec.variant}
    objectives = preset.paper_runs()
    jobs, keys, notes = [], {}, []
    for task in spec.tasks:
        for seed in spec.seeds:
            runs = {o: finished[task, o, seed].spec.out_dir for o in objectives if (task, o, seed) in finished}
            if missing := [o for o in objectives if o not in runs]:
                notes.append(f"Learning speed {task} seed {seed}: no finished paper-protocol run of "
                             f"{', '.join(missing)}")
            if not runs:
                continue
            key = json.loads(json.dumps({  # the seed list and the parallelism do not change a seed's job
                "spec": {k: v for k, v in dataclasses.asdict(spec).items() if k not in ("seeds", "workers")},
                "closed_loop": dataclasses.asdict(preset.closed_loop),
                "runs": {o: [finished[task, o, seed].spec.record(), sha256_of((d / SELECTED).read_bytes())]
                         for o, d in runs.items()},
                "demos": sha256_of((demos / "card.json").read_bytes())}))
            target = out / FOLDER / f"{task}_seed{seed}.json"
            keys[target.stem] = key
            if target.is_file() and read_json(target).get("key") == key:
                print(f"[learning speed] skip {target.name}: made before from the same runs", flush=True)
                continue
            jobs.append({"task": task, "seed": seed, "spec": dataclasses.asdict(spec), "key": key,
                         "closed_loop": dataclasses.asdict(preset.closed_loop),
                         "runs": {o: str(d) for o, d in runs.items()}, "demos": str(demos), "target": str(target)})
    return jobs, keys, notes


def run_learning_speed(preset: Preset, results: Sequence[RunResult], demos: Path, out: Path,
                       env: Mapping[str, str]) -> tuple[dict[str, dict], list[str]]:
    """Run the stage's missing jobs (``preset.learning_speed.workers`` processes at a time); returns the records made
    from the current runs, by file stem, and notes (a crashed job's log tail among them)."""
    if preset.learning_speed is None:
        return {}, []
    folder = out / FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    jobs, keys, notes = _jobs(preset, results, demos, out)
    records, crashed = run_jobs(jobs, keys, folder, __name__, preset.learning_speed.workers, env, "learning speed")
    return records, notes + crashed


def _stats(values: Sequence[float]) -> dict:
    return {"mean": float(np.mean(values)), "min": float(np.min(values)), "max": float(np.max(values))}


def _task_table(records: Sequence[dict]) -> dict:
    """results.json's ``learning_speed`` of one task from its seeds' records."""
    records = sorted(records, key=lambda r: r["seed"])
    seeds = [str(r["seed"]) for r in records]
    names = list(dict.fromkeys(c for r in records for c in r["contenders"]))
    contenders = {}
    for name in names:
        mine = {str(r["seed"]): r["contenders"][name] for r in records if name in r["contenders"]}
        reached = [c["frames_to_target"] for c in mine.values() if c["frames_to_target"] is not None]
        contenders[name] = {
            "frames_to_target": {s: c["frames_to_target"] for s, c in mine.items()},
            "reached": f"{len(reached)}/{len(mine)}",
            "start_ratio": _stats([c["start_ratio"] for c in mine.values()]),
            "final_ratio": _stats([c["final_ratio"] for c in mine.values()]),
            "mean_ratio": _stats([c["mean_ratio"] for c in mine.values()]),
            "mean_ratio_per_seed": {s: c["mean_ratio"] for s, c in mine.items()},
            "train_s": float(sum(c["train_s"] for c in mine.values()))}
    objectives = [n for n in names if n not in BASELINES]
    paired = {}
    for objective in objectives:
        for other in [*BASELINES, *(o for o in objectives if o == "cvae" and o != objective)]:
            both = [s for s in seeds if s in contenders[objective]["mean_ratio_per_seed"]
                    and s in contenders[other]["mean_ratio_per_seed"]]
            diffs = [contenders[objective]["mean_ratio_per_seed"][s] - contenders[other]["mean_ratio_per_seed"][s]
                     for s in both]
            if diffs:
                tails = signed_rank_tails(np.array(diffs))
                paired.setdefault(objective, {})[f"vs_{other}"] = {
                    "mean_ratio_difference": {s: d for s, d in zip(both, diffs, strict=True)},
                    "mean": float(np.mean(diffs)), "seeds_better": sum(d > 0 for d in diffs), "seeds": len(diffs),
                    # the exact one-sided signed-rank p that the objective's curve lies above, and its least
                    # possible value at this many seeds (1 / 2^n)
                    "p_above": tails and tails[1], "smallest_possible_p": 0.5 ** len(diffs)}
    first = records[0]
    return {"budget_frames": first["budget_frames"], "target": first["target"], "seeds": seeds,
            "expert": {"name": first["expert"]["name"],
                       "score_per_seed": {str(r["seed"]): r["expert"]["score"] for r in records}},
            "start": "z at the composed z (sum of the subskills' mean embeddings), policy fitted on the subskills "
                     "(DART + DAgger); zfree_bc: the same with z = 0; scratch: fresh weights, z = 0",
            "contenders": contenders, "paired": paired,
            "cost_s": {"fit": float(sum(r["fit_s"] for r in records)),
                       "ppo": float(sum(c["train_s"] for c in contenders.values())),
                       "jobs": float(sum(r["seconds"] for r in records))},
            "figure": "learning_speed.png"}


def learning_speed_results(records: Mapping[str, dict]) -> dict[str, dict]:
    """Per task, results.json's ``learning_speed`` table (see :func:`_task_table`) from the jobs' records."""
    tasks: dict[str, list[dict]] = {}
    for record in records.values():
        tasks.setdefault(record["task"], []).append(record)
    return {task: _task_table(mine) for task, mine in tasks.items()}


def plot_learning_speed(records: Mapping[str, dict], path: Path) -> Path | None:
    """The reward curves as a fraction of the expert's score against frames, one panel per task, per contender
    the mean over seeds and its range, the target as a line; None when there is no record."""
    if not records:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in records.values()})
    fig, axes = plt.subplots(1, len(tasks), figsize=(6.5 * len(tasks), 4.2), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        mine = [r for r in records.values() if r["task"] == task]
        names = list(dict.fromkeys(c for r in mine for c in r["contenders"]))
        for name in names:
            curves = [np.array(r["contenders"][name]["curve"], dtype=float) / [1e6, r["expert"]["score"]]
                      for r in mine if name in r["contenders"]]
            length = min(len(c) for c in curves)
            frames = curves[0][:length, 0]
            ratios = np.stack([c[:length, 1] for c in curves])
            line, = ax.plot(frames, ratios.mean(0), label=f"{name} ({len(curves)} seeds)",
                            linestyle="--" if name in BASELINES else "-")
            ax.fill_between(frames, ratios.min(0), ratios.max(0), color=line.get_color(), alpha=0.15)
        ax.axhline(mine[0]["target"], color="k", linewidth=0.8, linestyle=":", label="target")
        ax.set(title=f"{task}: PPO on the complex skill", xlabel="frames (millions)",
               ylabel="evaluation score / expert's")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main()
