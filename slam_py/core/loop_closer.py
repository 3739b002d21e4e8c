"""
The background loop closer: loop closing off the scan path, as Cartographer does.

Cartographer's local SLAM inserts every scan at once; its global SLAM matches loop
constraints on a background thread pool and solves the pose graph there, then moves the
submaps, and the scans inserted meanwhile move with their submap. The same split here, on a
Mapper made with background_loops: process() matches the scan against the running chain,
adds the node and queues its loop search; a LoopCloser on another thread runs each queued
search in Mapper's phases:

(a) under the lock: pick a candidate chain and copy what its match needs (loop_pick);
(b) outside it: the loop match, coarse and fine (loop_match), the expensive part, and
    the pair checks its link will need (loop_prematch);
(c) under the lock: check the chain did not move, judge and link it (loop_finish); an
    accepted loop hands the pending graph over (PoseGraph.take_pending), iSAM2 solves it
    and the moved nodes are prepared outside the lock (solve_taken, prepare_poses), and
    under the lock the poses are applied, nodes added during the solve moved with the
    newest solved one (apply_solved), and the loop edges the solve contradicts pruned
    (loop_solved).

Only this thread touches iSAM2 (the scan path only adds pending nodes and edges), so a
scan waits for the lock at most for a phase's bookkeeping, never for a match or a solve.
A reader holding the lock sees the graph before or after an update, never half of one.
"""

from __future__ import annotations

from dataclasses import dataclass
import importlib
import os
import sys
import threading
import time

from slam_py.core.loop import LoopRecord
from slam_py.core.mapper import FOLD_BATCH, LoopJob, Mapper


def thread_priority_unsupported() -> str | None:
    """
    Say why lower_thread_priority cannot lower a thread here, or return None when it can.

    Only where a thread's niceness is its own (Linux) and numba runs a thread's parallel
    kernels on workers that thread starts itself (GNU OpenMP gives each calling thread its
    own pool). TBB and the workqueue share one pool between threads: its workers would
    carry the niceness of whichever thread started them, the scan thread's kernels
    included, so there nothing is lowered.
    """
    if not sys.platform.startswith('linux'):
        return f'thread priorities are per process on {sys.platform}'
    layer = _threading_layer()
    if layer != 'omp':
        return f"numba's {layer} threading layer shares its workers between threads"
    from numba.np.ufunc import omppool
    if omppool.openmp_vendor != 'GNU':
        return f"numba's OpenMP is {omppool.openmp_vendor}'s, whose workers are shared"
    return None


def _threading_layer() -> str:
    """Return numba's threading layer, the one it will pick if no kernel has launched one."""
    import numba
    try:
        return numba.threading_layer()
    except ValueError:  # not launched yet: numba's own order, as kernels.py configured it
        pass
    wanted = numba.config.THREADING_LAYER
    order = {'omp': ('omp',), 'tbb': ('tbb',), 'workqueue': ('workqueue',), 'safe': ('tbb',),
             'threadsafe': ('tbb', 'omp'),
             'forksafe': ('tbb', 'workqueue')}.get(  # Linux's forksafe: no OpenMP
                 wanted, tuple(numba.config.THREADING_LAYER_PRIORITY))
    for layer in order:
        try:
            if layer != 'workqueue':
                importlib.import_module(f'numba.np.ufunc.{layer}pool')
            return layer
        except ImportError:
            continue
    return 'workqueue'


def lower_thread_priority(niceness: int) -> bool:
    """
    Add niceness to the calling thread's, so background work yields its cores to the scan path.

    On Linux a thread's niceness is its own (setpriority on its thread id), and threads it
    starts afterwards inherit it: numba's GNU OpenMP workers for the thread's parallel
    kernels are its own pool, made on its first parallel call, so they run at the lowered
    priority too. The scheduler then gives a runnable scan thread about ten times the CPU
    share of a thread at niceness 10; idle cores still go to the background at once. Where
    thread_priority_unsupported says why not, or the system refuses, nothing is changed.

    :returns: whether the priority was changed.
    """
    if niceness <= 0 or thread_priority_unsupported() is not None:
        return False
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid,
                       min(19, os.getpriority(os.PRIO_PROCESS, tid) + niceness))
    except OSError:  # a sandbox that forbids it: the thread runs at the node's priority
        return False
    return True


@dataclass(frozen=True)
class LoopOutcome:
    """What one node's loop search did: every candidate's record, pruned edges, timing."""

    node_id: int
    records: tuple[LoopRecord, ...]
    pruned_loops: tuple[dict, ...]
    queued: int  # loop searches still waiting after this one
    seconds: float  # wall time of the search, its solves included
    solve_seconds: float  # of which solving outside the lock


class LoopCloser:
    """
    Runs a background Mapper's queued loop searches, phase by phase, under a lock.

    :param mapper: a Mapper made with background_loops=True.
    :param lock: the lock every user of the mapper holds (the node's mapper lock).
    """

    def __init__(self, mapper: Mapper, lock) -> None:
        self.mapper = mapper
        self.lock = lock

    def step(self) -> LoopOutcome | None:
        """Run the oldest queued loop search to its end; None when nothing is queued."""
        m, lock = self.mapper, self.lock
        with lock:
            if not m.loop_queue:
                return None
            node_id, threshold = m.loop_queue.popleft()
            # the nodes added since the last fold join iSAM2 in batches, or with a solve,
            # as inline (mapper.FOLD_BATCH)
            taken = m.graph.take_pending() if m.graph.pending_nodes >= FOLD_BATCH else None
            records, pruned = len(m.loop_records), len(m.pruned_loops)
        started = time.perf_counter()
        solving = 0.0
        if taken is not None:
            m.graph.fold(taken)
        job = LoopJob(node_id, threshold)
        while True:
            with lock:
                snapshot = m.loop_pick(job)
            if snapshot is None:
                break
            match = m.loop_match(*snapshot)
            m.loop_prematch(job, match)
            with lock:
                m.loop_finish(job, match)
                if not job.solve_due:
                    continue
                if m.graph.solver != 'isam2':  # a batch solve reads the whole graph
                    m.apply_poses(m.graph.optimize())
                    m.loop_solved(job)
                    continue
                taken = m.graph.take_pending()
            solving += self.solve(job, taken)
        seconds = time.perf_counter() - started
        with lock:
            m.timing['background_loop_search'].append(seconds)
            m.timing['background_loop_solve'].append(solving)
            return LoopOutcome(node_id, tuple(m.loop_records[records:]),
                               tuple(m.pruned_loops[pruned:]), len(m.loop_queue), seconds,
                               solving)

    def solve(self, job: LoopJob, taken: tuple) -> float:
        """
        Solve what an accepted loop called for, prune, and apply; return the seconds solving.

        Each solve runs outside the lock and its poses are applied under it. With loop
        verification the back-end's pruning follows (Mapper.prune_loops' steps): under the
        lock the worst contradicted loop edge is switched off, and its re-solve runs outside
        the lock like the loop's, so a scan never waits for a solve.

        :param taken: the graph's take_pending(), taken under the lock.
        """
        m, lock = self.mapper, self.lock
        solving = 0.0
        while True:
            began = time.perf_counter()
            moved = m.prepare_poses(m.graph.solve_taken(taken))
            solving += time.perf_counter() - began
            with lock:
                began = time.perf_counter()
                m.apply_solved(moved)
                pruned = m.params.loop_verification and m.switch_off_worst_loop(job.node_id)
                if pruned:
                    taken = m.graph.take_pending()  # with the removal
                else:
                    m.loop_solved(job, prune=False)
                m.timing['background_apply'].append(time.perf_counter() - began)
            if not pruned:
                return solving

    def run_all(self) -> list[LoopOutcome]:
        """Run every queued loop search (tests and offline use); return their outcomes."""
        outcomes = []
        while (outcome := self.step()) is not None:
            outcomes.append(outcome)
        return outcomes
