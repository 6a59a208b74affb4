"""Whether a clip's flights are ballistic, and what an expert does through them.

In the air only gravity acts on the character: its centre of mass falls at g, so a flight that lasts t s rises
g t^2 / 8 to its apex. A motion-capture clip need not obey that. Where the clip stays in the air longer than its
rise allows, no character can track it: it comes down early, in a pose the clip still holds for the air.
Per flight of each clip (every character geom more than ``--clearance`` above the floor for at least
``--min_air`` s), this prints its phases, airtime, the centre of mass's rise and fitted vertical acceleration,
and the rise a ballistic flight of that airtime needs. Then the skill's shipped expert (or ``--expert``) starts
``--lead`` s before the take-off, under the same definition of "in the air", and the script prints its airtime,
rise and landing phase, and whether it falls before ``--after`` s past the clip's landing.

    python tools/clip_flight.py [--skills spin jump] [--expert tracking] [--clearance 0.05]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import mujoco
import numpy as np

import mjhumanoid
from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.experts.acting import EXPERTS, dm_control_policy, expert_weights_sha256
from mjhumanoid.experts.evaluate import shipped_experts
from mjhumanoid.motion import Clip
from mjhumanoid.physics import Physics
from svae_torchrl.arg_types import non_negative_float, positive_float


@dataclass(frozen=True)
class Flight:
    """A time span in the air: ``take_off`` and ``landing`` are clip times (s)."""

    take_off: float
    landing: float
    rise: float  # m, the centre of mass's highest point above its height at take-off
    accel: float  # m/s^2, the centre of mass's vertical acceleration fitted over the span (ballistic: -g)

    @property
    def airtime(self) -> float:
        return self.landing - self.take_off

    def ballistic_rise(self, gravity: float) -> float:
        """The rise a ballistic flight of this airtime needs (take-off and landing at one height)."""
        return gravity * self.airtime ** 2 / 8.0


def gravity(physics: Physics) -> float:
    """The scene's downward acceleration (m/s^2)."""
    return -float(physics.model.opt.gravity[2])


def clearance(physics: Physics) -> float:
    """The least distance (m, negative inside) between the floor and any geom of the character."""
    model, data = physics.model.ptr, physics.data.ptr
    floor = physics.model.name2id("floor", "geom")
    return min(mujoco.mj_geomDistance(model, data, floor, g, 2.0, None)
               for g in range(model.ngeom) if model.geom_bodyid[g] != 0)


def com_height(physics: Physics) -> float:
    """The character's centre-of-mass height (m): the subtree of the root link."""
    return float(physics.data.ptr.subtree_com[int(physics.layout.body_id[0])][2])


def spans_in_air(times: np.ndarray, clear: np.ndarray, heights: np.ndarray, gap: float,
                 min_air: float) -> list[Flight]:
    """The runs of ``clear > gap`` that start and end within the samples and last at least ``min_air`` (and 3
    samples, for the fit), as flights."""
    up = clear > gap
    edges = np.flatnonzero(np.diff(up.astype(np.int8)))  # the last sample before each change
    flights = []
    for first, last in zip(edges[:-1] + 1, edges[1:]):
        if not up[first]:
            continue  # a span on the floor
        t, z = times[first:last + 1], heights[first:last + 1]
        if t[-1] - t[0] >= min_air and len(t) >= 3:
            flights.append(Flight(float(t[0]), float(t[-1]), float(z.max() - z[0]),
                                  float(2.0 * np.polyfit(t - t[0], z, 2)[0])))
    return flights


def clip_flights(clip_name: str, gap: float, min_air: float, rate: float = 600.0) -> list[Flight]:
    """The flights that take off within one cycle of the clip, its poses sampled at ``rate`` Hz (over two cycles
    of a looping clip, so that a flight across the loop's seam is whole)."""
    physics = Physics.from_scene()
    clip = Clip.load(clip_name, physics.layout)
    times = np.arange(0.0, clip.cycle_time * (2 if clip.loop == "wrap" else 1), 1.0 / rate)
    clear, heights = np.empty(len(times)), np.empty(len(times))
    for k, t in enumerate(times):
        physics.set_clip_state(*clip.reference(float(t)))
        clear[k], heights[k] = clearance(physics), com_height(physics)
    return [f for f in spans_in_air(times, clear, heights, gap, min_air) if f.take_off < clip.cycle_time]


@dataclass(frozen=True)
class ExpertFlight:
    """An expert's run through one of the clip's flights."""

    flights: list[Flight]  # its own spans in the air, clip times
    highest: float  # m, its greatest clearance over the run
    fell_at: float | None  # clip time of its fall, None if it stayed up to the horizon
    horizon: float  # clip time the run was to end


def expert_flight(clip_name: str, expert: str, flight: Flight, gap: float, min_air: float, lead: float,
                  after: float) -> ExpertFlight:
    """Run ``expert`` (its mean action) from ``lead`` s before the flight's take-off to ``after`` s past its
    landing, and find its own flights the way the clip's are found (at the control rate)."""
    start = max(flight.take_off - lead, 0.0)
    env = mjhumanoid.load(clip_name, task_kwargs={"start_time": start},
                          environment_kwargs={"time_limit": flight.landing + after - start})
    policy = dm_control_policy(expert, env)
    time_step, physics = env.reset(), env.physics
    times, clear, heights = [start], [clearance(physics)], [com_height(physics)]
    while not time_step.last():
        time_step = env.step(policy(time_step))
        times.append(env.task.clip_time(physics))
        clear.append(clearance(physics))
        heights.append(com_height(physics))
    fell = env.task.fallen or env.task.diverged
    return ExpertFlight(spans_in_air(np.array(times), np.array(clear), np.array(heights), gap, min_air),
                        max(clear), times[-1] if fell else None, flight.landing + after)


def default_expert(skill: str) -> str:
    """The skill's shipped expert: the one trained here where there is one, else DeepMimic's, else the tracker
    (``shipped_experts`` lists the fine-tuned pairs after DeepMimic's, so they win)."""
    return dict(shipped_experts())[skill]


def main() -> None:
    skills = load_catalogue()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--skills", nargs="+", default=["spin", "jump"], choices=sorted(skills), metavar="SKILL",
                        help="catalogue skills (" + ", ".join(sorted(skills)) + ")")
    parser.add_argument("--expert", choices=EXPERTS, help="default: the skill's shipped expert")
    parser.add_argument("--clearance", type=positive_float, default=0.05,
                        help="m between the floor and every geom that counts as in the air (clips hover a few cm)")
    parser.add_argument("--min_air", type=positive_float, default=0.1, help="s: shorter spans are not flights")
    parser.add_argument("--lead", type=non_negative_float, default=0.2, help="s before take-off the expert starts")
    parser.add_argument("--after", type=positive_float, default=1.0, help="s past the clip's landing it runs")
    args = parser.parse_args()
    physics = Physics.from_scene()
    for skill in args.skills:
        clip_name, expert = skills[skill].clip, args.expert or default_expert(skill)
        try:
            expert_weights_sha256(expert, skill)  # a network expert exists for the skill
        except ValueError as err:
            parser.error(str(err))
        cycle = Clip.load(clip_name, physics.layout).cycle_time
        flights = clip_flights(clip_name, args.clearance, args.min_air)
        print(f"{skill}: {len(flights)} flights in the clip (every geom > {100 * args.clearance:g} cm up for "
              f">= {args.min_air:g} s); {expert} from {args.lead:g} s before each take-off")
        for f in flights:
            ballistic = 100 * f.ballistic_rise(gravity(physics))
            print(f"  clip     phases {f.take_off / cycle:.3f}-{f.landing / cycle:.3f}: airtime {f.airtime:.2f} s, "
                  f"rise {100 * f.rise:.0f} cm (ballistic for that airtime: {ballistic:.0f} cm), "
                  f"vertical acceleration {f.accel:+.1f} m/s^2")
            run = expert_flight(clip_name, expert, f, args.clearance, args.min_air, args.lead, args.after)
            own = "; ".join(f"phases {g.take_off / cycle:.3f}-{g.landing / cycle:.3f}: airtime {g.airtime:.2f} s, "
                            f"rise {100 * g.rise:.0f} cm, vertical acceleration {g.accel:+.1f} m/s^2"
                            for g in run.flights) or "never in the air"
            end = (f"falls at phase {run.fell_at / cycle:.3f}" if run.fell_at is not None
                   else f"up to phase {run.horizon / cycle:.3f}")
            print(f"  expert   {own}; highest clearance {100 * run.highest:.0f} cm; {end}")
        print()


if __name__ == "__main__":
    main()
