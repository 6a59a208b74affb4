"""Closed-loop evaluation: the CVAE's policy decoder pi(a | s, z) acting in mjhumanoid physics (issue 35).

How the field judges a skill space (NPMP/MoCapAct, PHC, PULSE, MaskedMimic): the policy's mean action (clipped to
DeepMimic's action bounds), no root assist, from ``starts`` reference-state-initialised starts of one skill, each
run lasting ``seconds`` or, for a clip that does not loop (kick), until the clip's end if that comes first, and
ending early on the env's fall contact (or a physics divergence). The skill's shipped expert
(:func:`svae_torchrl.reproduce.presets.default_expert`; the tracker without its root assist where the presets would
hold it up with one) runs from the same starts.

Starts: env seeds of their own stream (:func:`closed_loop_seeds`), those of the dataset's episodes of the skill
(which the run trained and selected on) left out; the training run itself draws no env seeds (its in-training
physics check starts without RSI at a demo's first phase).

Latent sources (z is set again every ``window`` control steps, ``window`` the run's window for the skill):

- ``own_z`` (tracking): the posterior mean of the held-out (test split) demo window whose first state's clip phase
  is nearest the env's current phase (every window of every test episode, at every start step, is a candidate).
- ``mean_z``: the skill's mean posterior mean over its training-split windows.
- ``composed``: the sum of the mean z of the skill's subskills (the run's subskills for its complex skill, else the
  catalogue's), each over its training-split windows.
- ``wrong_set``: the same sum over the run's ``control_subskills``.

A source that cannot be formed (no subskills, no control set, a skill missing from the dataset, no test window) is
left out with a note. Per source and for the expert: ``success`` (fraction of starts up to their horizon),
``time_up`` (mean s) and ``time_up_min``, ``reward`` (mean per-step imitation reward while up, averaged over
starts), ``reward_ratio`` (to the expert's), ``pose_error_cm`` and ``pose_error_deg`` (:class:`PoseError`, averaged
over the steps while up, then over starts). Splits are the run's (:class:`~svae_torchrl.cvae.batches.SkillSplit`,
its ``split_seed``), for any skill of the dataset.

    python -m svae_torchrl.reproduce.closed_loop runs/nvmi --data runs/demos --skill spinkick --json cl.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor
from tqdm import tqdm

from mjhumanoid import quaternion
from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts.acting import batched_expert
from mjhumanoid.physics import ACTION_SIZE, STATE_SIZE, Physics
from mjhumanoid.tasks import ACTION_MAX, ACTION_MIN
from mjhumanoid.vector import VectorImitation, horizon_seconds
from svae_torchrl import keys
from svae_torchrl.arg_types import int_in, non_negative_int, one_of, positive_float_at_most, strict_bool
from svae_torchrl.checkpoint import check_finite, load_checkpoint
from svae_torchrl.cvae.batches import SkillSplit, episode_windows
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.evaluate import PHASE, encode, skill_embedding
from svae_torchrl.cvae.objectives import CVAELoss
from svae_torchrl.cvae.run_folder import CHECKPOINT, SELECTED, dataset_fingerprint
from svae_torchrl.cvae.training import build_loss, skill_split
from svae_torchrl.reproduce.presets import default_expert, parse_expert
from svae_torchrl.rl.data import read_card
from svae_torchrl.rl.envs import episode_seed
from svae_torchrl.safe_files import atomic_write_text

__all__ = ["CLOSED_LOOP_STREAM", "SOURCES", "Latents", "PolicyActor", "PoseError", "closed_loop_record",
           "closed_loop_seeds", "composed_latent", "demo_seeds", "evaluate_closed_loop", "expert_labeller",
           "load_run", "phase_latents", "recorded_fingerprint", "run_split", "skill_window", "start_limits"]

CLOSED_LOOP_STREAM = 35  # seed stream of the starts (issue 35); collection seeds episodes from (seed, skill, id)
SOURCES = ("own_z", "mean_z", "composed", "wrong_set")
RUN_CONFIG = "config.json"  # the reproduction's record of a run (svae_torchrl/reproduce/runs.py)
MAX_STARTS, MAX_SECONDS = 1000, 60.0  # the command line's ceilings
Actor = Callable[[VectorImitation, int], np.ndarray]  # (envs, control step) -> actions (N, 36)


class PoseError:
    """Pose error of a MuJoCo ``qpos`` of the humanoid against a reference ``qpos`` (e.g. the clip's at the same
    time): the mean over the 15 links of the distance between their frames' origins in the world (cm; the root's
    drift counts), and the mean over the 12 actuated joints of their local rotation angle difference (degrees;
    spherical: the angle of the relative rotation, revolute: the angle difference)."""

    def __init__(self, physics: Physics) -> None:
        model, layout = physics.model.ptr, physics.layout
        self._model, self._scratch = model, mujoco.MjData(model)
        self._bodies = layout.body_id
        self._ball = np.stack([layout.qpos_index(int(i)) for i in layout.of_kind("ball")])  # [8, 4]
        self._hinge = np.array([layout.qpos_adr[i] for i in layout.of_kind("hinge")])  # [4]

    def link_positions(self, qpos: np.ndarray) -> np.ndarray:
        """(15, 3) world positions of the links' frames for ``qpos`` (forward kinematics on a scratch copy)."""
        self._scratch.qpos[:] = qpos
        mujoco.mj_kinematics(self._model, self._scratch)
        return self._scratch.xpos[self._bodies].copy()

    def __call__(self, qpos: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
        """(position error in cm, rotation error in degrees)."""
        distance = np.linalg.norm(self.link_positions(qpos) - self.link_positions(reference), axis=-1)
        relative = quaternion.mul(quaternion.conj(reference[self._ball]), qpos[self._ball])  # exact for equal ones
        ball = 2.0 * np.arctan2(np.linalg.norm(relative[:, 1:], axis=-1), np.abs(relative[:, 0]))
        angles = np.concatenate([ball, np.abs(qpos[self._hinge] - reference[self._hinge])])
        return 100.0 * float(distance.mean()), float(np.degrees(angles.mean()))


@dataclass(frozen=True)
class Outcome:
    """Per start: control steps taken, whether it fell, and its per-step means while up."""

    steps: np.ndarray
    fell: np.ndarray
    reward: np.ndarray
    pose_cm: np.ndarray
    pose_deg: np.ndarray

    def summary(self, control_timestep: float, horizons: np.ndarray) -> dict[str, float]:
        up = np.minimum(self.steps * control_timestep, horizons)
        return {"success": float(np.mean(~self.fell)), "time_up": float(up.mean()), "time_up_min": float(up.min()),
                "reward": float(self.reward.mean()), "pose_error_cm": float(self.pose_cm.mean()),
                "pose_error_deg": float(self.pose_deg.mean())}


def closed_loop_seeds(skill: str, count: int, seed: int = 0, exclude: Sequence[int] = (),
                      stream: int = CLOSED_LOOP_STREAM) -> list[int]:
    """``count`` env seeds from ``SeedSequence([seed, crc32(skill)], spawn_key=(stream,))`` (a spawn key, so no
    collection seed ``SeedSequence([seed, crc32(skill), episode])`` shares its stream), skipping ``exclude`` (the
    dataset's episode seeds of the skill)."""
    excluded = set(exclude)
    state = np.random.SeedSequence([seed, zlib.crc32(skill.encode())], spawn_key=(stream,))
    drawn = state.generate_state(count + len(excluded)).tolist()
    return [int(s) for s in drawn if s not in excluded][:count]


def demo_seeds(card: dict, skill: str) -> list[int]:
    """The env seeds of the dataset's episodes of ``skill`` (:func:`svae_torchrl.rl.envs.episode_seed`)."""
    entry = card["skills"][skill]
    return [episode_seed(entry["seed"], skill, e) for e in range(int(entry["episodes"]))]


def load_run(run: str | Path) -> tuple[CVAELoss, TrainConfig, Path]:
    """A run's model (selected weights where the folder has them, else its last checkpoint; or the checkpoint
    file given), in eval mode, its config (from the checkpoint, else the folder's ``config.json``) and the
    weights file read."""
    run = Path(run)
    folder = run if run.is_dir() else run.parent
    if run.is_dir():
        weights = next((run / n for n in (SELECTED, CHECKPOINT) if (run / n).is_file()), None)
        if weights is None:
            raise FileNotFoundError(f"{run} holds neither {SELECTED} nor {CHECKPOINT}: not a training run folder")
    elif run.is_file():
        weights = run
    else:
        raise FileNotFoundError(f"{run} is missing; pass a training run folder or one of its checkpoint files")
    state = load_checkpoint(weights)
    config = _run_config(state, weights, folder)
    check_finite(state["model"], str(weights))
    loss = build_loss(config, STATE_SIZE, ACTION_SIZE)
    try:
        loss.load_state_dict(state["model"])
    except RuntimeError as err:
        raise ValueError(f"{weights} is not a model of DeepMimic's {STATE_SIZE}-D states and {ACTION_SIZE}-D "
                         f"actions as its config builds it ({str(err).splitlines()[0]})") from None
    return loss.eval(), config, weights


def _run_config(state: dict, weights: Path, folder: Path) -> TrainConfig:
    """The config saved with ``weights``, else with the run's checkpoint, else its ``config.json``."""
    if "config" in state:
        return TrainConfig.from_dict(state["config"])
    if weights.name != CHECKPOINT and (folder / CHECKPOINT).is_file():
        return TrainConfig.from_dict(load_checkpoint(folder / CHECKPOINT)["config"])
    if (folder / RUN_CONFIG).is_file():
        return TrainConfig.from_args(["--config", str(folder / RUN_CONFIG)])
    raise FileNotFoundError(f"{weights} carries no config and {folder} has no {CHECKPOINT} or {RUN_CONFIG}")


def _windows(episodes: Sequence[TensorDictBase], window: int, *, every_start: bool) -> TensorDictBase | None:
    """Windows [N, window] of ``episodes``: at every start step, or non-overlapping; None when none fits."""
    cut = [e[i:i + window] for e in episodes for i in range(e.batch_size[0] - window + 1)] if every_start \
        else [w for e in episodes for w in episode_windows(e, window)]
    return torch.stack(cut) if cut else None


class Latents:
    """Where z comes from: ``latents(phases)`` gives [N, L] for the envs' current clip phases [N]."""

    def __init__(self, z: Tensor, phase: np.ndarray | None = None, loops: bool = True) -> None:
        self.z, self.phase, self.loops = z, phase, loops

    def __call__(self, phases: np.ndarray) -> Tensor:
        if self.phase is None:  # one z for every env
            return self.z.expand(len(phases), -1)
        distance = np.abs(phases[:, None] - self.phase[None])
        if self.loops:
            distance = np.minimum(distance, 1.0 - distance)
        return self.z[torch.from_numpy(distance.argmin(1))]


def phase_latents(loss: CVAELoss, episodes: Sequence[TensorDictBase], window: int, loops: bool) -> Latents | None:
    """Tracking latents: the posterior means of ``episodes``' windows at every start step, looked up by the clip
    phase of their first state (None when no window fits)."""
    windows = _windows(episodes, window, every_start=True)
    return None if windows is None else Latents(encode(loss, windows), windows.get(keys.STATE)[:, 0, PHASE].numpy(),
                                                loops)


def skill_window(config: TrainConfig, skill: str) -> int:
    """The run's window for ``skill``: ``complex_window`` for its complex skill, else ``subskill_window``."""
    return config.complex_window if skill == config.complex_skill else config.subskill_window


def run_split(config: TrainConfig, skill: str, window: int) -> SkillSplit:
    """``skill``'s episodes split as the run split them (its ``split_seed``; any skill of its dataset)."""
    skills = config.skills()  # the id matters only without --data
    return skill_split(config, skill, skills.index(skill) if skill in skills else len(skills), window)


class _Sources:
    """Builds each latent source of one run and skill from the dataset's splits (the run's split_seed)."""

    def __init__(self, loss: CVAELoss, config: TrainConfig, card: dict, skill: str, loops: bool) -> None:
        self.loss, self.config, self.card, self.skill, self.loops = loss, config, card, skill, loops
        self.window = skill_window(config, skill)
        self.notes: list[str] = []
        self._splits: dict[tuple[str, int], SkillSplit] = {}

    def build(self, name: str) -> Latents | None:
        """Source ``name``'s latents, or None with a note saying why it cannot be formed."""
        return getattr(self, f"_{name}")()

    def _note(self, note: str) -> None:
        self.notes.append(note)

    def _split(self, skill: str, window: int) -> SkillSplit:
        if (skill, window) not in self._splits:
            self._splits[skill, window] = run_split(self.config, skill, window)
        return self._splits[skill, window]

    def _mean(self, skill: str, window: int) -> Tensor | None:
        windows = _windows(self._split(skill, window).train, window, every_start=False)
        return None if windows is None else skill_embedding(self.loss, windows)

    def _summed(self, skills: Sequence[str], what: str) -> Latents | None:
        missing = [s for s in skills if s not in self.card["skills"]]
        if missing:
            return self._note(f"{what}: the dataset has no demonstrations of {', '.join(missing)}")
        means = [self._mean(s, self.config.subskill_window) for s in skills]
        if any(z is None for z in means):
            return self._note(f"{what}: a skill of {', '.join(skills)} has no training window")
        return Latents(torch.stack(means).sum(0))

    def _own_z(self) -> Latents | None:
        split = self._split(self.skill, self.window)
        latents = phase_latents(self.loss, split.test, self.window, self.loops)
        if latents is None:
            return self._note(f"own_z: no test episode of {self.skill} holds a {self.window}-step window")
        if not split.held_out:
            self._note(f"own_z: {self.skill} has fewer than 3 episodes, so its test split is not held out")
        return latents

    def _mean_z(self) -> Latents | None:
        z = self._mean(self.skill, self.window)
        return self._note(f"mean_z: no training window of {self.skill}") if z is None else Latents(z)

    def _composed(self) -> Latents | None:
        subskills = self.config.subskills if self.skill == self.config.complex_skill \
            else load_catalogue()[self.skill].subskills
        if not subskills:
            return self._note(f"composed: {self.skill} has no subskills in the catalogue")
        return self._summed(subskills, "composed")

    def _wrong_set(self) -> Latents | None:
        if not self.config.control_subskills:
            return self._note("wrong_set: the run has no control_subskills")
        return self._summed(self.config.control_subskills, "wrong_set")


def composed_latent(loss: CVAELoss, config: TrainConfig, card: dict, skill: str) -> Tensor:
    """The ``composed`` source's z of ``skill`` ([L]: the sum of its subskills' mean training-split posterior
    means); ValueError saying why where it cannot be formed."""
    builder = _Sources(loss, config, card, skill, loops=True)
    latents = builder.build("composed")
    if latents is None:
        raise ValueError("; ".join(builder.notes))
    return latents.z


class PolicyActor:
    """pi's mean action under z from ``latents``, set again every ``window`` control steps (``z`` holds the current
    one, [N, L]), clipped to the action bounds."""

    def __init__(self, loss: CVAELoss, latents: Latents, window: int) -> None:
        self.policy, self.latents, self.window = loss.policy_network.module, latents, window
        self.z: Tensor | None = None

    @torch.no_grad()
    def __call__(self, envs: VectorImitation, step: int) -> np.ndarray:
        if step % self.window == 0:
            self.z = self.latents(envs.state[:, PHASE])
        loc, _ = self.policy(torch.as_tensor(envs.state, dtype=torch.float32), self.z)
        return np.clip(loc.double().numpy(), ACTION_MIN, ACTION_MAX)


Labeller = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (states [N, 197], clip times [N]) -> actions [N, 36]


def expert_labeller(skill: str) -> tuple[str, Labeller]:
    """The skill's shipped expert (its name, labelled when the presets hold it up with the root assist, which it
    runs without here) and its action at given states and clip times (the tracker reads the clip time)."""
    name, assisted = parse_expert(default_expert(skill))
    expert = batched_expert(name, skill)

    @torch.no_grad()
    def label(states: np.ndarray, clip_times: np.ndarray) -> np.ndarray:
        inputs = {"state": torch.as_tensor(states, dtype=torch.float32),
                  "clip_time": torch.as_tensor(clip_times, dtype=torch.float64).unsqueeze(-1)}
        out = expert.policy(*(inputs[k] for k in expert.reads))
        return np.asarray(out.numpy() if isinstance(out, Tensor) else out, dtype=np.float64)

    return (f"{name} (without its root assist)" if assisted else name), label


def expert_actor(skill: str) -> tuple[str, Actor]:
    """The skill's shipped expert (its name, and it as an actor), with no root assist."""
    name, label = expert_labeller(skill)
    return name, lambda envs, step: label(envs.state, envs.clip_time)


def start_limits(envs: VectorImitation, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Per env of a fresh reset, its horizon in seconds (:func:`horizon_seconds`) and in control steps."""
    clip, dt = envs.envs[0].task.clip, envs.envs[0].control_timestep()
    horizons = np.array([horizon_seconds(clip, t, seconds) for t in envs.start_time])
    return horizons, np.ceil(horizons / dt - 1e-9).astype(np.int64)


@torch.no_grad()
def run_starts(envs: VectorImitation, seeds: Sequence[int], limits: np.ndarray, act: Actor, pose: PoseError,
               bar: tqdm, trace: list[np.ndarray] | None = None) -> Outcome:
    """Run ``act`` from the starts of ``seeds`` until each falls or takes its ``limits`` control steps; ``trace``
    gets the first start's ``qpos`` at every step while it runs (its first pose included), for a video."""
    envs.reset(seeds=seeds)
    clip, n = envs.envs[0].task.clip, envs.num_envs
    running, fell = np.ones(n, bool), np.zeros(n, bool)
    steps, sums = np.zeros(n, np.int64), np.zeros((3, n))  # reward, cm, degrees
    actions = np.zeros((n, ACTION_SIZE))
    if trace is not None:
        trace.append(envs.envs[0].physics.data.qpos.copy())
    for step in range(int(limits.max())):
        out = act(envs, step)
        actions[running] = out[running]  # a finished run holds its last action while the others go on
        envs.step(actions)
        for i in np.flatnonzero(running):
            reference = clip.reference(envs.clip_time[i])[0]
            sums[:, i] += (envs.reward[i], *pose(envs.envs[i].physics.data.qpos, reference))
        if trace is not None and running[0]:
            trace.append(envs.envs[0].physics.data.qpos.copy())
        steps += running
        ended = running & ((steps >= limits) | envs.terminated)
        fell |= ended & (steps < limits)  # at the horizon the time limit takes precedence, as in dm_control
        running &= ~ended
        bar.update(1)
        if not running.any():
            bar.update(int(limits.max()) - step - 1)  # the steps the longest run would have taken
            break
    return Outcome(steps, fell, *(sums / np.maximum(steps, 1)))


def _dataset_card(data_dir: Path, skill: str) -> dict:
    if not data_dir.is_dir():
        raise FileNotFoundError(f"--data {data_dir} is {'a file' if data_dir.exists() else 'missing'}; pass a "
                                "dataset folder written by svae-collect")
    card = read_card(data_dir)
    if skill not in card["skills"]:
        raise ValueError(f"--data {data_dir} has no demonstrations of {skill} (it holds "
                         f"{', '.join(sorted(card['skills'])) or 'none'})")
    return card


def recorded_fingerprint(weights: Path) -> str | None:
    """The dataset fingerprint recorded with ``weights`` (in the file itself, else in the run's checkpoint beside
    it), or None."""
    recorded = load_checkpoint(weights).get("data_fingerprint")
    checkpoint = weights.parent / CHECKPOINT
    if recorded is None and weights.name != CHECKPOINT and checkpoint.is_file():
        recorded = load_checkpoint(checkpoint).get("data_fingerprint")
    return recorded


def data_notes(weights: Path, data_dir: Path, config: TrainConfig) -> list[str]:
    """What to say when ``data_dir`` may not be the dataset the run was trained on (the fingerprint its checkpoint
    records), so that its test split need not be held out from the run."""
    recorded = recorded_fingerprint(weights)
    if recorded is None:
        return [f"the run's dataset is not recorded (no {CHECKPOINT} beside {weights.name}): its splits are "
                "assumed to be --data's"]
    if recorded != dataset_fingerprint(data_dir, config.skills()):
        return ["--data is not the dataset the run was trained on (its checksums differ): the splits are not "
                "held out from the run"]
    return []


def evaluate_closed_loop(run: str | Path, data_dir: str | Path, skill: str, *, starts: int = 20,
                         seconds: float = 4.0, seed: int = 0, sources: Sequence[str] = SOURCES,
                         zfree_bc: str | Path | None = None, progress: bool = False) -> dict:
    """The closed-loop record of ``run`` (a run folder or checkpoint) on ``skill``: :func:`closed_loop_record` of
    the loaded run (and ``zfree_bc``, a z-free policy's checkpoint written by ``svae-dagger --zfree``)."""
    card = _dataset_card(Path(data_dir), skill)
    loss, config, weights = load_run(run)
    notes = data_notes(weights, Path(data_dir), config)
    baseline = load_run(zfree_bc)[0] if zfree_bc is not None else None
    record = closed_loop_record(loss, config, data_dir, skill, starts=starts, seconds=seconds, seed=seed,
                                sources=sources, zfree_bc=baseline, card=card, progress=progress)
    return {**record, "run": str(weights), "notes": notes + record["notes"]}


def closed_loop_record(loss: CVAELoss, config: TrainConfig, data_dir: str | Path, skill: str, *, starts: int = 20,
                       seconds: float = 4.0, seed: int = 0, sources: Sequence[str] = SOURCES,
                       zfree_bc: CVAELoss | None = None, card: dict | None = None,
                       traces: dict[str, list[np.ndarray]] | None = None, expert: dict | None = None,
                       progress: bool = False) -> dict:
    """The closed-loop record of the model ``loss`` (config ``config``, trained on ``data_dir``) on ``skill`` (see
    the module doc): ``{"skill", "starts", "horizon_s", "seeds", "start_times", "window", "expert": {...},
    "sources": {name: {...}}, "zfree_bc": {...} (with a z-free model), "notes"}``. ``traces`` gets, per source
    and for ``"expert"``, the first start's qpos at every step (:func:`run_starts`). ``expert``: the expert's entry
    of an earlier record of the same skill, starts, seconds and seed, reused instead of running it again."""
    if not (1 <= starts and math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"need starts >= 1 and a finite seconds > 0, got {starts} and {seconds}")
    if unknown := [s for s in sources if s not in SOURCES]:
        raise ValueError(f"unknown latent sources {unknown}; choose from {', '.join(SOURCES)}")
    if skill not in load_catalogue():
        raise ValueError(f"unknown skill {skill!r}; choose from {', '.join(load_catalogue())}")
    card = card if card is not None else _dataset_card(Path(data_dir), skill)
    config = dataclasses.replace(config, data=str(data_dir))
    seeds = closed_loop_seeds(skill, starts, seed, demo_seeds(card, skill))
    envs = VectorImitation(load_catalogue()[skill].clip, starts, seeds=seeds, time_limit=math.inf,
                           task_kwargs={"rsi": True})
    clip, dt = envs.envs[0].task.clip, envs.envs[0].control_timestep()
    horizons, limits = start_limits(envs, seconds)
    builder = _Sources(loss, config, card, skill, clip.loop == "wrap")
    latents = {name: z for name in sources if (z := builder.build(name)) is not None}
    pose = PoseError(envs.envs[0].physics)
    runs = (expert is None) + len(latents) + (zfree_bc is not None)
    with tqdm(total=int(limits.max()) * runs, desc=f"closed loop {skill}", unit="step", disable=not progress) as bar:
        def trace(name: str) -> list[np.ndarray] | None:
            return None if traces is None else traces.setdefault(name, [])

        if expert is None:
            name, actor = expert_actor(skill)
            expert = {"name": name, **run_starts(envs, seeds, limits, actor, pose, bar, trace("expert"))
                      .summary(dt, horizons)}
        results = {name: run_starts(envs, seeds, limits, PolicyActor(loss, z, builder.window), pose, bar,
                                    trace(name)).summary(dt, horizons) for name, z in latents.items()}
        zero = Latents(torch.zeros(zfree_bc.policy_network.module.latent_dim)) if zfree_bc is not None else None
        baseline = {} if zfree_bc is None else {"zfree_bc": run_starts(
            envs, seeds, limits, PolicyActor(zfree_bc, zero, builder.window), pose, bar).summary(dt, horizons)}
    for summary in (*results.values(), *baseline.values()):
        summary["reward_ratio"] = summary["reward"] / expert["reward"] if expert["reward"] else None
    return {"skill": skill, "starts": starts, "horizon_s": float(seconds), "seeds": seeds,
            "start_times": envs.start_time.tolist(), "window": builder.window,
            "expert": expert, "sources": results, **baseline,
            "notes": builder.notes}


def table(result: dict) -> str:
    """The record as a markdown table, one row per source and the expert's last."""
    head = "| source | success | time up mean / min (s) | reward | reward / expert's | pose error (cm) | (deg) |"
    rows = [head, "|---|---|---|---|---|---|---|"]
    baseline = [("zfree_bc", result["zfree_bc"])] if "zfree_bc" in result else []
    named = [*result["sources"].items(), *baseline, (f"expert: {result['expert']['name']}", result["expert"])]
    for name, s in named:
        ratio = "-" if s.get("reward_ratio") is None else f"{s['reward_ratio']:.3f}"
        rows.append(f"| {name} | {s['success']:.2f} | {s['time_up']:.2f} / {s['time_up_min']:.2f} | "
                    f"{s['reward']:.3f} | {ratio} | {s['pose_error_cm']:.1f} | {s['pose_error_deg']:.1f} |")
    return "\n".join(rows + [f"note: {note}" for note in result["notes"]])


def main(argv: list[str] | None = None) -> None:
    """The command line: a usage error exits 2; a path, run or dataset that cannot be read exits 1 with the reason
    on one line; else print the table (and write ``--json``)."""
    parser = argparse.ArgumentParser(prog="svae-closed-loop", description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help=f"a training run folder ({SELECTED} or {CHECKPOINT}) or checkpoint")
    parser.add_argument("--data", type=Path, required=True, help="the dataset written by svae-collect")
    parser.add_argument("--skill", type=one_of(load_catalogue(), "skill"), required=True, help="a catalogue skill")
    parser.add_argument("--starts", type=int_in(1, MAX_STARTS), default=20, help="RSI starts (>= 20 to report)")
    parser.add_argument("--seconds", type=positive_float_at_most(MAX_SECONDS), default=4.0, help="horizon (s)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seeds the starts' stream")
    parser.add_argument("--sources", nargs="+", type=one_of(SOURCES, "latent source"), default=list(SOURCES),
                        help=f"latent sources (default: all of {', '.join(SOURCES)})")
    parser.add_argument("--zfree_bc", type=Path, default=None,
                        help="a z-free policy's checkpoint (svae-dagger --zfree true) to run from the same starts")
    parser.add_argument("--json", type=Path, default=None, help="write the record here")
    parser.add_argument("--progress", type=strict_bool, default=True, help="a progress bar (true/false)")
    args = parser.parse_args(argv)
    if args.json is not None and (args.json.is_dir() or not args.json.parent.is_dir()):
        parser.error(f"--json {args.json}: pass a file path in an existing folder")
    try:
        result = evaluate_closed_loop(args.run, args.data, args.skill, starts=args.starts, seconds=args.seconds,
                                      seed=args.seed, sources=args.sources, zfree_bc=args.zfree_bc,
                                      progress=args.progress)
    except (OSError, ValueError) as err:  # a ConfigError or CorruptFileError is a ValueError
        sys.exit(f"svae-closed-loop: {err}")
    print(table(result))
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
