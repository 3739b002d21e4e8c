"""
The garbage collector's policy for a process that maps: long-lived objects are frozen.

A map of 10,000 nodes holds millions of objects the cyclic collector tracks (nodes, scans,
records), all alive until the end; every full (generation-2) collection walks them all, a
stall of 100 ms and more that grows with the map. Every STEP nodes the driver of a mapping
process (the node, the replay, the benches) collects the young generations and freezes
what is alive (gc.freeze): later collections skip it, and frozen objects are still freed
by reference counting when they go. Process-wide, so the pure core never calls it. When a
map is dropped (the node's reset, deserialize or cleanup), release() unfreezes everything
and runs one full collection, so the old map's reference cycles, which frozen objects never
leave, are freed then (a stall as long as one full collection, once per dropped map).
"""

from __future__ import annotations

import gc

STEP = 500


class LongLivedFreezer:
    """Call with the map's node count (or scans kept) after each scan; freezes every step."""

    def __init__(self, step: int = STEP) -> None:
        if step < 1:
            msg = f'step must be at least 1, not {step}'
            raise ValueError(msg)
        self.step = step
        self._next = step
        self.freezes = 0

    def __call__(self, n_nodes: int) -> bool:
        """Freeze what is alive if the map grew past the next step; return whether it did."""
        if n_nodes < self._next:
            return False
        gc.collect(1)  # the young generations' garbage is not frozen with the rest
        gc.freeze()
        self._next = n_nodes + self.step
        self.freezes += 1
        return True

    def release(self) -> None:
        """Unfreeze everything and collect it once (a map was dropped): its cycles go."""
        gc.unfreeze()
        gc.collect()
