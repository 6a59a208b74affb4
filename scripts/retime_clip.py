"""Write a DeepMimic-format clip played at another speed: every frame's duration divided by ``--speed``, or
scaled so that the clip's typical frame (the median) lasts 1 / ``--fps``; poses untouched.

A motion file's frame durations are its only clock, and one wrong by a factor makes a clip no body can follow
(``tools/clip_flight.py``: a flight that falls slower than gravity). The written file loads wherever a clip
does: ``mjhumanoid.load(PATH)``, ``Clip.load(PATH, layout)``, a catalogue entry's ``clip``. Its fall contacts
come from its file name, as for any motion file: DeepMimic's for a clip of that stem, else the default (every
link but the ankles), so keep the stem (``runs/30fps/roll.txt``) for a clip whose contacts DeepMimic changes
(roll, crawl, the get-ups).

    python scripts/retime_clip.py --clip spin --fps 30 --out runs/spin_30fps.txt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mjhumanoid.motion import Clip, MotionFormatError, available_clips, clip_path
from mjhumanoid.physics import Physics
from svae_torchrl.arg_types import positive_float


def retimed(motion: dict, speed: float) -> dict:
    """A copy of a parsed motion file played ``speed`` times as fast: every frame's duration divided by it."""
    out = dict(motion)
    out["Frames"] = [[frame[0] / speed, *frame[1:]] for frame in motion["Frames"]]
    return out


def speed_for_fps(motion: dict, fps: float) -> float:
    """The speed at which the median frame of the clip (the last, whose duration DeepMimic ignores, aside) lasts
    1 / ``fps``: non-uniform durations keep their ratios."""
    return fps * float(np.median([frame[0] for frame in motion["Frames"][:-1]]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clip", required=True,
                        help="a pybullet_data clip name (" + ", ".join(available_clips()) + ") or a motion file")
    rate = parser.add_mutually_exclusive_group(required=True)
    rate.add_argument("--fps", type=positive_float, help="frames per second of the clip's median frame")
    rate.add_argument("--speed", type=positive_float, help="playback speed: every duration divided by it")
    parser.add_argument("--out", type=Path, required=True, help="the motion file to write")
    args = parser.parse_args()
    layout = Physics.from_scene().layout
    try:
        old = Clip.load(args.clip, layout)  # a valid clip in, so every frame has a numeric duration
        motion = json.loads(clip_path(args.clip).read_text())
        new = retimed(motion, args.speed or speed_for_fps(motion, args.fps))
    except (KeyError, FileNotFoundError, ValueError) as err:  # MotionFormatError, JSON and decoding errors
        parser.error(str(err.args[0]) if err.args else str(err))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(new))
    try:
        clip = Clip.load(args.out, layout)
    except MotionFormatError as err:  # a speed so large that durations underflow
        args.out.unlink()
        parser.error(f"the retimed clip is not valid: {err}")
    print(f"{args.out}: {clip.num_frames} frames, cycle {old.cycle_time:.3f} s -> {clip.cycle_time:.3f} s")


if __name__ == "__main__":
    main()
