"""
Time stamps: float seconds <-> (sec, nanosec) and integer nanoseconds, the one conversion.

ROS headers carry (sec, nanosec), bags carry integer nanoseconds, the core uses float
seconds. Every conversion in slam_py goes through here, so a header stamp and the bag time
written beside it are the same instant: the fraction is rounded to the nearest nanosecond
and a fraction that rounds up to a whole second carries into sec (1.9999999998 s is
2 s + 0 ns, never 1 s + 0 ns).
"""

from __future__ import annotations

import math

NS_PER_S = 1_000_000_000


def to_nanoseconds(seconds: float) -> int:
    """Return float seconds as integer nanoseconds, rounded to the nearest."""
    whole = math.floor(seconds)
    return int(whole) * NS_PER_S + int(round((seconds - whole) * 1e9))


def sec_nanosec(seconds: float) -> tuple[int, int]:
    """Return float seconds as a (sec, nanosec) stamp, 0 <= nanosec < 1e9."""
    sec, nanosec = divmod(to_nanoseconds(seconds), NS_PER_S)
    return int(sec), int(nanosec)


def to_seconds(sec: int, nanosec: int) -> float:
    """Return a (sec, nanosec) stamp as float seconds."""
    return sec + nanosec * 1e-9
