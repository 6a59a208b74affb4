"""Closed-loop stage of the reproduction: the learned skill spaces acting in physics (issue 35, items 1-3).

One job per (task, seed of ``preset.closed_loop.seeds``), each its own ``python -m`` process (``workers`` at a
time), over the selected models of every objective of the primary protocol:

- arm ``tracking``: each model's policy decoder fitted by DART + DAgger on the complex skill
  (:mod:`svae_torchrl.reproduce.policy_dagger`), then run on it from held-out RSI starts with every latent source
  (:mod:`svae_torchrl.reproduce.closed_loop`), beside the shipped expert and the ``zfree_bc`` baseline (the same
  network fitted the same way with z at zero);
- arm ``composition``: fitted on the skills the run trained on (the subskills, in the paper protocol), then asked
  for each of them and for the complex skill (own posterior, mean, composed, wrong set): the paper's composition
  claim executed in physics.

Each job writes ``closed_loop/<task>_seed<k>.json`` (its record and the key it was made under: the runs' configs
and weights digests and the stage's settings; a rerun with the same key skips it) and ``..._qpos.npz`` (the first
start's poses of the expert, own z and composed z, for the report's video). ``closed_loop_results`` turns the
records into results.json's ``tasks.<task>.closed_loop`` (tracking arm), ``tasks.<task>.closed_loop_composition``
and ``skills.<skill>.closed_loop`` (composition arm), each a mean over the seeds with the seeds beside.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from svae_torchrl.cvae.run_folder import SELECTED
from svae_torchrl.reproduce.closed_loop import SOURCES, closed_loop_record, load_run
from svae_torchrl.reproduce.policy_dagger import DaggerConfig, finetune_policy, held_out_seeds, training_skills
from svae_torchrl.reproduce.presets import ClosedLoopSpec, Preset
from svae_torchrl.reproduce.runs import RunResult
from svae_torchrl.reproduce.stage_jobs import run_jobs, spec_from_json
from svae_torchrl.rl.data import read_card
from svae_torchrl.safe_files import atomic_write_bytes, atomic_write_json, read_json, sha256_of

__all__ = ["closed_loop_results", "dagger_config", "run_closed_loop"]

FOLDER = "closed_loop"
METRICS = ("success", "time_up", "time_up_min", "reward", "reward_ratio", "pose_error_cm", "pose_error_deg")
TRACED = ("expert", "own_z", "composed")  # the poses kept for the video


def dagger_config(spec: ClosedLoopSpec, seed: int) -> DaggerConfig:
    """The DAgger settings of ``spec`` at ``seed``."""
    return DaggerConfig(rounds=spec.rounds, starts=spec.dagger_starts, seconds=spec.seconds, steps=spec.steps,
                        seed=seed)


def _job(job: dict) -> dict:
    """One (task, seed) job: every arm, every objective (see the module doc); returns its record."""
    torch.set_num_threads(1)
    start = time.perf_counter()
    spec, task, demos = spec_from_json(ClosedLoopSpec, job["spec"]), job["task"], job["demos"]
    card = read_card(Path(demos))
    models = {objective: load_run(run) for objective, run in job["runs"].items()}
    dagger = dagger_config(spec, job["seed"])
    arms: dict[str, dict] = {}
    traces: dict[str, np.ndarray] = {}
    base_loss, base_config, _ = models.get("cvae", next(iter(models.values())))  # the z-free baseline's base
    base_config = dataclasses.replace(base_config, data=demos)
    for arm in spec.arms:
        fit_on = (task,) if arm == "tracking" else training_skills(base_config)
        asked = (task,) if arm == "tracking" else tuple(dict.fromkeys((task, *fit_on)))
        exclude = held_out_seeds(card, fit_on)
        zfree, zfree_fit = finetune_policy(base_loss, base_config, fit_on, dagger, zfree=True, exclude_seeds=exclude)
        entry: dict = {"fit_on": list(fit_on), "dagger": {"zfree_bc": zfree_fit}, "skills": {}}
        for n, (objective, (loss, config, _)) in enumerate(models.items()):
            config = dataclasses.replace(config, data=demos)
            tuned, fit = finetune_policy(loss, config, fit_on, dagger, exclude_seeds=exclude)
            entry["dagger"][objective] = fit
            for skill in asked:
                keep = {} if (skill == task and objective == job["video_objective"]) else None
                known = entry["skills"].get(skill, {}).get("expert") if keep is None else None
                record = closed_loop_record(tuned, config, demos, skill, starts=spec.starts, seconds=spec.seconds,
                                            zfree_bc=zfree if n == 0 else None, card=card, traces=keep,
                                            expert=known)
                slot = entry["skills"].setdefault(skill, {
                    "starts": record["starts"], "horizon_s": record["horizon_s"], "seeds": record["seeds"],
                    "expert": record["expert"], "objectives": {}, "notes": []})
                if n == 0:
                    slot["zfree_bc"] = record["zfree_bc"]
                slot["objectives"][objective] = record["sources"]
                slot["notes"] += [f"{objective}: {note}" for note in record["notes"]]
                if keep:  # the expert and own z from the tracking arm, composed z from the composition arm
                    wanted = TRACED if arm == "tracking" else ("composed",)
                    traces.update({name: np.stack(keep[name]) for name in wanted if keep.get(name)})
        arms[arm] = entry
    return {"task": task, "seed": job["seed"], "arms": arms, "video_objective": job["video_objective"],
            "seconds": time.perf_counter() - start, "traces": traces}


def main(argv: list[str] | None = None) -> None:
    """``python -m svae_torchrl.reproduce.closed_loop_stage JOB.json OUT.json``: run one job (the pipeline's)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("job", type=Path)
    parser.add_argument("out", type=Path)
    args = parser.parse_args(argv)
    job = read_json(args.job)
    record = _job(job)
    traces = record.pop("traces")
    atomic_write_bytes(args.out.with_name(args.out.stem + "_qpos.npz"), _npz(traces))
    atomic_write_json(args.out, {"key": job["key"], **record})


def _npz(arrays: Mapping[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _jobs(preset: Preset, results: Sequence[RunResult], demos: Path, out: Path
          ) -> tuple[list[dict], dict[str, dict], list[str]]:
    """The jobs to run (those whose record is missing or was made under another key), every current job's key by
    record stem, and notes."""
    spec, primary = preset.closed_loop, preset.primary_protocol()
    finished = {(r.spec.task, r.spec.objective, r.spec.seed): r for r in results
                if r.finished and r.spec.protocol == primary and not r.spec.variant}
    objectives = preset.paper_runs() if primary == "paper" else preset.objectives
    video = next((o for o in preset.video_objectives if o in objectives), objectives[0])
    jobs, keys, notes = [], {}, []
    for task in preset.tasks:
        for seed in spec.seeds:
            runs = {o: finished[task, o, seed].spec.out_dir for o in objectives if (task, o, seed) in finished}
            if missing := [o for o in objectives if o not in runs]:
                notes.append(f"Closed loop {task} seed {seed}: no finished run of {', '.join(missing)}")
            if not runs:
                continue
            key = json.loads(json.dumps({"spec": dataclasses.asdict(spec),
                   "runs": {o: [finished[task, o, seed].spec.record(), sha256_of((d / SELECTED).read_bytes())]
                            for o, d in runs.items()},
                   "demos": sha256_of((demos / "card.json").read_bytes())}))  # as the record keeps it
            target = out / FOLDER / f"{task}_seed{seed}.json"
            keys[target.stem] = key
            if target.is_file() and read_json(target).get("key") == key:
                print(f"[closed loop] skip {target.name}: made before from the same runs", flush=True)
                continue
            jobs.append({"task": task, "seed": seed, "spec": dataclasses.asdict(spec), "key": key,
                         "runs": {o: str(d) for o, d in runs.items()}, "demos": str(demos),
                         "video_objective": video, "target": str(target)})
    return jobs, keys, notes


def run_closed_loop(preset: Preset, results: Sequence[RunResult], demos: Path, out: Path,
                    env: Mapping[str, str]) -> tuple[dict[str, dict], list[str]]:
    """Run the stage's missing jobs (``preset.workers`` processes at a time); returns the records made from the
    current runs, by file stem, and notes (a crashed job's log tail among them)."""
    if preset.closed_loop is None:
        return {}, []
    folder = out / FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    jobs, keys, notes = _jobs(preset, results, demos, out)
    records, crashed = run_jobs(jobs, keys, folder, __name__, preset.workers, env, "closed loop")
    return records, notes + crashed


def _mean(values: Sequence[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.mean(known)) if known else None


def _averaged(entries: Sequence[dict]) -> dict:
    """Per metric, the mean over seeds' entries (a source missing from a seed is left out of its mean)."""
    return {m: _mean([e.get(m) for e in entries]) for m in METRICS if any(m in e for e in entries)}


def _skill_table(slots: Mapping[str, dict]) -> dict:
    """results.json's closed-loop table of one skill from each seed's slot (see the module doc), by seed label."""
    seeds = sorted(slots)
    first = slots[seeds[0]]
    objectives = dict.fromkeys(o for s in seeds for o in slots[s]["objectives"])
    table = {"starts": first["starts"], "horizon_s": first["horizon_s"], "seeds": seeds,
             "expert": {"name": first["expert"]["name"], **_averaged([slots[s]["expert"] for s in seeds])},
             "zfree_bc": _averaged([slots[s]["zfree_bc"] for s in seeds if "zfree_bc" in slots[s]]),
             "objectives": {o: {src: _averaged([slots[s]["objectives"][o][src] for s in seeds
                                                if src in slots[s]["objectives"].get(o, {})])
                                for src in SOURCES if any(src in slots[s]["objectives"].get(o, {}) for s in seeds)}
                            for o in objectives},
             "per_seed": {s: {"expert": slots[s]["expert"], "zfree_bc": slots[s].get("zfree_bc"),
                                   "objectives": slots[s]["objectives"]} for s in seeds},
             "notes": sorted({n for s in seeds for n in slots[s]["notes"]})}
    return table


def closed_loop_results(records: Mapping[str, dict], preset: Preset) -> tuple[dict[str, dict], dict[str, dict]]:
    """(per task: {"closed_loop": tracking arm's table, "closed_loop_composition": composition arm's on the task},
    per subskill: {"closed_loop": the composition arm's table}) from the jobs' records."""
    tasks: dict[str, dict] = {}
    subskills: dict[str, dict[str, dict]] = {}  # a subskill's slots over every task's models, "task/seed"
    dagger = dataclasses.asdict(dagger_config(preset.closed_loop, 0)) if preset.closed_loop else None
    for task in preset.tasks:
        mine = [r for r in records.values() if r["task"] == task]
        for arm, name in (("tracking", "closed_loop"), ("composition", "closed_loop_composition")):
            slots = {str(r["seed"]): r["arms"][arm]["skills"][task] for r in mine if arm in r["arms"]}
            fitted = next((r["arms"][arm]["fit_on"] for r in mine if arm in r["arms"]), None)
            if slots:
                tasks.setdefault(task, {})[name] = {**_skill_table(slots), "policy_fitted_on": fitted,
                                                    "dagger": dagger}
        for record in mine:
            for skill, slot in record["arms"].get("composition", {}).get("skills", {}).items():
                if skill != task:
                    subskills.setdefault(skill, {})[f"{task}/{record['seed']}"] = slot
    skills = {skill: {"closed_loop": {**_skill_table(slots), "policy_fitted_on": "the run's training skills",
                                      "dagger": dagger}}
              for skill, slots in subskills.items()}
    return tasks, skills


if __name__ == "__main__":
    main()
