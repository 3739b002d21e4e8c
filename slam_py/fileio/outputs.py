"""
Files slam_py writes: map_server maps, a picture, TUM trajectories, reports.

Every file is written atomically (a temporary file in the same folder, then a rename), so
a reader never sees half a file and an interrupted write leaves the old one. Pose graphs
have their own module, fileio/posegraph.py.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import struct
import tempfile
import zlib

import numpy as np

from slam_py.core.grid import GridMap
from slam_py.core.se2 import quaternion_of

# map_server's trinary image values and thresholds, as map_saver writes them
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.25
_UMASK = os.umask(0)
os.umask(_UMASK)


def write_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write bytes to path through a temporary file and a rename; return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f'.{path.name}.', suffix='.tmp')
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; files get the usual mode
        with os.fdopen(fd, 'wb') as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def map_image(grid_map: GridMap) -> np.ndarray:
    """Return the map as map_server's trinary grey image, top row first."""
    image = np.full(grid_map.data.shape, PGM_UNKNOWN, dtype=np.uint8)
    image[grid_map.data == 0] = PGM_FREE
    image[grid_map.data == 100] = PGM_OCCUPIED
    return image[::-1]


def write_map(grid_map: GridMap, folder: str | os.PathLike[str], name: str = 'map'
              ) -> tuple[Path, Path]:
    """Write name.pgm and name.yaml in map_server's format; return both paths."""
    folder = Path(folder)
    image = map_image(grid_map)
    height, width = image.shape
    pgm = write_atomic(folder / f'{name}.pgm',
                       f'P5\n{width} {height}\n255\n'.encode() + image.tobytes())
    origin = [float(grid_map.origin[0]), float(grid_map.origin[1]), 0.0]
    yaml_text = (f'image: {name}.pgm\nmode: trinary\nresolution: {grid_map.resolution}\n'
                 f'origin: {origin}\nnegate: 0\noccupied_thresh: {OCCUPIED_THRESH}\n'
                 f'free_thresh: {FREE_THRESH}\n')
    return pgm, write_atomic(folder / f'{name}.yaml', yaml_text.encode())


def _png(rgb: np.ndarray) -> bytes:
    """Encode an (H, W, 3) uint8 image as PNG (zlib, no filter)."""
    height, width, _ = rgb.shape
    raw = b''.join(b'\x00' + rgb[row].tobytes() for row in range(height))

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (struct.pack('>I', len(body)) + kind + body
                + struct.pack('>I', zlib.crc32(kind + body) & 0xFFFFFFFF))

    header = struct.pack('>IIBBBBB', width, height, 8, 2, 0, 0, 0)
    return (b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', header)
            + chunk(b'IDAT', zlib.compress(raw, 6)) + chunk(b'IEND', b''))


def _draw_segments(rgb, cells_from, cells_to, colour) -> None:
    """Draw straight segments between (col, row) pixel positions onto the image."""
    height, width, _ = rgb.shape
    for a, b in zip(cells_from, cells_to):
        n = int(max(abs(b[0] - a[0]), abs(b[1] - a[1]))) + 1
        cols = np.round(np.linspace(a[0], b[0], n)).astype(int)
        rows = np.round(np.linspace(a[1], b[1], n)).astype(int)
        ok = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
        rgb[rows[ok], cols[ok]] = colour


def render_png(grid_map: GridMap, poses: np.ndarray, loop_edges=(), *,
               scale: int | None = None) -> bytes:
    """
    Return a PNG of the map with the trajectory (red) and loop-closure edges (blue).

    :param scale: pixels per cell; by default 2 for maps under 1000 cells wide, else 1.
    """
    grey = map_image(grid_map)
    if scale is None:
        scale = 2 if max(grey.shape) < 1000 else 1
    rgb = np.repeat(np.repeat(np.stack([grey] * 3, axis=-1), scale, 0), scale, 1)
    height = grey.shape[0]

    def pixels(xy):
        cells = (np.asarray(xy)[:, :2] - grid_map.origin) / grid_map.resolution
        return np.column_stack([cells[:, 0], height - cells[:, 1]]) * scale

    if len(poses) > 1:
        p = pixels(poses)
        _draw_segments(rgb, p[:-1], p[1:], (220, 30, 30))
    if len(loop_edges):
        p = pixels(poses)
        edges = np.asarray(loop_edges, dtype=int)
        _draw_segments(rgb, p[edges[:, 0]], p[edges[:, 1]], (30, 80, 230))
    return _png(rgb)


def write_tum(path: str | os.PathLike[str], stamps, poses) -> Path:
    """Write a TUM trajectory: one line per pose, `stamp x y z qx qy qz qw`."""
    lines = []
    for stamp, (x, y, yaw) in zip(stamps, poses):
        _, _, qz, qw = quaternion_of(yaw)
        lines.append(f'{stamp:.9f} {x:.6f} {y:.6f} 0.0 0.0 0.0 {qz:.9f} {qw:.9f}\n')
    return write_atomic(path, ''.join(lines).encode())


def write_json(path: str | os.PathLike[str], data) -> Path:
    """Write JSON (indented, sorted keys) atomically."""
    return write_atomic(path, (json.dumps(data, indent=2, sort_keys=True, default=float)
                               + '\n').encode())
