"""argparse types shared by every script and command line: a bad value is a usage error (exit 2) naming the
option and what it accepts, before any work starts or any file is written.

    parser.add_argument("--steps", type=positive_int, default=2000)
    parser.add_argument("--progress", type=strict_bool, default=True)
    parser.add_argument("--skills", nargs="+", type=one_of(skill_names(), "skill"))
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Iterable

__all__ = ["finite_float", "non_negative_float", "non_negative_int", "one_of", "positive_float", "positive_int",
           "strict_bool", "unit_interval"]


def _number(text: str, kind: type, what: str, within: Callable[[float], bool] = math.isfinite) -> int | float:
    """``text`` as ``kind``, finite and ``within`` its bound, else a usage error saying it expected ``what``."""
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r} (not finite)")
    if not within(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (counts: steps, frames, episodes, workers, repeats)."""
    return _number(text, int, "an integer >= 1", lambda v: v >= 1)


def non_negative_int(text: str) -> int:
    """An integer >= 0 (seeds, optional extras where 0 means none)."""
    return _number(text, int, "an integer >= 0", lambda v: v >= 0)


def finite_float(text: str) -> float:
    """Any finite number."""
    return _number(text, float, "a finite number")


def positive_float(text: str) -> float:
    """A finite number > 0 (durations in seconds, rates in Hz)."""
    return _number(text, float, "a number > 0", lambda v: v > 0)


def non_negative_float(text: str) -> float:
    """A finite number >= 0 (noise levels, times)."""
    return _number(text, float, "a number >= 0", lambda v: v >= 0)


def unit_interval(text: str) -> float:
    """A number in [0, 1) (clip phases)."""
    return _number(text, float, "a number in [0, 1)", lambda v: 0 <= v < 1)


def strict_bool(text: str) -> bool:
    """``true`` or ``false`` (any case); anything else is an error rather than a silent false."""
    if text.lower() not in ("true", "false"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() == "true"


def one_of(choices: Iterable[str], what: str) -> Callable[[str], str]:
    """A type accepting only ``choices``; the error lists them (e.g. the catalogue's skills)."""
    allowed = tuple(choices)

    def check(text: str) -> str:
        if text not in allowed:
            raise argparse.ArgumentTypeError(f"unknown {what} {text!r}; choose from {', '.join(allowed)}")
        return text

    check.__name__ = what  # argparse names the type in some messages
    return check
