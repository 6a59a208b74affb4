"""Videos stage: decode states with a trained model and render them as labelled side-by-side mp4s.

Per task and objective, from one run's final checkpoint and the complex skill's longest held-out (test split)
demonstration (the first of equals): demonstration | generated (decoder mean rollout from the demo's
first state under the demo's own encoding, as ``generation_mse`` measures it) | zero-shot composition (the same
rollout under the sum of the subskill embeddings, as ``composition_mse``). Plus a latent interpolation between
the first two subskills' embeddings, z_w = (1 - w) z_a + w z_b, decoded from the same first state. States become
qpos through :class:`mjhumanoid.state_pose.StatePose` (heading and root xy integrated from the velocities).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mjhumanoid.render import FPS, HumanoidRenderer, grid, side_by_side, write_video
from mjhumanoid.state_pose import StatePose
from svae_torchrl import keys
from svae_torchrl.checkpoint import load_checkpoint
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.evaluate import EvalSet, encode, generate, skill_embedding
from svae_torchrl.cvae.training import load_trained, skill_split
from svae_torchrl.safe_files import atomic_write_json, read_json, sha256_of

__all__ = ["Decoded", "decode", "RenderStats", "render_decoded", "render_policy_videos"]


@dataclass(frozen=True)
class Decoded:
    """States [T, D] of one demonstration and of what the model generates from its first state."""

    task: str
    subskills: tuple[str, ...]
    demo: np.ndarray
    generated: np.ndarray
    composed: np.ndarray
    interpolation: tuple[np.ndarray, ...]
    weights: tuple[float, ...]


@dataclass
class RenderStats:
    """Frames rendered and the seconds spent rendering (without encoding) and encoding."""

    frames: int = 0
    render_s: float = 0.0
    encode_s: float = 0.0

    @property
    def render_fps(self) -> float:
        return self.frames / self.render_s if self.render_s else 0.0


@torch.no_grad()
def decode(checkpoint: Path, demos: Path, steps: int, points: int) -> Decoded:
    """Demonstration, generation, zero-shot composition and interpolation states of one trained run."""
    config = TrainConfig.from_dict(load_checkpoint(checkpoint)["config"])
    config = dataclasses.replace(config, data=str(demos))
    windows = (config.complex_window, *[config.subskill_window] * len(config.subskills))
    splits = {s: skill_split(config, s, i, w) for i, (s, w) in enumerate(zip(config.skills(), windows))}
    complex_episodes = splits[config.complex_skill].test  # held-out demos only
    demo = max(complex_episodes, key=lambda e: e.batch_size[0])[:steps]  # the longest (the first of equals)
    loss, _ = load_trained(checkpoint, demo[keys.STATE].shape[-1], demo[keys.ACTION].shape[-1])
    eval_set = EvalSet.from_episodes(complex_episodes, [splits[s].test for s in config.subskills],
                                     complex_window=config.complex_window, subskill_window=config.subskill_window,
                                     max_windows=config.eval_windows)
    subskill_z = [skill_embedding(loss, w) for w in eval_set.subskills]
    own_z = encode(loss, demo[: config.complex_window].unsqueeze(0))[0]
    weights = np.linspace(0.0, 1.0, points) if len(subskill_z) >= 2 else np.empty(0)
    z = torch.stack([own_z, torch.stack(subskill_z).sum(0),
                     *[(1 - float(w)) * subskill_z[0] + float(w) * subskill_z[1] for w in weights]])
    first = demo[keys.STATE][:1].expand(len(z), -1)
    states = generate(loss, first, z, len(demo) - 1).numpy()
    return Decoded(config.complex_skill, config.subskills, demo[keys.STATE].numpy(), states[0], states[1],
                   tuple(states[2:]), tuple(float(w) for w in weights))


def _render(renderer: HumanoidRenderer, pose: StatePose, sequences: list[np.ndarray], stats: RenderStats
            ) -> list[np.ndarray]:
    start = time.perf_counter()
    frames = [renderer.render(pose.trajectory(s.astype(np.float64), 1.0 / FPS), progress=False) for s in sequences]
    stats.render_s += time.perf_counter() - start
    stats.frames += sum(len(f) for f in frames)
    return frames


def _write(path: Path, frames: np.ndarray, stats: RenderStats, fps: float = FPS) -> Path:
    start = time.perf_counter()
    path = write_video(path, frames, fps)
    stats.encode_s += time.perf_counter() - start
    return path


def render_decoded(decoded: Decoded, comparison: Path, interpolation: Path | None, *, label: str,
                   size: tuple[int, int], stats: RenderStats) -> tuple[Path, Path | None]:
    """Write the three-panel comparison (and, if a path is given, the interpolation at half the panel size)."""
    width, height = size
    with HumanoidRenderer(width, height) as renderer:
        pose = StatePose(renderer.model)
        frames = _render(renderer, pose, [decoded.demo, decoded.generated, decoded.composed], stats)
        labels = ["demonstration", f"generated ({label})", "zero-shot " + " + ".join(decoded.subskills)]
        comparison = _write(comparison, side_by_side(frames, labels), stats)
    if interpolation is None or not decoded.interpolation:
        return comparison, None
    with HumanoidRenderer(max(16, width // 2), max(16, height // 2)) as renderer:
        frames = _render(renderer, StatePose(renderer.model), list(decoded.interpolation), stats)
        a, b = decoded.subskills[:2]
        labels = [a if w == 0 else b if w == 1 else f"w={w:.2f}" for w in decoded.weights]
        interpolation = _write(interpolation, grid(frames, labels, columns=min(len(frames), 5)), stats)
    return comparison, interpolation


POLICY_VIDEO_STRIDE = 2  # the policy video shows every 2nd control step, at 15 frames/s: real time, half the cost
#: Panels of the policy video, in order: the poses the closed-loop stage keeps of the first start.
POLICY_PANELS = {"expert": "expert", "own_z": "own z (policy fitted on the task)",
                 "composed": "composed z (policy fitted on the training skills)"}


def _strided(qpos: np.ndarray) -> np.ndarray:
    """Every ``POLICY_VIDEO_STRIDE``-th pose, the last one kept (where the run fell or ended)."""
    keep = list(range(0, len(qpos), POLICY_VIDEO_STRIDE))
    return qpos[keep + ([len(qpos) - 1] if keep[-1] != len(qpos) - 1 else [])]


def render_policy_videos(folder: Path, records: dict[str, dict], videos: Path, size: tuple[int, int],
                         stats: RenderStats) -> tuple[dict[str, Path], list[str]]:
    """Per closed-loop record (``folder/<task>_seed<k>.json``), the physics rollouts of its first start side by
    side (expert | own z | composed z, each until it falls or reaches the horizon) as ``videos/<task>_policy_seed
    <k>.mp4``; reused while its poses file is unchanged. Returns {caption: path} and notes."""
    out, notes = {}, []
    manifest_path = videos / "manifest.json"
    manifest = read_json(manifest_path) if manifest_path.is_file() else {}
    for stem, record in records.items():
        poses = folder / f"{stem}_qpos.npz"
        if not poses.is_file():
            notes.append(f"No policy video of {stem}: {poses.name} is missing")
            continue
        key, name = sha256_of(poses.read_bytes()), f"{record['task']}_policy_seed{record['seed']}"
        entry = manifest.get(name, {})
        path = videos / entry["files"][0] if entry.get("files") else None
        if entry.get("key") != key or path is None or not path.is_file():
            with np.load(poses) as arrays:
                traced = {k: _strided(arrays[k]) for k in POLICY_PANELS if k in arrays.files}
            if not traced:
                notes.append(f"No policy video of {stem}: no poses were kept")
                continue
            width, height = size
            with HumanoidRenderer(width, height) as renderer:
                start = time.perf_counter()
                frames = [renderer.render(q, progress=False) for q in traced.values()]
                stats.render_s += time.perf_counter() - start
                stats.frames += sum(len(f) for f in frames)
            videos.mkdir(parents=True, exist_ok=True)
            path = _write(videos / f"{name}.mp4", side_by_side(frames, [POLICY_PANELS[k] for k in traced]), stats,
                          FPS / POLICY_VIDEO_STRIDE)
            manifest[name] = {"key": key, "files": [path.name]}
            atomic_write_json(manifest_path, manifest)
        out[f"{record['task']}: the policy decoder acting in physics, first held-out start (expert | own z | "
            f"composed z; {record['video_objective']}, seed {record['seed']})"] = path
    return out, notes
