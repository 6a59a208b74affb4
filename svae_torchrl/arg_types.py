"""argparse types shared by every script and command line: a bad value is a usage error (exit 2) naming the
option and what it accepts, before any work starts or any file is written.

    parser.add_argument("--steps", type=positive_int, default=2000)
    parser.add_argument("--progress", type=strict_bool, default=True)
    parser.add_argument("--skills", nargs="+", type=one_of(skill_names(), "skill"))
    parser.add_argument("--workers", type=int_in(1, 1024))  # a count with its own, lower ceiling

Every integer type has a ceiling (:data:`MAX_COUNT` for counts, :data:`MAX_SEED` for seeds), so a typo such as
``--episodes 99999999999999999999`` is a usage error, not an hour-long hang or an allocation of exabytes; every
float type refuses inf and NaN, so a duration is always finite.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Iterable

__all__ = ["MAX_COUNT", "MAX_SEED", "finite_float", "int_in", "non_negative_float", "non_negative_int", "one_of",
           "positive_float", "positive_float_at_most", "positive_int", "strict_bool", "unit_interval"]

#: Ceiling of every count (steps, sizes, dimensions, episodes, frames): 10**9, beyond which a value is a typo.
MAX_COUNT = 10**9
#: Ceiling of seeds and other integers >= 0: 2**32 - 1, what every seeded generator (numpy's included) accepts.
MAX_SEED = 2**32 - 1


def _shown(text: str) -> str:
    """``text`` quoted for a message; a long one cut (a 5000-digit typo should not fill the terminal)."""
    return repr(text) if len(text) <= 40 else f"{text[:20]!r}... ({len(text)} characters)"


def _number(text: str, kind: type, what: str, within: Callable[[float], bool] = math.isfinite) -> int | float:
    """``text`` as ``kind``, finite and ``within`` its bound, else a usage error saying it expected ``what``."""
    try:
        value = kind(text)
    except (ValueError, OverflowError):  # int("1" * 5000) exceeds Python's digit limit
        raise argparse.ArgumentTypeError(f"expected {what}, got {_shown(text)}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {_shown(text)} (not finite)")
    if not within(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {_shown(text)}")
    return value


def int_in(low: int, high: int) -> Callable[[str], int]:
    """A type accepting integers in ``low..high``; the error says which bound a value breaks."""

    def check(text: str) -> int:
        value = _number(text, int, f"an integer >= {low}", lambda v: v >= low)
        if value > high:
            raise argparse.ArgumentTypeError(f"expected an integer <= {high} (the ceiling of this count), "
                                             f"got {_shown(text)}")
        return value

    check.__name__ = f"integer in {low}..{high}"
    return check


_positive_int, _non_negative_int = int_in(1, MAX_COUNT), int_in(0, MAX_SEED)


def positive_int(text: str) -> int:
    """An integer in 1..:data:`MAX_COUNT` (counts: steps, frames, episodes, workers, repeats, sizes)."""
    return _positive_int(text)


def non_negative_int(text: str) -> int:
    """An integer in 0..:data:`MAX_SEED` (seeds, optional extras where 0 means none)."""
    return _non_negative_int(text)


def finite_float(text: str) -> float:
    """Any finite number."""
    return _number(text, float, "a finite number")


def positive_float(text: str) -> float:
    """A finite number > 0 (durations in seconds, rates in Hz)."""
    return _number(text, float, "a number > 0", lambda v: v > 0)


def positive_float_at_most(high: float) -> Callable[[str], float]:
    """A type accepting finite numbers in (0, ``high``] (a duration with a ceiling, e.g. an episode's length)."""

    def check(text: str) -> float:
        value = positive_float(text)
        if value > high:
            raise argparse.ArgumentTypeError(f"expected a number <= {high:g} (the ceiling of this duration), "
                                             f"got {_shown(text)}")
        return value

    check.__name__ = f"number in (0, {high:g}]"
    return check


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
