"""
Files slam_py writes: map_server maps, a picture, TUM trajectories, reports.

Every file is written atomically (a temporary file in the same folder, then a rename), so
a reader never sees half a file and an interrupted write leaves the old one; a write that
fails raises OutputError naming the file. Files that belong together (a replay's map,
picture, trajectory, pose graph and report) are written as an OutputSet: all of them, or
the previous set untouched. Pose graphs have their own module, fileio/posegraph.py.
"""

from __future__ import annotations

from contextlib import contextmanager
import json
import os
from pathlib import Path
import shutil
import signal
import struct
import tempfile
import threading
from typing import Iterable
import zlib

import numpy as np

from slam_py.core.grid import GridMap
from slam_py.core.se2 import quaternion_of
from slam_py.errors import EXIT_INTERRUPTED, InputError, os_problem, OutputError, SlamPyError

# map_server's trinary image values and thresholds, as map_saver writes them
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.25
_UMASK = os.umask(0)
os.umask(_UMASK)


def write_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """
    Write bytes to path through a temporary file and a rename; return the path.

    A failure (a full disk, no permission, a file where a folder should be) raises
    OutputError naming path, and leaves whatever was at path before.
    """
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f'.{path.name}.', suffix='.tmp')
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; files get the usual mode
        with os.fdopen(fd, 'wb') as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except OSError as err:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        if isinstance(err, OutputError):
            raise
        raise OutputError(path, f'cannot write: {os_problem(err)}') from err
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise
    return path


class Interrupted(SlamPyError):
    """Interrupted while a set of files was written: nothing of the new set is kept."""

    exit_status = EXIT_INTERRUPTED


@contextmanager
def interrupts_deferred():
    """
    Hold SIGINT and SIGTERM back while the body runs, then deliver them.

    Only the main thread can install handlers; elsewhere the body runs unprotected.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(sig)
        if handler is not None:  # None: installed outside Python, left alone
            previous[sig] = signal.signal(sig, lambda number, frame: caught.append(number))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if caught:
            signal.raise_signal(caught[0])


STAGING_PREFIX = '.slam_py-writing-'


class OutputSet:
    """
    Files that belong together, written into a folder as one set.

    Made at the start of a run: it checks that the folder can be made or written
    (InputError if not, before any work; nothing is created yet). Used as a context manager
    at the end: the folder is made, the files are written into a hidden staging folder
    inside it (``staging``), then moved into place together with SIGINT and SIGTERM held
    back (a signal that came meanwhile is delivered once the set is complete), in members
    order; members of the previous set that the new one lacks are removed. If anything
    fails or is interrupted while writing, the staging folder is removed and the previous
    set is untouched; the error names the file (in the folder, not the staging folder).

    :param folder: where the set goes (created with its parents).
    :param members: every name a set may hold, in the order they are moved into place.
    """

    def __init__(self, folder: str | os.PathLike[str], members: Iterable[str]) -> None:
        self.folder = Path(folder)
        self.members = tuple(members)
        self.staging: Path | None = None
        if self.folder.exists() and not self.folder.is_dir():
            raise InputError(self.folder, 'exists and is not a folder; give --out a folder')
        existing = next(p for p in (self.folder, *self.folder.absolute().parents)
                        if p.exists())
        if not existing.is_dir():
            raise InputError(self.folder, 'cannot create the output folder: '
                             f'{existing} is a file')
        if not os.access(existing, os.W_OK | os.X_OK):
            raise InputError(self.folder, 'cannot create or write the output folder: '
                             f'{existing} is not writable')

    def __enter__(self) -> OutputSet:
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            for stale in self.folder.glob(STAGING_PREFIX + '*'):  # left by a killed run
                shutil.rmtree(stale, ignore_errors=True)
            self.staging = Path(tempfile.mkdtemp(dir=self.folder, prefix=STAGING_PREFIX))
        except OSError as err:
            raise OutputError(self.folder, 'cannot write: '
                              f'{os_problem(err)}') from err
        return self

    def __exit__(self, kind, err, tb) -> None:
        staging, self.staging = self.staging, None
        if err is None:
            committed = False
            try:
                with interrupts_deferred():
                    self._commit(staging)
                    committed = True
            except BaseException as commit_err:  # the staging folder goes, see below
                if committed:  # a signal held back while the complete set was moved in
                    raise
                err = commit_err
            else:
                return
        shutil.rmtree(staging, ignore_errors=True)
        kept = f'nothing written, the previous outputs in {self.folder} are untouched'
        if isinstance(err, KeyboardInterrupt):
            raise Interrupted(self.folder, 'interrupted while writing the outputs: '
                              + kept) from None
        if isinstance(err, OutputError) and err.name is not None:
            name = Path(err.name)
            if staging in name.parents:
                name = self.folder / name.relative_to(staging)
            raise OutputError(name, f'{err.problem}; {kept}') from err
        if isinstance(err, OSError):
            raise OutputError(self.folder, f'cannot write: {os_problem(err)}; {kept}') from err
        if err is not None:
            raise err

    def _commit(self, staging: Path) -> None:
        written = {p.name for p in staging.iterdir()}
        strays = written - set(self.members)
        if strays:  # a caller's mistake; the set is what members says
            msg = f'not members of the set: {", ".join(sorted(strays))}'
            raise OutputError(self.folder, msg)
        for name in self.members:
            if name in written:
                os.replace(staging / name, self.folder / name)
            else:
                (self.folder / name).unlink(missing_ok=True)  # of the previous set
        staging.rmdir()
        _fsync_folder(self.folder)


def _fsync_folder(folder: Path) -> None:
    """Make the renames in folder durable (where the platform lets a folder be synced)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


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
