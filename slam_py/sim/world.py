"""Worlds made of line segments: rooms, corridors, loops and repeated rooms."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class World:
    """A 2D world: (K, 4) segments [x0, y0, x1, y1] in m, and a name."""

    segments: np.ndarray
    name: str = 'world'

    def __add__(self, other: World) -> World:
        return World(np.vstack([self.segments, other.segments]), f'{self.name}+{other.name}')


def polyline(points, closed: bool = False) -> np.ndarray:
    """Return the segments joining consecutive points (and the last to the first if closed)."""
    pts = np.asarray(points, dtype=float)
    ends = np.roll(pts, -1, axis=0) if closed else pts[1:]
    starts = pts if closed else pts[:-1]
    return np.hstack([starts, ends])


def box(cx: float, cy: float, width: float, height: float) -> np.ndarray:
    """Return the four walls of an axis-aligned rectangle centred at (cx, cy)."""
    hw, hh = width / 2, height / 2
    return polyline([(cx - hw, cy - hh), (cx + hw, cy - hh), (cx + hw, cy + hh),
                     (cx - hw, cy + hh)], closed=True)


def room(width: float = 8.0, height: float = 6.0, *, clutter: bool = True) -> World:
    """Return a rectangular room with a pillar and a shelf, corner at the origin."""
    segments = [box(width / 2, height / 2, width, height)]
    if clutter:
        segments.append(box(width * 0.3, height * 0.6, 0.4, 0.4))
        segments.append(polyline([(width * 0.7, height * 0.2), (width * 0.7, height * 0.45),
                                  (width * 0.85, height * 0.45)]))
    return World(np.vstack(segments), 'room')


def loop_building(size: float = 16.0, corridor: float = 2.0) -> World:
    """
    Return a square ring corridor around a block, with doorway recesses and pillars.

    The features break the symmetry of the corridors so every stretch is distinct, as in a
    real building; the robot drives the ring to close a loop.
    """
    s, c = size, corridor
    outer = box(s / 2, s / 2, s, s)
    inner = box(s / 2, s / 2, s - 2 * c, s - 2 * c)
    features = [
        box(3.0, 0.35, 0.5, 0.5), box(s - 0.35, 5.0, 0.5, 0.8), box(9.5, s - 0.35, 1.2, 0.5),
        box(0.35, 11.0, 0.5, 0.5), box(s - 0.4, 12.5, 0.6, 0.6),
        polyline([(6.0, c), (6.0, c + 0.6), (7.2, c + 0.6), (7.2, c)]),
        polyline([(s - c, 8.0), (s - c - 0.8, 8.0), (s - c - 0.8, 9.5), (s - c, 9.5)]),
        polyline([(5.0, s - c), (5.0, s - c - 0.5), (5.4, s - c - 0.5)]),
        polyline([(c, 4.0), (c + 0.7, 4.6), (c, 5.2)]),
    ]
    return World(np.vstack([outer, inner, *features]), 'loop_building')


def corridor(length: float = 30.0, width: float = 2.0) -> World:
    """Return a straight corridor with door recesses every few metres."""
    segments = [polyline([(0, 0), (length, 0)]), polyline([(0, width), (length, width)]),
                polyline([(0, 0), (0, width)]), polyline([(length, 0), (length, width)])]
    for i, x in enumerate(np.arange(3.0, length - 2.0, 4.3)):
        y0, y1 = (width, width + 0.4) if i % 2 else (0.0, -0.4)
        segments.append(polyline([(x, y0), (x, y1), (x + 0.9, y1), (x + 0.9, y0)]))
    return World(np.vstack(segments), 'corridor')


def identical_rooms(width: float = 6.0, height: float = 5.0, gap: float = 6.0) -> World:
    """Return two identical furnished rooms side by side, joined by a corridor (aliasing)."""
    left = room(width, height).segments
    right = left + np.array([width + gap, 0.0, width + gap, 0.0])
    hall = np.vstack([polyline([(width, 2.0), (width + gap, 2.0)]),
                      polyline([(width, 3.0), (width + gap, 3.0)])])
    return World(np.vstack([left, right, hall]), 'identical_rooms')
