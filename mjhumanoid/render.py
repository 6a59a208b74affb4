"""Offscreen videos of the humanoid: qpos sequences -> labelled side-by-side panels -> an mp4 browsers play.

As a command, a video of an expert playing a task (``--help`` lists the options)::

    python -m mjhumanoid.render backflip --expert deepmimic --out backflip.mp4 --seconds 5

Rendering is MuJoCo's own (``MUJOCO_GL=osmesa`` on a machine without a display). The camera tracks the root
horizontally at a fixed look-at height, so the floor stays still and a flip stays in view. Videos are written
with OpenCV as VP9 in mp4, which Chromium and Firefox decode (OpenCV's default mp4v does not play in browsers);
when this OpenCV build cannot encode VP9, VP8 in webm is the fallback, and nothing else is written.
"""

from __future__ import annotations

import argparse
import functools
import os
import tempfile
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import mujoco
import numpy as np
from tqdm import tqdm

from mjhumanoid.physics import SCENE_XML

__all__ = [
    "TrackingCamera",
    "HumanoidRenderer",
    "label_frames",
    "side_by_side",
    "grid",
    "video_format",
    "write_video",
    "render_comparison",
    "render_interpolation",
    "play_expert",
]

FPS = 30  # control rate of the environment: one frame per state
DEFAULT_WIDTH, DEFAULT_HEIGHT = 480, 360  # pixels per panel
LONG_RENDER = 300  # frames; progress bars by default from here on
#: Ceilings of a render: a panel's side (pixels), a video's length (s), and the frames it holds in memory (bytes:
#: 8 GiB; a 30000 x 30000 panel alone would be 2.7 GB a frame, and its offscreen buffers 13 GiB).
MAX_SIDE, MAX_SECONDS, MAX_FRAME_BYTES = 4096, 3600.0, 8 << 30
#: Browser-playable (fourcc, suffix) pairs, best first.
_BROWSER_FORMATS = (("vp09", ".mp4"), ("VP80", ".webm"))
_SHADOW_SIZE = 2048  # shadow map texels: the scene's 4096 costs frame rate, little gain: docs/code-notes.md#render
#: Encoder settings per fourcc: VP9 at constant quality 32 (of 0-63) encodes faster and smaller than OpenCV's
#: default bitrate, at a quality that suits these scenes (measured: docs/code-notes.md#render).
_WRITER_PARAMS = {"vp09": [cv2.VIDEOWRITER_PROP_CRF, 32], "VP80": []}


@dataclass(frozen=True)
class TrackingCamera:
    """A free camera that looks at the root's (x, y) at ``height`` metres, from ``distance`` m away."""

    distance: float = 3.5
    azimuth: float = 90.0  # degrees; 90 looks along +y, so a character walking along +x crosses the view
    elevation: float = -12.0  # degrees; negative looks down
    height: float = 0.9  # look-at height (m), about the standing root's


class HumanoidRenderer:
    """Renders humanoid3d qpos with a tracking camera; close it (or use ``with``) to free the GL context.

    A renderer left open is closed at interpreter exit, before the GL library unloads, so no traceback is
    printed either way.
    """

    def __init__(
        self, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, *, camera: TrackingCamera | None = None
    ) -> None:
        if not (16 <= width <= MAX_SIDE and 16 <= height <= MAX_SIDE):
            raise ValueError(f"frame size must be 16 x 16 to {MAX_SIDE} x {MAX_SIDE} pixels, got {width} x {height}")
        self.model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
        if width > self.model.vis.global_.offwidth or height > self.model.vis.global_.offheight:
            self.model.vis.global_.offwidth = max(width, self.model.vis.global_.offwidth)
            self.model.vis.global_.offheight = max(height, self.model.vis.global_.offheight)
        self.model.vis.quality.offsamples = 0  # multisampling quadruples software rendering time
        self.model.vis.quality.shadowsize = _SHADOW_SIZE
        self.data = mujoco.MjData(self.model)
        self.width, self.height = width, height
        self.camera = camera or TrackingCamera()
        self._renderer = mujoco.Renderer(self.model, height, width)
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0  # a second pass: docs/code-notes.md#render
        self._close = weakref.finalize(self, self._renderer.close)
        self._root = self.model.body("root").id
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._cam.distance = self.camera.distance
        self._cam.azimuth = self.camera.azimuth
        self._cam.elevation = self.camera.elevation

    def __enter__(self) -> HumanoidRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Free the GL context (idempotent)."""
        self._close()

    def render_frame(self, qpos: np.ndarray) -> np.ndarray:
        """One RGB frame ``(height, width, 3)`` uint8 of a MuJoCo qpos."""
        if not self._close.alive:
            raise RuntimeError("renderer is closed")
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        root = self.data.xpos[self._root]
        self._cam.lookat[:] = (root[0], root[1], self.camera.height)
        self._renderer.update_scene(self.data, self._cam)
        return self._renderer.render().copy()

    def render(self, qpos: np.ndarray, *, progress: bool | None = None, desc: str = "render") -> np.ndarray:
        """Frames ``(T, height, width, 3)`` of a qpos sequence ``(T, nq)``; a progress bar from 300 frames."""
        qpos = _check_qpos(qpos, self.model.nq)
        show = len(qpos) >= LONG_RENDER if progress is None else progress
        frames = np.empty((len(qpos), self.height, self.width, 3), dtype=np.uint8)
        for t in tqdm(range(len(qpos)), desc=desc, unit="frame", disable=not show, leave=False):
            frames[t] = self.render_frame(qpos[t])
        return frames


def _check_qpos(qpos: np.ndarray, nq: int) -> np.ndarray:
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != nq or len(qpos) == 0:
        raise ValueError(f"qpos must have shape (T, {nq}) with T >= 1, got {qpos.shape}")
    if not np.all(np.isfinite(qpos)):
        raise ValueError("qpos holds non-finite values")
    return qpos


def _check_frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"frames must be uint8 (T, H, W, 3) with T >= 1, got {frames.dtype} {frames.shape}")
    return frames


def label_frames(frames: np.ndarray, text: str) -> np.ndarray:
    """A copy of RGB frames with ``text`` in a dark banner across the top."""
    frames = _check_frames(frames).copy()
    height, width = frames.shape[1:3]
    scale = max(0.4, width / 800)
    thickness = max(1, round(scale * 2))
    tw = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)[0][0]
    (_, th), base = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)  # same banner for any text
    banner = min(height, th + base + 12)
    frames[:, :banner] = (frames[:, :banner] * 0.35).astype(np.uint8)
    x = max(4, (width - tw) // 2)
    for frame in frames:
        cv2.putText(frame, text, (x, th + 6), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness,
                    cv2.LINE_AA)
    return frames


def _hold_last(frames: np.ndarray, length: int) -> np.ndarray:
    """Pad a clip to ``length`` frames by holding its last frame."""
    if len(frames) >= length:
        return frames
    return np.concatenate([frames, np.repeat(frames[-1:], length - len(frames), axis=0)])


def grid(panels: Sequence[np.ndarray], labels: Sequence[str], columns: int) -> np.ndarray:
    """Labelled panels of equal frame size tiled row by row; shorter clips hold their last frame."""
    if len(panels) == 0 or len(panels) != len(labels):
        raise ValueError(f"need one label per panel and at least one panel, got {len(panels)} and {len(labels)}")
    if columns < 1:
        raise ValueError(f"columns must be at least 1, got {columns}")
    panels = [_check_frames(p) for p in panels]
    shapes = {p.shape[1:] for p in panels}
    if len(shapes) != 1:
        raise ValueError(f"panels must share one frame size, got {sorted(shapes)}")
    length = max(len(p) for p in panels)
    tiles = [_hold_last(label_frames(p, text), length) for p, text in zip(panels, labels)]
    blank = np.zeros_like(tiles[0])
    tiles += [blank] * (-len(tiles) % columns)
    rows = [np.concatenate(tiles[r : r + columns], axis=2) for r in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=1)


def side_by_side(panels: Sequence[np.ndarray], labels: Sequence[str]) -> np.ndarray:
    """Labelled panels in one row (e.g. demonstration | generated | zero-shot composition)."""
    return grid(panels, labels, columns=max(1, len(panels)))


def _writer(path: Path, fourcc: str, fps: float, size: tuple[int, int]) -> cv2.VideoWriter:
    return cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*fourcc), fps, size,
                           _WRITER_PARAMS[fourcc])


@functools.cache
def video_format() -> tuple[str, str]:
    """The first browser-playable (fourcc, suffix) this OpenCV build encodes, probed once with a short clip."""
    frame = np.zeros((32, 32, 3), dtype=np.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        for fourcc, suffix in _BROWSER_FORMATS:
            path = Path(tmp) / f"probe{suffix}"
            writer = _writer(path, fourcc, FPS, (32, 32))
            opened = writer.isOpened()
            if opened:
                for _ in range(3):
                    writer.write(frame)
            writer.release()
            if opened and path.is_file() and path.stat().st_size > 0:
                return fourcc, suffix
    raise RuntimeError(
        f"this OpenCV build encodes none of {_BROWSER_FORMATS} (fourcc, container); browsers cannot play "
        "mp4v, so no video is written: install an opencv-python wheel built with FFmpeg's libvpx"
    )


def write_video(
    path: str | os.PathLike, frames: np.ndarray, fps: float = FPS, *, progress: bool | None = None
) -> Path:
    """Write RGB frames as a browser-playable video; returns the path written (progress bar from 300 frames).

    The suffix is the codec's container (``.mp4`` for VP9, ``.webm`` for the VP8 fallback), whatever ``path``
    said. Odd frame sizes are padded by one black row or column (the encoders need even sizes).
    """
    frames = _check_frames(frames)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    fourcc, suffix = video_format()
    path = Path(path).with_suffix(suffix)
    path.parent.mkdir(parents=True, exist_ok=True)
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)))
    writer = _writer(path, fourcc, fps, (frames.shape[2], frames.shape[1]))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open {path} for writing with fourcc {fourcc!r}")
    show = len(frames) >= LONG_RENDER if progress is None else progress
    try:
        for frame in tqdm(frames, desc="encode", unit="frame", disable=not show, leave=False):
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path


def _render_all(
    sequences: Sequence[np.ndarray], width: int, height: int, camera: TrackingCamera | None, progress: bool | None
) -> list[np.ndarray]:
    total = sum(len(np.asarray(s)) for s in sequences)
    show = total >= LONG_RENDER if progress is None else progress
    with HumanoidRenderer(width, height, camera=camera) as renderer:
        return [renderer.render(s, progress=show, desc=f"render {k + 1}/{len(sequences)}")
                for k, s in enumerate(sequences)]


def render_comparison(
    path: str | os.PathLike,
    sequences: Mapping[str, np.ndarray],
    *,
    fps: float = FPS,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    camera: TrackingCamera | None = None,
    progress: bool | None = None,
) -> Path:
    """Render labelled qpos sequences (e.g. ``{"demonstration": q_demo, "generated": q_gen}``) side by side."""
    if not sequences:
        raise ValueError("need at least one sequence")
    frames = _render_all(list(sequences.values()), width, height, camera, progress)
    return write_video(path, side_by_side(frames, list(sequences)), fps, progress=progress)


def _weight_label(weight: float | Sequence[float]) -> str:
    if np.ndim(weight) == 0:
        return f"w = {float(weight):.2f}"
    return "w = (" + ", ".join(f"{float(w):.2f}" for w in weight) + ")"


def render_interpolation(
    path: str | os.PathLike,
    sequences: Sequence[np.ndarray],
    weights: Sequence[float | Sequence[float]],
    *,
    columns: int | None = None,
    fps: float = FPS,
    width: int = DEFAULT_WIDTH // 2,
    height: int = DEFAULT_HEIGHT // 2,
    camera: TrackingCamera | None = None,
    progress: bool | None = None,
) -> Path:
    """A latent-interpolation video: one panel per interpolation weight (a scalar or a convex combination).

    ``sequences[k]`` is the qpos sequence decoded at ``weights[k]``; panels are tiled ``columns`` per row
    (default: all in one row up to 4, else about square).
    """
    if len(sequences) == 0 or len(sequences) != len(weights):
        raise ValueError(f"need one weight per sequence and at least one, got {len(sequences)} and {len(weights)}")
    n = len(sequences)
    columns = columns or (n if n <= 4 else int(np.ceil(np.sqrt(n))))
    frames = _render_all(list(sequences), width, height, camera, progress)
    return write_video(path, grid(frames, [_weight_label(w) for w in weights], columns), fps, progress=progress)


def play_expert(task: str, expert: str, *, seconds: float, seed: int = 0, rsi: bool = False) -> np.ndarray:
    """qpos ``(T, nq)`` of ``expert`` playing ``task`` for ``seconds`` (or until it falls), the reset state
    first; from the clip's first frame unless ``rsi``."""
    import mjhumanoid
    from mjhumanoid.experts.acting import dm_control_policy

    env = mjhumanoid.load(task, task_kwargs={"random": seed, "rsi": rsi}, environment_kwargs={"time_limit": seconds})
    policy = dm_control_policy(expert, env)
    time_step = env.reset()
    qpos = [env.physics.data.qpos.copy()]
    while not time_step.last():
        time_step = env.step(policy(time_step))
        qpos.append(env.physics.data.qpos.copy())
    return np.stack(qpos)


def _bounded(kind: type, high: float, low: float = 0.0) -> object:
    """An argparse type: a finite ``kind`` value in (``low``, ``high``]; else a usage error naming the bound."""
    def parse(text: str) -> object:
        try:
            value = kind(text)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if (kind is float and not np.isfinite(value)) or not low < value <= high:
            raise argparse.ArgumentTypeError(f"must be a finite number > {low:g} and <= {high:g}, got {text}")
        return value
    return parse


def main(argv: Sequence[str] | None = None) -> Path:
    from mjhumanoid.experts.acting import EXPERTS
    from mjhumanoid.tasks import ALL_TASKS

    parser = argparse.ArgumentParser(prog="python -m mjhumanoid.render",
                                     description="Write a video of an expert playing an mjhumanoid task.")
    parser.add_argument("task", choices=ALL_TASKS, metavar="TASK", help=f"one of: {', '.join(ALL_TASKS)}")
    parser.add_argument("--expert", choices=EXPERTS, default="deepmimic", help="who acts (default: deepmimic)")
    parser.add_argument("--out", type=Path, required=True, help="video path (.mp4: VP9, plays in browsers)")
    parser.add_argument("--seconds", type=_bounded(float, MAX_SECONDS), default=5.0,
                        help=f"length, unless it falls first (at most {MAX_SECONDS:g})")
    parser.add_argument("--seed", type=_bounded(int, 2**32 - 1, -1), default=0,
                        help="seed of the episode (with --rsi: its start phase), 0..2**32-1")
    parser.add_argument("--rsi", action="store_true", help="start at a random phase of the clip")
    parser.add_argument("--width", type=_bounded(int, MAX_SIDE, 15), default=640, help=f"pixels, 16..{MAX_SIDE}")
    parser.add_argument("--height", type=_bounded(int, MAX_SIDE, 15), default=480, help=f"pixels, 16..{MAX_SIDE}")
    args = parser.parse_args(argv)
    frame_bytes = (int(args.seconds * FPS) + 2) * args.width * args.height * 3
    if frame_bytes > MAX_FRAME_BYTES:
        parser.error(f"--seconds {args.seconds:g} at --width {args.width} x --height {args.height} holds "
                     f"{frame_bytes / 2**30:.1f} GiB of frames, beyond the {MAX_FRAME_BYTES / 2**30:g} GiB ceiling; "
                     "shorten it or make it smaller")
    try:
        qpos = play_expert(args.task, args.expert, seconds=args.seconds, seed=args.seed, rsi=args.rsi)
    except ValueError as err:
        parser.error(str(err))
    label = f"{args.task}: {args.expert}"
    path = render_comparison(args.out, {label: qpos}, width=args.width, height=args.height)
    print(f"{len(qpos)} frames ({(len(qpos) - 1) / FPS:.2f} s) -> {path}")
    return path


if __name__ == "__main__":
    main()
