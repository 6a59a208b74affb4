"""Rendering speed: frames per second of the offscreen renderer at the default panel size, and of the encoder.

Renders a clip's poses (MUJOCO_GL=osmesa unless set) with ``mjhumanoid.render.HumanoidRenderer``, best of
``--repeats``, then encodes the frames with ``write_video`` and prints the file's codec and size.

    python benchmarks/render.py --clip spinkick --frames 90
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")

import numpy as np  # noqa: E402

from mjhumanoid.motion import Clip  # noqa: E402
from mjhumanoid.physics import Physics  # noqa: E402
from mjhumanoid.render import DEFAULT_HEIGHT, DEFAULT_WIDTH, FPS, HumanoidRenderer, video_format, write_video  # noqa: E402
from svae_torchrl.arg_types import positive_int  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", default="spinkick", help="pybullet_data clip name")
    parser.add_argument("--frames", type=positive_int, default=90, help="frames per repeat (1/30 s apart)")
    parser.add_argument("--repeats", type=positive_int, default=3, help="timed repeats; the best is reported")
    parser.add_argument("--width", type=positive_int, default=DEFAULT_WIDTH, help="panel width (pixels)")
    parser.add_argument("--height", type=positive_int, default=DEFAULT_HEIGHT, help="panel height (pixels)")
    args = parser.parse_args()

    clip = Clip.load(args.clip, Physics.from_scene().layout)
    qpos = clip.qpos(np.arange(args.frames) / FPS)
    best = np.inf
    with HumanoidRenderer(args.width, args.height) as renderer:
        renderer.render_frame(qpos[0])  # warm-up: context and textures
        for _ in range(args.repeats):
            start = time.perf_counter()
            frames = renderer.render(qpos, progress=False)
            best = min(best, time.perf_counter() - start)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        path = write_video(Path(tmp) / "bench.mp4", frames)
        encode = time.perf_counter() - start
        size = path.stat().st_size
    fourcc, suffix = video_format()
    print(f"render  {args.width}x{args.height}: {args.frames / best:7.1f} frames/s "
          f"({args.clip}, best of {args.repeats})")
    print(f"encode  {fourcc} in {suffix}: {args.frames / encode:7.1f} frames/s, {size / 1024:.0f} KiB for "
          f"{args.frames} frames ({size / 1024 / (args.frames / FPS):.0f} KiB per second of video)")


if __name__ == "__main__":
    main()
