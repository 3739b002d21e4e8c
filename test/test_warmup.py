"""The kernel warm-up (core/warmup.py) loads every kernel the mapping calls from Python."""

import json
import subprocess
import sys

import numpy as np
from slam_py.core.warmup import BEAMS, DRIVE, ROOM, room_ranges

# Kernels called only from other kernels (numba compiles them into their callers).
INNER = {'smear_points', 'local_lines', 'point_to_line_system', 'symmetric_eigen'}

CHECK = """
import json, numba
from slam_py.core import kernels
from slam_py.core.warmup import warm_up_kernels
from slam_py.params import SlamParams
warm_up_kernels(SlamParams())
print(json.dumps({name: bool(getattr(kernels, name).signatures) for name in dir(kernels)
                  if isinstance(getattr(kernels, name), numba.core.registry.CPUDispatcher)
                  and not name.startswith('_')}))
"""


def test_room_scans_see_the_walls_and_the_pillar():
    """Finite ranges within the room's diagonal, shorter where the pillar is in the way."""
    ranges = room_ranges(DRIVE[0])
    assert ranges.dtype == np.float32 and ranges.shape == (BEAMS,)
    assert np.isfinite(ranges).all() and 0.0 < ranges.min()
    assert ranges.max() <= np.hypot(*ROOM)
    x, y, _ = DRIVE[0]
    beyond = room_ranges((x, y, 0.0))
    toward = int(round((np.arctan2(4.0 - y, 5.0 - x) + np.pi) / (2 * np.pi / BEAMS)))
    assert beyond[toward] < np.hypot(5.0 - x, 4.0 - y)  # the pillar's near face


def test_warm_up_loads_every_kernel_the_mapping_calls():
    """In a fresh interpreter, no kernel called from Python is left to load on a scan."""
    out = subprocess.run([sys.executable, '-c', CHECK], capture_output=True, text=True,
                         check=True, timeout=600).stdout
    loaded = json.loads(out.strip().splitlines()[-1])
    assert set(loaded) >= INNER and len(loaded) > len(INNER) + 10
    assert [name for name, done in loaded.items() if not done and name not in INNER] == []
