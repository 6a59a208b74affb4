"""Write a DeepMimic-format clip played at another speed: every frame's duration set to 1 / ``--fps`` or divided
by ``--speed``; poses untouched.

A motion file's frame durations are its only clock, and one wrong by a factor makes a clip no body can follow
(``scripts/probe_flight.py``: a flight that falls slower than gravity). The written file loads wherever a clip
does: ``mjhumanoid.load(PATH)``, ``Clip.load(PATH, layout)``, a catalogue entry's ``clip``.

    python scripts/retime_clip.py --clip spin --fps 30 --out runs/spin_30fps.txt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mjhumanoid.motion import MotionFormatError, available_clips, clip_path
from svae_torchrl.arg_types import positive_float


def retimed(motion: dict, *, fps: float | None = None, speed: float | None = None) -> dict:
    """A copy of a parsed motion file with its frame durations set to ``1 / fps`` or divided by ``speed``
    (exactly one of them). The last frame's duration (DeepMimic ignores it) is scaled the same way."""
    if (fps is None) == (speed is None):
        raise ValueError("give exactly one of fps and speed")
    frames = motion.get("Frames") if isinstance(motion, dict) else None
    if not isinstance(frames, list) or not frames or not all(isinstance(f, list) and f for f in frames):
        raise MotionFormatError("expected {'Frames': [[duration, ...], ...]}")
    out = dict(motion)
    out["Frames"] = [[1.0 / fps if fps is not None else f[0] / speed, *f[1:]] for f in frames]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clip", required=True,
                        help="a pybullet_data clip name (" + ", ".join(available_clips()) + ") or a motion file")
    rate = parser.add_mutually_exclusive_group(required=True)
    rate.add_argument("--fps", type=positive_float, help="frames per second: every duration 1 / FPS")
    rate.add_argument("--speed", type=positive_float, help="playback speed: every duration divided by it")
    parser.add_argument("--out", type=Path, required=True, help="the motion file to write")
    args = parser.parse_args()
    try:
        motion = json.loads(clip_path(args.clip).read_text())
        new = retimed(motion, fps=args.fps, speed=args.speed)
    except (KeyError, FileNotFoundError, json.JSONDecodeError, MotionFormatError) as err:
        parser.error(str(err.args[0]) if err.args else str(err))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(new))
    old_cycle = sum(f[0] for f in motion["Frames"][:-1])
    new_cycle = sum(f[0] for f in new["Frames"][:-1])
    print(f"{args.out}: {len(new['Frames'])} frames, cycle {old_cycle:.3f} s -> {new_cycle:.3f} s")


if __name__ == "__main__":
    main()
