"""The running chain: the recent scans the sequential matcher matches against (Karto)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import math

import numpy as np


@dataclass(frozen=True)
class ChainScan:
    """One scan of the chain: node id, its corrected pose and its hits in the map frame."""

    node_id: int
    pose: np.ndarray
    hits_world: np.ndarray


class RunningChain:
    """
    The last scan_buffer_size scans, spanning at most scan_buffer_maximum_scan_distance.

    As Karto's running scans: a new scan is appended; the oldest are dropped while the chain
    is too long in count, then while its first and last poses are too far apart.
    """

    def __init__(self, size: int = 10, max_distance: float = 10.0) -> None:
        self.size = size
        self.max_distance = max_distance
        self._scans: deque[ChainScan] = deque()

    def add(self, scan: ChainScan) -> None:
        """Append a scan and drop the oldest ones beyond the limits."""
        self._scans.append(scan)
        while len(self._scans) > self.size:
            self._scans.popleft()
        last = self._scans[-1].pose
        while len(self._scans) > 1 and math.dist(self._scans[0].pose[:2], last[:2]) > \
                self.max_distance:
            self._scans.popleft()

    def replace_poses(self, poses: dict[int, np.ndarray], rebuild) -> None:
        """After an optimisation, move each chain scan to its new pose (rebuild(node_id, pose))."""
        self._scans = deque(rebuild(s.node_id, poses[s.node_id]) if s.node_id in poses else s
                            for s in self._scans)

    def __len__(self) -> int:
        return len(self._scans)

    def __iter__(self):
        return iter(self._scans)

    @property
    def node_ids(self) -> list[int]:
        """Return the node ids in the chain, oldest first."""
        return [s.node_id for s in self._scans]
