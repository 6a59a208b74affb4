"""The stages in order, each timed: demonstrations, training runs, closed loop, learning speed, figure and table,
videos, report.

Layout of ``out``: ``demos/`` (unless ``--demos`` names another dataset), ``runs/<task>/<objective>/seed<k>/``
(the paper protocol's, zero-shot and bootstrap runs under ``runs/<task>/paper/...``, ``runs/<task>/zeroshot/...``
and ``runs/<task>/bootstrap/...``), ``closed_loop/`` (the closed-loop stage's records per task and seed,
:mod:`svae_torchrl.reproduce.closed_loop_stage`), ``learning_speed/`` (the learning-speed stage's records and PPO
runs, :mod:`svae_torchrl.reproduce.learning_speed_stage`), ``paper_figure3.png`` (the paper protocol),
``figure3.png`` (the runs trained on the task), ``learning_speed.png``, ``results.json``, ``summary.md``,
``videos/``, ``report.html``, ``timings.json`` (this invocation's stage wall times, per-run training times,
rendering frame rates). Rerunning with the same ``out`` skips what is finished: collected skills, finished runs
(interrupted ones resume), closed-loop and learning-speed records and videos of unchanged runs.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

from svae_torchrl.cvae.run_folder import CHECKPOINT
from svae_torchrl.folder_lock import lock_folder
from svae_torchrl.reproduce.closed_loop_stage import FOLDER, closed_loop_results, run_closed_loop
from svae_torchrl.reproduce.demos import check_windows, collect, dataset_notes
from svae_torchrl.reproduce.learning_speed_stage import (
    learning_speed_results,
    plot_learning_speed,
    run_learning_speed,
)
from svae_torchrl.reproduce.paper_figure import plot_paper_figure3
from svae_torchrl.reproduce.presets import Preset
from svae_torchrl.reproduce.report import write_report
from svae_torchrl.reproduce.results import extra_metrics_html, records_of, summary_html, write_heldout_figure
from svae_torchrl.reproduce.results_json import build_results, headline_html, results_html, verdict_text
from svae_torchrl.reproduce.runs import RunResult, base_config, plan_runs, run_all
from svae_torchrl.reproduce.videos import RenderStats, decode, render_decoded, render_policy_videos
from svae_torchrl.safe_files import atomic_write_json, atomic_write_text, read_json

__all__ = ["reproduce", "child_env"]

ROOT = Path(__file__).resolve().parents[2]


def child_env() -> dict[str, str]:
    """The environment of the stage processes: one torch thread each, offscreen GL, this repo importable."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env.setdefault("MUJOCO_GL", "osmesa")
    paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join(paths if str(ROOT) in paths else [*paths, str(ROOT)])
    return env


class Timings:
    """Wall time of each stage, printed as it ends."""

    def __init__(self) -> None:
        self.stages: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        print(f"== {name}", flush=True)
        start = time.perf_counter()
        try:
            yield
        finally:
            self.stages[name] = time.perf_counter() - start
            print(f"== {name}: {self.stages[name]:.1f} s", flush=True)


def _figures(preset: Preset, results: Sequence[RunResult], summary: dict, out: Path) -> dict[str, Path]:
    """{caption: PNG}: the paper protocol's Figure 3 (``paper_figure3.png``) first where it ran, then the
    extension runs' held-out figure (``figure3.png``) where they ran."""
    figures = {}
    if "paper" in preset.protocols and any(r.finished and r.spec.protocol == "paper" for r in results):
        figures["Figure 3, paper protocol"] = plot_paper_figure3(summary["tasks"], out / "paper_figure3.png")
    if "main" in preset.protocols or not figures:
        figures["Held-out evaluation of the runs trained on the task (beyond the paper)"] = write_heldout_figure(
            results, summary, out / "figure3.png")
    return figures


def _videos(preset: Preset, out: Path, demos: Path, results: Sequence[RunResult], stats: RenderStats
            ) -> tuple[dict[str, Path], list[str]]:
    """Render (or reuse) each task's videos; returns {caption: path} and notes on what could not be rendered."""
    finished = {r.spec.id: r for r in results if r.finished}
    folder = out / "videos"
    manifest_path = folder / "manifest.json"
    manifest = read_json(manifest_path) if manifest_path.is_file() else {}
    videos: dict[str, Path] = {}
    notes: list[str] = []
    seeds = [preset.video_seed, *(s for s in preset.seeds if s != preset.video_seed)]
    chosen = [o for o in preset.video_objectives if o in preset.objectives] or [preset.objectives[0]]
    interpolated = next(o for o in (preset.interpolation_objective, chosen[0]) if o in preset.objectives)
    for task in preset.tasks:
        for objective in dict.fromkeys([*chosen, interpolated]):
            middle = "" if preset.primary_protocol() == "main" else f"{preset.primary_protocol()}/"
            run = next((finished[i] for i in (f"{task}/{middle}{objective}/seed{s}" for s in seeds) if i in finished),
                       None)
            if run is None:
                notes.append(f"No video of {task} / {objective}: none of its runs finished.")
                continue
            name, seed = f"{task}_{objective}", run.spec.seed
            key = {"config": run.spec.record(),
                   "video": [preset.video_steps, list(preset.video_size), preset.interpolation_points]}
            with_interpolation = objective == interpolated
            files = manifest.get(name, {}).get("files", [])
            if manifest.get(name, {}).get("key") == key and all((folder / f).is_file() for f in files):
                print(f"[videos] skip {name}: rendered before from the same run", flush=True)
                paths = [folder / f for f in files]
            else:
                try:
                    decoded = decode(run.spec.out_dir / CHECKPOINT, demos, preset.video_steps,
                                     preset.interpolation_points)
                    comparison, interpolation = render_decoded(
                        decoded, folder / f"{name}.mp4",
                        folder / f"{task}_interpolation_{objective}.mp4" if with_interpolation else None,
                        label=f"{objective}, seed {seed}", size=preset.video_size, stats=stats)
                except (ValueError, RuntimeError) as err:
                    notes.append(f"Video of {task} / {objective} (seed {seed}) failed: {err}")
                    continue
                paths = [p for p in (comparison, interpolation) if p is not None]
                manifest[name] = {"key": key, "files": [p.name for p in paths]}
                atomic_write_json(manifest_path, manifest)
                print(f"[videos] wrote {', '.join(p.name for p in paths)}", flush=True)
            videos[f"{task}: demonstration | generated | zero-shot composition "
                   f"({objective}, seed {seed})"] = paths[0]
            if with_interpolation and len(paths) > 1:
                caption = f"{task}: latent interpolation between subskill embeddings ({objective}, seed {seed})"
                videos[caption] = paths[1]
    return videos, notes


def _run_notes(results: Sequence[RunResult]) -> list[str]:
    done = [r for r in results if r.status == "done"]
    skipped = [r for r in results if r.status == "skipped"]
    failed = [r for r in results if r.status == "failed"]
    notes = [f"Training runs: {len(results)} planned, {len(done)} trained now, {len(skipped)} finished before "
             f"(skipped), {len(failed)} crashed."]
    notes += [f"CRASHED RUN {r.spec.id} ({r.where}): {r.tail}" for r in failed]
    finished = [r for r in results if r.finished]
    if finished:
        times = ", ".join(f"{r.spec.id} " + (f"{r.train_s:.0f} s" if r.train_s is not None else
                                             f"{r.wall_s:.0f} s in its last start (earlier starts not timed)")
                          for r in finished)
        known = [r.train_s for r in finished if r.train_s is not None]
        notes.append(f"Training time per run, summed over its starts (one process and one torch thread each): "
                     f"{times}. In all {sum(known) / 3600:.2f} core-hours over the {len(known)} of "
                     f"{len(finished)} finished runs whose every start was timed.")
    return notes


def _fields_text(changes: Mapping[str, object]) -> str:
    return " ".join(f"{k}={v}" for k, v in changes.items()) or "none"


def _preset_note(preset: Preset, demos: Path) -> str:
    return (f"Preset {preset.name!r}: tasks {', '.join(preset.tasks)}; objectives {', '.join(preset.objectives)} "
            f"(cvae = eq. 1, variational_mi = eq. 6, nonvariational_mi = eq. 7, composition_kl = ours); seeds "
            f"{', '.join(map(str, preset.seeds))}; {preset.steps} optimiser steps per run, evaluated every "
            f"{preset.eval_interval}; training config set: {_fields_text(preset.train)}"
            f"{''.join(f', {o}: ' + _fields_text(c) for o, c in preset.objective_train.items())}; "
            f"{preset.workers} runs in "
            f"parallel on {os.cpu_count()} CPU cores ({platform.processor() or 'cpu'}). "
            f"Demonstrations: {demos}.")


def _video_note(preset: Preset) -> str:
    return (f"Videos: each from the final checkpoint of seed {preset.video_seed} (the next finished seed if that "
            "run crashed; the caption names it), on the complex skill's longest demonstration (the first of "
            f"equals; at most {preset.video_steps} steps). Generated = the decoder's mean rollout from the "
            "demonstration's first state under its own encoding; zero-shot = the same under the sum of the "
            "subskill embeddings; the interpolation decodes (1 - w) z_a + w z_b between the first two subskills "
            "from that first state.")


def reproduce(preset: Preset, out: Path, *, demos: Path | None = None,
              overrides: Sequence[tuple[str, Mapping[str, object]]] = (), ray_init: dict | None = None) -> int:
    """Run every stage of ``preset`` under ``out`` (holding its lock); returns the number of crashed training runs.
    With ``ray_init`` (``ray.init`` arguments) the training runs are Ray tasks (:func:`runs.run_all`)."""
    with lock_folder(out):
        return _reproduce(preset, Path(out), demos=demos, overrides=overrides, ray_init=ray_init)


def _reproduce(preset: Preset, out: Path, *, demos: Path | None,
               overrides: Sequence[tuple[str, Mapping[str, object]]], ray_init: dict | None) -> int:
    start = time.perf_counter()
    demos = Path(demos) if demos is not None else out / "demos"
    configs = {task: base_config(preset, task, demos) for task in preset.tasks}  # checks the training fields first
    out.mkdir(parents=True, exist_ok=True)
    env, timings, stats = child_env(), Timings(), RenderStats()

    with timings.stage("demos"):
        demos.mkdir(parents=True, exist_ok=True)
        collect(demos, preset, env)
        for task, config in configs.items():
            check_windows(demos, task, config.complex_window, config.subskill_window)
    with timings.stage("train"):
        results = run_all(plan_runs(preset, out, demos, overrides), preset.workers, env, ray_init=ray_init)
    with timings.stage("closed_loop"):
        closed_loop, closed_loop_notes = run_closed_loop(preset, results, demos, out, env)
    with timings.stage("learning_speed"):
        learning, learning_notes = run_learning_speed(preset, results, demos, out, env)
    with timings.stage("figure"):
        primary = preset.primary_protocol()
        records = records_of(results, primary)
        summary = build_results(preset, results, out / "results.json", closed_loop_results(closed_loop, preset),
                                learning_speed_results(learning))
        figures = _figures(preset, results, summary, out)
        if (curves := plot_learning_speed(learning, out / "learning_speed.png")) is not None:
            figures["Learning speed: PPO on the complex skill from each objective's subskill-trained policy"] = curves
        table, markdown = summary_html(records)
        markdown += "\n" + verdict_text(summary) + "\n"
        table += results_html(summary)
        atomic_write_text(out / "summary.md", markdown)
        table += extra_metrics_html(results, primary)
        print(markdown, flush=True)
    with timings.stage("render"):
        videos, video_notes = _videos(preset, out, demos, results, stats)
        policy_videos, policy_notes = render_policy_videos(out / FOLDER, closed_loop, out / "videos",
                                                           preset.video_size, stats)
        videos.update(policy_videos)
        video_notes += closed_loop_notes + learning_notes + policy_notes
    with timings.stage("report"):
        stage_times = ", ".join(f"{k} {v:.1f} s" for k, v in timings.stages.items())
        notes = [_preset_note(preset, demos), *dataset_notes(demos, preset.skills()), *_run_notes(results),
                 _video_note(preset), *video_notes,
                 f"Stage wall times of this invocation: {stage_times} (the report stage itself excluded). "
                 f"Rendering: {stats.frames} frames at {stats.render_fps:.1f} frames/s (encoding "
                 f"{stats.encode_s:.1f} s)."]
        figure, *extra = figures.values()
        report = write_report(out, figure, table, videos, notes, headline=headline_html(summary),
                              extra_figures=dict(zip(list(figures)[1:], extra, strict=True)),
                              title=f"Reproduction report ({preset.name})")

    failed = [r for r in results if r.status == "failed"]
    timing = {"preset": preset.name, "stages": timings.stages, "total_s": time.perf_counter() - start,
              "runs": {r.spec.id: {"status": r.status, "wall_s": r.wall_s, "train_s": r.train_s,
                                   "skipped": r.status == "skipped"}
                       for r in results},
              "render": {"frames": stats.frames, "render_s": stats.render_s, "encode_s": stats.encode_s,
                         "render_fps": stats.render_fps}}
    atomic_write_json(out / "timings.json", timing)
    print("stage wall times: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.stages.items())
          + f"; total {timing['total_s']:.1f} s; rendering {stats.render_fps:.1f} frames/s")
    if failed:
        print(f"{len(failed)} run(s) crashed: {', '.join(r.spec.id for r in failed)} (see {report})")
    print(f"report: {report}")
    return len(failed)
