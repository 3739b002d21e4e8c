"""Ready-made synthetic runs used by the tests, the benchmarks and the demo."""

from __future__ import annotations

import numpy as np

from slam_py.core.scan import ScanGeometry
from slam_py.core.se2 import compose, relative
from slam_py.sim.lidar import LidarModel, SCAN_270, SCAN_360
from slam_py.sim.trajectory import OdometryError, SimSequence, simulate
from slam_py.sim.world import (
    featureless_corridor, loop_building, office_floor, periodic_corridor, room,
    rooms_off_corridor, shelf_warehouse, street_grid)

LOOP_WAYPOINTS = [(1.0, 1.0), (15.0, 1.0), (15.0, 15.0), (1.0, 15.0), (1.0, 1.0), (6.0, 1.0)]
DRIFT = OdometryError(scale=0.02, heading_bias=0.01, translation_noise=0.02,
                      rotation_noise=0.004)


def building_loop(model: LidarModel = SCAN_360, *, error: OdometryError = DRIFT,
                  seed: int = 0, step: float = 0.1) -> SimSequence:
    """Drive once around the ring corridor of loop_building(), with drifting odometry."""
    return simulate(loop_building(), LOOP_WAYPOINTS, model, error=error, step=step, seed=seed)


OFFICE_WAYPOINTS = [(3.0, 3.0), (17.0, 3.0), (17.0, 9.0), (3.0, 9.0), (3.0, 3.0), (9.0, 3.0)]


def featureless_drive(model: LidarModel = SCAN_360, *, error: OdometryError = DRIFT,
                      seed: int = 0, step: float = 0.1) -> SimSequence:
    """Drive to the far end of a bare 36 m corridor and back to its middle."""
    return simulate(featureless_corridor(), [(1.0, 1.0), (35.0, 1.0), (18.0, 1.0)], model,
                    error=error, step=step, seed=seed)


def office_loop(model: LidarModel = SCAN_270, *, error: OdometryError = DRIFT,
                seed: int = 0, step: float = 0.1) -> SimSequence:
    """Drive once around the corridor of office_floor(), past every office door."""
    return simulate(office_floor(), OFFICE_WAYPOINTS, model, error=error, step=step, seed=seed)


SEQUENCES = {
    '360 beams, 12 m': lambda seed=0: building_loop(SCAN_360, seed=seed),
    '1081 beams 270 deg, 30 m': lambda seed=0: building_loop(SCAN_270, seed=seed),
    'office floor, 1081 beams': lambda seed=0: office_loop(SCAN_270, seed=seed),
    # a bare corridor three laser ranges long: nothing but the odometry fixes its axis
    'featureless corridor, 360': lambda seed=0: featureless_drive(SCAN_360, seed=seed),
}


def geometry_of(model: LidarModel) -> ScanGeometry:
    """Return the ScanGeometry of a simulated lidar."""
    return ScanGeometry(model.angle_min, model.angle_increment, model.range_min,
                        model.range_max, model.angle_max)


# -- aliasing worlds: places that look alike, driven twice --------------------------------

STRONG_DRIFT = OdometryError(scale=0.03, heading_bias=0.02, translation_noise=0.03,
                             rotation_noise=0.008)


def _room_tour(x0: float, hall: float = 2.0) -> list[tuple[float, float]]:
    """Return the waypoints into room x0 of rooms_off_corridor, around it and back out."""
    return [(x0 + 2.0, 1.0), (x0 + 2.0, hall + 1.4), (x0 + 3.2, hall + 3.2),
            (x0 + 0.8, hall + 3.0), (x0 + 0.7, hall + 1.2), (x0 + 2.0, hall + 1.2),
            (x0 + 2.0, 1.0)]


def rooms_waypoints(n_rooms: int = 4, width: float = 4.0) -> list[tuple[float, float]]:
    """Drive east visiting every room, then west visiting them again (the revisits)."""
    length = 2.0 + n_rooms * width
    points = [(0.8, 1.0)]
    for k in range(n_rooms):
        points += _room_tour(1.0 + k * width)
    points.append((length - 0.8, 1.0))
    for k in reversed(range(n_rooms)):
        points += _room_tour(1.0 + k * width)
    points.append((0.8, 1.0))
    return points


def warehouse_waypoints(rows: int = 4, length: float = 16.0, aisle: float = 2.4,
                        shelf: float = 1.0) -> list[tuple[float, float]]:
    """Drive every aisle of shelf_warehouse in a serpentine, then all of them back."""
    pitch = aisle + shelf
    ends = (1.0, length + 3.0)
    points = []
    for k in range(rows + 1):
        y = aisle / 2 + k * pitch
        a, b = ends if k % 2 == 0 else ends[::-1]
        points += [(a, y), (b, y)]
    return points + points[::-1][1:]


# the corridor worlds' drive: to the far end, back to the start, then to the middle
CORRIDOR_WAYPOINTS = [(1.0, 1.0), (35.0, 1.0), (1.0, 1.0), (18.0, 1.0)]


def aliasing_runs(model: LidarModel = SCAN_360, *, error: OdometryError = STRONG_DRIFT,
                  seed: int = 0) -> dict[str, SimSequence]:
    """Return the synthetic aliasing runs of bench/loops.py and the loop tests, by name."""
    return {
        'identical rooms off a corridor': simulate(
            rooms_off_corridor(), rooms_waypoints(), model, error=error, seed=seed),
        'corridor with periodic doors': simulate(
            periodic_corridor(), CORRIDOR_WAYPOINTS, model, error=error, seed=seed),
        'featureless 36 m corridor': simulate(
            featureless_corridor(), CORRIDOR_WAYPOINTS, model, error=error, seed=seed),
        'warehouse of identical shelf rows': simulate(
            shelf_warehouse(), warehouse_waypoints(), model, error=error, seed=seed),
    }


# -- a town for the scale benchmark -----------------------------------------------------------

SCAN_541 = LidarModel(541, np.radians(270.0), 0.1, 30.0, 0.01)
# wheel odometry on a road: 1 % scale error, a slight pull, noise per step
ROAD_ODOMETRY = OdometryError(scale=0.01, heading_bias=0.002, translation_noise=0.02,
                              rotation_noise=0.002)


def street_walk_waypoints(nx: int, ny: int, pitch: float, street: float, legs: int,
                          rng: np.random.Generator) -> list[tuple[float, float]]:
    """Return a random walk over the street grid's crossings (rarely turning back)."""
    here = (0, 0)
    came_from = None
    points = [(street / 2, street / 2)]
    for _ in range(legs):
        moves = [(here[0] + dx, here[1] + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
                 if 0 <= here[0] + dx <= nx and 0 <= here[1] + dy <= ny]
        forward = [m for m in moves if m != came_from] or moves
        came_from, here = here, forward[rng.integers(len(forward))]
        points.append((here[0] * pitch + street / 2, here[1] * pitch + street / 2))
    return points


def street_walk(nodes: int = 10000, *, nx: int = 5, ny: int = 5, block: float = 25.0,
                street: float = 10.0, model: LidarModel = SCAN_541,
                error: OdometryError = ROAD_ODOMETRY, seed: int = 0) -> SimSequence:
    """
    Drive a random walk through street_grid() long enough for about `nodes` nodes.

    Poses are 0.55 m apart (just over slam_toolbox's minimum_travel_distance), so every scan
    becomes a node, and the walk revisits every street many times over.
    """
    rng = np.random.default_rng(seed)
    pitch = block + street
    legs = int(np.ceil(nodes / (pitch / 0.55 + 2.0))) + 1  # 2 nodes per turn, about
    points = street_walk_waypoints(nx, ny, pitch, street, legs, rng)
    return simulate(street_grid(nx, ny, block, street, seed), points, model, error=error,
                    step=0.55, turn_step=0.55, rate=1.8, seed=seed)


# -- localization on a saved map: a second, different drive, and a kidnapping ------------

# The ring corridor driven the other way round, 0.3 m off the mapping run's line.
SECOND_WAYPOINTS = [(1.3, 1.3), (1.3, 14.7), (14.7, 14.7), (14.7, 1.3), (1.3, 1.3),
                    (1.3, 6.0)]
# Kidnapped at (12, 1) heading east, set down 3 m on at the corner heading north (90 deg
# turned); the odometry sees nothing of it.
KIDNAP_BEFORE = [(1.0, 1.0), (12.0, 1.0)]
KIDNAP_AFTER = [(15.0, 1.0), (15.0, 15.0), (8.0, 15.0)]


def second_run(model: LidarModel = SCAN_360, *, seed: int = 1) -> SimSequence:
    """Drive the building again, the other way round and off the first line (localization)."""
    return simulate(loop_building(), SECOND_WAYPOINTS, model, error=DRIFT, seed=seed)


def kidnapped_run(model: LidarModel = SCAN_360, *, seed: int = 2, before=KIDNAP_BEFORE,
                  after=KIDNAP_AFTER) -> tuple[SimSequence, int]:
    """
    Return a drive whose robot is carried elsewhere unseen, and the index of the first pose after.

    The truth jumps from the end of before to the start of after; the odometry has no motion
    there (both legs drift as DRIFT), so only the scans tell.
    """
    world = loop_building()
    first = simulate(world, before, model, error=DRIFT, seed=seed)
    second = simulate(world, [after[0], *after[1:]], model, error=DRIFT, seed=seed + 100)
    # The second leg's first pose already faces its first leg (waypoint_path's heading).
    base = first.odom_poses[-1]
    odom2 = np.array([compose(base, relative(second.odom_poses[0], p))
                      for p in second.odom_poses])
    rate = 1.0 / (first.stamps[1] - first.stamps[0])
    truth = np.vstack([first.true_poses, second.true_poses])
    run = SimSequence(np.arange(len(truth)) / rate, truth,
                      np.vstack([first.odom_poses, odom2]),
                      np.vstack([first.ranges, second.ranges]), model, world)
    return run, len(first.stamps)


# -- small runs for the tuning tests and benchmark --------------------------------------------

SCAN_180 = LidarModel(180, 2 * np.pi, 0.1, 12.0, 0.01)
# Around a 10 x 6 m room, then back along a line 1.4 m beside the first leg: a revisit
# that only a loop search wider than 1.4 m finds (loop_search_maximum_distance).
OFFSET_REVISIT_WAYPOINTS = [(1.0, 1.2), (9.0, 1.2), (9.0, 4.8), (1.0, 4.8), (1.0, 2.6),
                            (7.0, 2.6)]


def offset_revisit(*, seed: int = 0, model: LidarModel = SCAN_180) -> SimSequence:
    """Drive round a furnished room and back beside the first leg, 1.4 m off it."""
    return simulate(room(10.0, 6.0), OFFSET_REVISIT_WAYPOINTS, model, error=DRIFT,
                    seed=seed)


def corridor_revisit(*, seed: int = 0, model: LidarModel = SCAN_180) -> SimSequence:
    """Drive an 18 m bare corridor to its end and back to 5 m (aliasing along its axis)."""
    return simulate(featureless_corridor(length=18.0), [(1.0, 1.0), (17.0, 1.0), (5.0, 1.0)],
                    model, error=STRONG_DRIFT, seed=seed)


def write_sim_recording(seq: SimSequence, path, *, storage: str = 'mcap') -> int:
    """Write a simulated run as a recording (scans, odometry on /tf); return the scans."""
    from slam_py.core.scan import LaserMount
    from slam_py.fileio.bags import write_recording
    from slam_py.fileio.logs import LaserRecord
    geometry = geometry_of(seq.model)
    records = [LaserRecord(float(t), r, geometry, LaserMount(), o)
               for t, r, o in zip(seq.stamps, seq.ranges, seq.odom_poses)]
    return write_recording(path, records, storage=storage)


def write_truth(seq: SimSequence, path) -> None:
    """Write a simulated run's true trajectory as a TUM file (every scan's pose)."""
    from slam_py.fileio.outputs import write_tum
    write_tum(path, seq.stamps, seq.true_poses)


def write_offset_revisits(folder, seeds=(0, 1)) -> tuple[list, list[str]]:
    """Write offset_revisit runs (one per seed) and their truth: (recordings, TUM files)."""
    from pathlib import Path
    folder = Path(folder)
    bags, truths = [], []
    for seed in seeds:
        seq = offset_revisit(seed=seed)
        write_sim_recording(seq, folder / f'room{seed}')
        write_truth(seq, folder / f'room{seed}.tum')
        bags.append(folder / f'room{seed}')
        truths.append(str(folder / f'room{seed}.tum'))
    return bags, truths
