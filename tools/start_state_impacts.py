"""Which random starts put the character into the floor: RSI's state, frame interval by frame interval.

Reference state initialisation sets the clip's pose and its finite-difference velocity, which is constant over
each frame interval. Where the clip lands, the interval's velocity is the one before the impact, while its later
poses already have the feet in the floor: a start there is the impact itself, with little travel left to absorb
it in.
Per interval this prints its phase range, the root's vertical velocity, and over ``--samples`` starts in it the
deepest floor penetration (cm), the most floor contacts, and whether a fall-contact link touches at the start.
Intervals that start the character inside the floor while it moves down faster than ``--impact_speed`` are
marked "impact"; a clip's last line counts them and names its deepest interval.

    python tools/start_state_impacts.py [--clips backflip walk] [--samples 8] [--impact_speed 2.0]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from mjhumanoid.motion import Clip, MotionFormatError, available_clips
from mjhumanoid.physics import Physics
from mjhumanoid.tasks import deepmimic_fall_contact_bodies
from svae_torchrl.arg_types import positive_float, positive_int


@dataclass(frozen=True)
class IntervalStarts:
    """RSI's starts within one frame interval of a clip."""

    interval: int
    phase_lo: float
    phase_hi: float
    root_vz: float  # m/s, the interval's finite-difference root velocity (up is positive)
    penetration_cm: float  # deepest floor contact over the sampled starts (0: none touches)
    contacts: int  # most floor contacts at one sampled start
    fall_contact: bool  # a fall-contact link touches the floor at a sampled start

    def impact(self, speed: float) -> bool:
        """Whether these starts are inside the floor while the root moves down faster than ``speed`` (m/s)."""
        return self.penetration_cm > 0.0 and self.root_vz < -speed


def floor_contacts(physics: Physics) -> tuple[float, int]:
    """Deepest penetration (m, >= 0) and count of the contacts of the floor geom (the one the fall contacts
    test) with the character."""
    floor = physics.model.name2id("floor", "geom")
    depth, count = 0.0, 0
    for contact in physics.data.contact[:physics.data.ncon]:
        if floor in (contact.geom1, contact.geom2):
            depth, count = max(depth, -float(contact.dist)), count + 1
    return depth, count


def probe(clip_name: str, samples: int) -> list[IntervalStarts]:
    """RSI's states at ``samples`` evenly spaced times inside each frame interval of the clip, with DeepMimic's
    fall-contact links for it."""
    physics = Physics.from_scene()
    clip = Clip.load(clip_name, physics.layout)
    physics.set_fall_contact_bodies(deepmimic_fall_contact_bodies(clip.name))
    starts = np.concatenate([[0.0], np.cumsum(clip.durations[:-1])])
    rows = []
    for k in range(clip.num_frames - 1):
        times = starts[k] + clip.durations[k] * (np.arange(samples) + 0.5) / samples
        depth, count, fall = 0.0, 0, False
        for t in times:
            physics.set_clip_state(*clip.reference(float(t)))  # forwards: contacts computed
            d, c = floor_contacts(physics)
            depth, count, fall = max(depth, d), max(count, c), fall or physics.fall_contact()
        root_vz = float(clip.reference(float(times[0]))[1][2])
        rows.append(IntervalStarts(k, starts[k] / clip.cycle_time, starts[k + 1] / clip.cycle_time, root_vz,
                                   100.0 * depth, count, fall))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clips", nargs="+", default=["backflip"],
                        help="pybullet_data clip names (" + ", ".join(available_clips()) + ") or motion files")
    parser.add_argument("--samples", type=positive_int, default=8, help="starts probed per frame interval")
    parser.add_argument("--impact_speed", type=positive_float, default=2.0,
                        help="downward root speed (m/s) above which a start inside the floor is marked")
    args = parser.parse_args()
    for name in args.clips:
        try:
            rows = probe(name, args.samples)
        except (KeyError, FileNotFoundError, MotionFormatError) as err:
            parser.error(str(err.args[0]) if err.args else str(err))
        print(f"{name}: {len(rows)} frame intervals, {args.samples} starts each")
        print("interval  phases          root vz (m/s)  penetration (cm)  floor contacts  fall contact")
        for r in rows:
            mark = "  impact" if r.impact(args.impact_speed) else ""
            print(f"{r.interval:8d}  {r.phase_lo:.3f}-{r.phase_hi:.3f}  {r.root_vz:+13.2f}  {r.penetration_cm:16.1f}"
                  f"  {r.contacts:14d}  {'yes' if r.fall_contact else 'no':>12}{mark}")
        impacts = [r for r in rows if r.impact(args.impact_speed)]
        share = sum(r.phase_hi - r.phase_lo for r in impacts)
        deepest = max(rows, key=lambda r: r.penetration_cm)
        print(f"{name}: {len(impacts)} impact intervals, {100 * share:.1f}% of the cycle's starts; deepest floor "
              f"contact {deepest.penetration_cm:.1f} cm (interval {deepest.interval}, phases "
              f"{deepest.phase_lo:.3f}-{deepest.phase_hi:.3f})\n")


if __name__ == "__main__":
    main()
