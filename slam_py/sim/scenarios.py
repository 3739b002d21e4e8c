"""Ready-made synthetic runs used by the tests, the benchmarks and the demo."""

from __future__ import annotations

from slam_py.core.scan import ScanGeometry
from slam_py.sim.lidar import LidarModel, SCAN_270, SCAN_360
from slam_py.sim.trajectory import OdometryError, SimSequence, simulate
from slam_py.sim.world import (
    loop_building, office_floor, periodic_corridor, rooms_off_corridor, shelf_warehouse)

LOOP_WAYPOINTS = [(1.0, 1.0), (15.0, 1.0), (15.0, 15.0), (1.0, 15.0), (1.0, 1.0), (6.0, 1.0)]
DRIFT = OdometryError(scale=0.02, heading_bias=0.01, translation_noise=0.02,
                      rotation_noise=0.004)


def building_loop(model: LidarModel = SCAN_360, *, error: OdometryError = DRIFT,
                  seed: int = 0, step: float = 0.1) -> SimSequence:
    """Drive once around the ring corridor of loop_building(), with drifting odometry."""
    return simulate(loop_building(), LOOP_WAYPOINTS, model, error=error, step=step, seed=seed)


OFFICE_WAYPOINTS = [(3.0, 3.0), (17.0, 3.0), (17.0, 9.0), (3.0, 9.0), (3.0, 3.0), (9.0, 3.0)]


def office_loop(model: LidarModel = SCAN_270, *, error: OdometryError = DRIFT,
                seed: int = 0, step: float = 0.1) -> SimSequence:
    """Drive once around the corridor of office_floor(), past every office door."""
    return simulate(office_floor(), OFFICE_WAYPOINTS, model, error=error, step=step, seed=seed)


SEQUENCES = {
    '360 beams, 12 m': lambda seed=0: building_loop(SCAN_360, seed=seed),
    '1081 beams 270 deg, 30 m': lambda seed=0: building_loop(SCAN_270, seed=seed),
    'office floor, 1081 beams': lambda seed=0: office_loop(SCAN_270, seed=seed),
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


def aliasing_runs(model: LidarModel = SCAN_360, *, error: OdometryError = STRONG_DRIFT,
                  seed: int = 0) -> dict[str, SimSequence]:
    """Return the synthetic aliasing runs of bench/loops.py and the loop tests, by name."""
    return {
        'identical rooms off a corridor': simulate(
            rooms_off_corridor(), rooms_waypoints(), model, error=error, seed=seed),
        'corridor with periodic doors': simulate(
            periodic_corridor(), [(1.0, 1.0), (35.0, 1.0), (1.0, 1.0), (18.0, 1.0)], model,
            error=error, seed=seed),
        'warehouse of identical shelf rows': simulate(
            shelf_warehouse(), warehouse_waypoints(), model, error=error, seed=seed),
    }
