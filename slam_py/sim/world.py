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


def identical_rooms(width: float = 6.0, height: float = 5.0, gap: float = 6.0) -> World:
    """Return two identical furnished rooms side by side, joined by a corridor (aliasing)."""
    left = room(width, height).segments
    right = left + np.array([width + gap, 0.0, width + gap, 0.0])
    hall = np.vstack([polyline([(width, 2.0), (width + gap, 2.0)]),
                      polyline([(width, 3.0), (width + gap, 3.0)])])
    return World(np.vstack([left, right, hall]), 'identical_rooms')


def _furnish(x0: float, y0: float, width: float, depth: float) -> list[np.ndarray]:
    """Return the same furniture for every room: a pillar, a desk and a cabinet."""
    return [box(x0 + 0.3 * width, y0 + 0.6 * depth, 0.4, 0.4),
            polyline([(x0 + 0.7 * width, y0 + 0.25 * depth), (x0 + 0.7 * width, y0 + 0.5 * depth),
                      (x0 + 0.85 * width, y0 + 0.5 * depth)]),
            box(x0 + 0.15 * width, y0 + depth - 0.3, 0.6, 0.4)]


def rooms_off_corridor(n_rooms: int = 4, width: float = 4.0, depth: float = 4.0,
                       hall: float = 2.0, door: float = 1.0) -> World:
    """
    Return a corridor along x with n identical furnished rooms off its north side (aliasing).

    Room k spans x in [1 + k * width, 1 + (k + 1) * width], y in [hall, hall + depth], with a
    door of the given width in the middle of its corridor wall; the corridor runs from x = 0
    to x = 2 + n * width at y in [0, hall]. Every room is the same, furniture included, so a
    scan taken in one matches every other one as well: the case that folds maps.
    """
    length = 2.0 + n_rooms * width
    segments = [polyline([(0.0, hall), (0.0, 0.0), (length, 0.0), (length, hall)])]
    north = [(0.0, hall)]
    for k in range(n_rooms):
        x0 = 1.0 + k * width
        mid = x0 + width / 2
        north += [(mid - door / 2, hall)]
        segments.append(polyline(north))
        north = [(mid + door / 2, hall)]
        segments.append(polyline([(x0, hall), (x0, hall + depth), (x0 + width, hall + depth),
                                  (x0 + width, hall)]))
        segments.extend(_furnish(x0, hall, width, depth))
    north.append((length, hall))
    segments.append(polyline(north))
    return World(np.vstack(segments), 'rooms_off_corridor')


def periodic_corridor(length: float = 36.0, width: float = 2.0, spacing: float = 3.0) -> World:
    """
    Return a long corridor with identical door recesses every spacing metres on both sides.

    Away from its two ends the corridor looks the same every spacing metres: a loop match
    along it has one peak per door, and only the ends tell them apart. Each door is a 1 m gap
    in the wall onto a recess 0.5 m deep (the walls are broken at the doors, so a scan sees
    the recesses; before 2026-12-17 they were not, and this corridor was featureless_corridor
    with recesses hidden behind its walls).
    """
    doors = np.arange(spacing, length - spacing / 2, spacing) + 0.5  # door centres
    segments = [*_wall_with_doors(0.0, length, 0.0, doors),
                *_wall_with_doors(0.0, length, width, doors),
                polyline([(0, 0), (0, width)]), polyline([(length, 0), (length, width)])]
    for x in doors - 0.5:
        segments.append(polyline([(x, 0.0), (x, -0.5), (x + 1.0, -0.5), (x + 1.0, 0.0)]))
        segments.append(polyline([(x, width), (x, width + 0.5), (x + 1.0, width + 0.5),
                                  (x + 1.0, width)]))
    return World(np.vstack(segments), 'periodic_corridor')


def featureless_corridor(length: float = 36.0, width: float = 2.0) -> World:
    """
    Return a straight corridor with bare walls: only its two end walls fix a pose along it.

    Longer than a laser's range, its middle constrains a scan across the corridor and in
    heading but not along it; a loop match there fits anywhere along the axis.
    """
    return World(np.vstack([polyline([(0, 0), (length, 0)]),
                            polyline([(0, width), (length, width)]),
                            polyline([(0, 0), (0, width)]),
                            polyline([(length, 0), (length, width)])]), 'featureless_corridor')


def shelf_warehouse(rows: int = 4, length: float = 16.0, aisle: float = 2.4,
                    shelf: float = 1.0, upright: float = 2.0) -> World:
    """
    Return a hall of identical shelf rows along x, uprights every few metres (aliasing).

    Row k is a shelf of the given depth at y from k * (aisle + shelf) + aisle, from x = 2 to
    x = 2 + length, with upright posts standing out of both faces; the hall's walls enclose
    the rows with 2 m of cross aisle at each end.
    """
    pitch = aisle + shelf
    height = rows * pitch + aisle
    segments = [box((length + 4.0) / 2, height / 2, length + 4.0, height)]
    for k in range(rows):
        y0 = aisle + k * pitch
        segments.append(box(2.0 + length / 2, y0 + shelf / 2, length, shelf))
        for x in np.arange(2.0, 2.0 + length + 1e-9, upright):
            segments.append(box(x, y0 - 0.05, 0.1, 0.1))
            segments.append(box(x, y0 + shelf + 0.05, 0.1, 0.1))
    return World(np.vstack(segments), 'shelf_warehouse')


def _facade(x0: float, y0: float, x1: float, y1: float, outward: np.ndarray,
            rng: np.random.Generator) -> list[np.ndarray]:
    """Return one side of a block: a wall with recesses and bays at random places."""
    start, end = np.array([x0, y0]), np.array([x1, y1])
    length = float(np.hypot(*(end - start)))
    along = (end - start) / length
    points = [start]
    t = rng.uniform(1.0, 4.0)
    while t < length - 3.0:
        width = rng.uniform(0.8, 3.0)
        depth = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.2)  # recess or bay
        a = start + along * t
        b = start + along * min(t + width, length - 1.0)
        points += [a, a + outward * depth, b + outward * depth, b]
        t += width + rng.uniform(0.8, 3.5)
    points.append(end)
    return [polyline(points)]


def street_grid(nx: int = 5, ny: int = 5, block: float = 25.0, street: float = 10.0,
                seed: int = 0) -> World:
    """
    Return a city of nx x ny blocks on a street grid: varied facades, poles on the pavement.

    Block (i, j) spans [street + i * pitch, street + i * pitch + block] in x (and likewise
    in y), pitch = block + street; the streets' centre lines run at k * pitch + street / 2.
    Every facade has its own recesses and bays and every street its own poles, drawn from
    the seed, so no two places look alike, as in a real town (bench/scale.py drives it).
    """
    rng = np.random.default_rng(seed)
    pitch = block + street
    segments = []
    for i in range(nx):
        for j in range(ny):
            x0, y0 = street + i * pitch, street + j * pitch
            x1, y1 = x0 + block, y0 + block
            sides = [((x0, y0), (x1, y0), (0.0, -1.0)), ((x1, y0), (x1, y1), (1.0, 0.0)),
                     ((x1, y1), (x0, y1), (0.0, 1.0)), ((x0, y1), (x0, y0), (-1.0, 0.0))]
            for a, b, out in sides:
                segments += _facade(*a, *b, np.array(out), rng)
    width = nx * pitch + street
    height = ny * pitch + street
    for _ in range(int(0.06 * width * height / pitch)):  # poles and kiosks along the streets
        k = rng.integers(0, nx + 1)
        x = k * pitch + street / 2 + rng.choice([-1.0, 1.0]) * rng.uniform(3.0, 5.0)
        y = rng.uniform(0.0, height)
        if rng.random() < 0.5:
            x, y = y * width / height, x * height / width
        size = rng.uniform(0.2, 1.2)
        segments.append(box(x, y, size, size * rng.uniform(0.3, 1.0)))
    segments.append(box(width / 2, height / 2, width, height))
    return World(np.vstack(segments), 'street_grid')


def _wall_with_doors(x0: float, x1: float, y: float, doors, width: float = 1.0):
    """Return a wall along x at y from x0 to x1, with door gaps centred at doors."""
    edges = [x0]
    for d in sorted(doors):
        edges += [d - width / 2, d + width / 2]
    edges.append(x1)
    return [polyline([(a, y), (b, y)]) for a, b in zip(edges[::2], edges[1::2])]


def office_floor(length: float = 20.0, depth: float = 12.0, room: float = 2.0,
                 hall: float = 2.0) -> World:
    """
    Return an office floor: a ring corridor round a core, offices off it behind doors.

    Offices of 4 m line the long sides (each with a door onto the corridor and its own desk
    and cabinet, placed differently in every room), the core has recesses and the corridor
    pillars, so every stretch looks different, as on a real floor.
    """
    s, d, r, c = length, depth, room, hall
    segments = [box(s / 2, d / 2, s, d), box(s / 2, d / 2, s - 2 * (r + c), d - 2 * (r + c))]
    doors = np.arange(2.0, s, 4.0)
    for y in (r, d - r):
        segments += _wall_with_doors(r, s - r, y, doors)
    segments += [polyline([(r, r), (r, d - r)]), polyline([(s - r, r), (s - r, d - r)])]
    rng = np.random.default_rng(7)  # fixed furniture: the same floor every time
    for k, x in enumerate(np.arange(4.0, s - 1.0, 4.0)):
        segments += [polyline([(x, 0.0), (x, r)]), polyline([(x, d - r), (x, d)])]
    for x0 in np.arange(0.0, s - 1.0, 4.0):
        for y0 in (0.0, d - r):
            dx, dy = rng.uniform(0.6, 3.0), rng.uniform(0.5, 1.5)
            segments.append(box(x0 + dx, y0 + dy, 0.8, 0.5))
            segments.append(box(x0 + rng.uniform(0.4, 3.6), y0 + (0.25 if y0 else r - 0.25),
                                0.5, 0.3))
    core_low, core_high = r + c, d - r - c
    segments += [polyline([(7.0, core_low), (7.0, core_low + 0.5), (8.2, core_low + 0.5),
                           (8.2, core_low)]),
                 polyline([(12.5, core_high), (12.5, core_high - 0.4), (13.3, core_high - 0.4),
                           (13.3, core_high)]),
                 box(r + 0.3, 6.5, 0.4, 0.4), box(s - r - 0.3, 5.0, 0.4, 0.6),
                 box(10.0, r + 0.25, 0.3, 0.3)]
    return World(np.vstack(segments), 'office_floor')
