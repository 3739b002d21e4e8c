"""Ready-made synthetic runs used by the tests, the benchmarks and the demo."""

from __future__ import annotations

from slam_py.core.scan import ScanGeometry
from slam_py.sim.lidar import LidarModel, SCAN_270, SCAN_360
from slam_py.sim.trajectory import OdometryError, SimSequence, simulate
from slam_py.sim.world import loop_building

LOOP_WAYPOINTS = [(1.0, 1.0), (15.0, 1.0), (15.0, 15.0), (1.0, 15.0), (1.0, 1.0), (6.0, 1.0)]
DRIFT = OdometryError(scale=0.02, heading_bias=0.01, translation_noise=0.02,
                      rotation_noise=0.004)


def building_loop(model: LidarModel = SCAN_360, *, error: OdometryError = DRIFT,
                  seed: int = 0, step: float = 0.1) -> SimSequence:
    """Drive once around the ring corridor of loop_building(), with drifting odometry."""
    return simulate(loop_building(), LOOP_WAYPOINTS, model, error=error, step=step, seed=seed)


SEQUENCES = {
    '360 beams, 12 m': lambda seed=0: building_loop(SCAN_360, seed=seed),
    '1081 beams 270 deg, 30 m': lambda seed=0: building_loop(SCAN_270, seed=seed),
}


def geometry_of(model: LidarModel) -> ScanGeometry:
    """Return the ScanGeometry of a simulated lidar."""
    return ScanGeometry(model.angle_min, model.angle_increment, model.range_min,
                        model.range_max, model.angle_max)
