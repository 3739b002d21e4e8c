"""The background loop closer (core/loop_closer.py) against inline loop closing."""

import os
from pathlib import Path
import sys
import threading
import time

import numba
import numpy as np
import pytest
from slam_py.core import kernels, loop_closer
from slam_py.core.loop_closer import (LoopCloser, lower_thread_priority,
                                      thread_priority_unsupported)
from slam_py.core.mapper import LoopJob, Mapper
from slam_py.core.se2 import compose, inverse, relative, wrap_angle
from slam_py.graph import EDGE_LOOP
from slam_py.params import make_params, SlamParams
from slam_py.sim.faults import force_false_loop
from slam_py.sim.lidar import SCAN_360
from slam_py.sim.metrics import ate_rmse
from slam_py.sim.scenarios import building_loop, geometry_of
from slam_py.sim.trajectory import OdometryError

STRONG_DRIFT = OdometryError(scale=0.03, heading_bias=0.02, translation_noise=0.02,
                             rotation_noise=0.005)


@pytest.fixture(scope='module')
def drive():
    """Drive the building loop with metres of odometry drift: several loops to close."""
    return building_loop(SCAN_360, error=STRONG_DRIFT, seed=0)


def scans(seq):
    geometry = geometry_of(seq.model)
    for i, (stamp, odom, ranges) in enumerate(zip(seq.stamps, seq.odom_poses, seq.ranges)):
        yield i, (ranges, geometry, odom, stamp)


@pytest.fixture(scope='module')
def inline(drive):
    """Map the drive offline: loops closed inline, in process(), every solve read."""
    mapper = Mapper(SlamParams(), unread_small_solves=1)
    taken = [i for i, args in scans(drive) if mapper.process_ranges(*args).accepted]
    return mapper, taken


def record_values(mapper):
    return [{k: v for k, v in r.as_dict().items() if k != 'search_ms'}
            for r in mapper.loop_records]


@pytest.mark.parametrize('graph_process', [False, True], ids=['isam2 here', 'isam2 process'])
def test_background_closer_run_after_each_scan_gives_the_inline_graph(drive, inline,
                                                                      graph_process):
    """
    The phases, run through the loop closer after every scan, build the same graph.

    With iSAM2 in its own process too: the same factors from the same numbers, bit for bit.
    """
    reference, taken = inline
    assert reference.stats['loop_closures'] >= 2  # there are loops to close
    mapper = Mapper(SlamParams(), background_loops=True, graph_process=graph_process)
    assert (mapper.graph.isam_pid is not None) == graph_process
    closer = LoopCloser(mapper, threading.Lock())
    outcomes = []
    try:
        for _, args in scans(drive):
            result = mapper.process_ranges(*args)
            assert not result.loop_candidates  # the scan path searches no loop
            outcomes += closer.run_all()
    finally:
        mapper.close()
    np.testing.assert_array_equal(mapper.poses(), reference.poses())
    assert mapper.loop_edges() == reference.loop_edges()
    assert record_values(mapper) == record_values(reference)
    assert sum(len(o.records) for o in outcomes) == len(reference.loop_records)
    np.testing.assert_array_equal(mapper.map_to_odom, reference.map_to_odom)
    assert mapper.generation == reference.generation


@pytest.mark.parametrize('graph_process', [False, True], ids=['isam2 here', 'isam2 process'])
def test_background_pruning_solves_outside_the_lock_as_inline(drive, graph_process):
    """
    The back-end's pruning in the loop closer: the same edge off, the same poses, bit for bit.

    The edge is switched off under the lock and every re-solve runs outside it.
    """
    inline = Mapper(SlamParams(), unread_small_solves=1)
    background = Mapper(SlamParams(), background_loops=True, graph_process=graph_process)
    lock = OwnedLock()
    closer = LoopCloser(background, lock)
    try:
        for _, args in scans(drive):
            inline.process_ranges(*args)
            background.process_ranges(*args)
            closer.run_all()
        np.testing.assert_array_equal(background.poses(), inline.poses())
        before = force_false_loop(inline, 10, 40)
        force_false_loop(background, 10, 40)
        newest = len(inline.nodes) - 1
        inline.apply_poses(inline.graph.optimize())
        assert np.abs(inline.poses() - before).max() > 0.1  # the false edge bends the map
        inline.prune_loops(newest)

        solved_under_lock, switched_outside = [], []
        solve_taken, switch_off = background.graph.solve_taken, background.graph.switch_off

        def solve(*args, **kwargs):
            solved_under_lock.append(lock.held())
            return solve_taken(*args, **kwargs)

        def off(*args, **kwargs):
            switched_outside.append(not lock.held())
            return switch_off(*args, **kwargs)
        background.graph.solve_taken, background.graph.switch_off = solve, off
        with lock:
            taken = background.graph.take_pending()
        closer.solve(LoopJob(newest, 3.0), taken)
        assert solved_under_lock == [False, False] and switched_outside == [False]
        for mapper in (inline, background):
            assert mapper.stats['loop_pruned'] == 1
            assert (mapper.pruned_loops[0]['from'], mapper.pruned_loops[0]['to']) == (10, 40)
            assert 40 not in mapper.adjacency[10]
            unbent = mapper.poses() - before
            unbent[:, 2] = wrap_angle(unbent[:, 2])  # headings near pi may change sign
            assert np.abs(unbent).max() < 0.02
        np.testing.assert_array_equal(background.poses(), inline.poses())
        assert consistent(background) == []
    finally:
        inline.close()
        background.close()


def test_scans_added_during_matches_and_solves_move_with_the_solve(drive, inline):
    """
    Scans that join while a loop match or a solve runs are kept, and move with the solve.

    The interleaving is made deterministic: the next scans are processed from inside the
    loop match and the solve, where the scan thread would add them.
    """
    reference, _ = inline
    mapper = Mapper(SlamParams(), background_loops=True)
    closer = LoopCloser(mapper, threading.Lock())
    feed = scans(drive)
    taken = []

    def add_scans(count):
        for i, args in feed:
            if mapper.process_ranges(*args).accepted:
                taken.append(i)
                count -= 1
                if count == 0:
                    return

    match, solve, apply = mapper.loop_match, mapper.graph.solve_taken, mapper.apply_solved
    carried = []

    def match_while_scanning(*args):
        add_scans(1)
        return match(*args)

    def solve_while_scanning(pending):
        add_scans(3)
        return solve(pending)

    def apply_and_check(moved):
        solved = moved.end
        before = mapper.poses()
        apply(moved)
        after = mapper.poses()
        if len(after) > solved:  # newer nodes keep their pose relative to the last solved
            carried.append(len(after) - solved)
            np.testing.assert_allclose(relative(after[solved - 1], after[solved:]),
                                       relative(before[solved - 1], before[solved:]),
                                       atol=1e-9)

    mapper.loop_match, mapper.graph.solve_taken = match_while_scanning, solve_while_scanning
    mapper.apply_solved = apply_and_check
    while True:
        before = len(taken)
        add_scans(1)
        closer.run_all()
        if len(taken) == before:
            break  # the run is over and every loop search done
    assert carried and mapper.stats['loop_closures'] >= 2
    assert len(mapper.graph) == len(mapper.nodes) == len(taken)
    truth = drive.true_poses[taken]
    assert ate_rmse(mapper.poses(), truth) <= 0.05  # as good as inline (test_mapper)
    last = mapper.nodes[-1]
    np.testing.assert_allclose(mapper.map_to_odom, compose(last.pose, inverse(last.odom_pose)))


class OwnedLock:
    """A lock that knows which thread holds it."""

    def __init__(self):
        self._lock = threading.Lock()
        self.owner = None

    def __enter__(self):
        self._lock.acquire()
        self.owner = threading.get_ident()
        return self

    def __exit__(self, *exc):
        self.owner = None
        self._lock.release()

    def held(self) -> bool:
        return self.owner == threading.get_ident()


def consistent(mapper) -> list[str]:
    """Return what in the mapper's state disagrees with itself (empty: consistent)."""
    problems = []
    n = len(mapper.nodes)
    poses = np.array([node.pose for node in mapper.nodes]).reshape(-1, 3)
    if not np.array_equal(mapper.poses(), poses):
        problems.append('pose cache')
    if len(mapper.graph) != n:
        problems.append('graph size')
    positions = np.array([node.reference_position(mapper.params.use_scan_barycenter)
                          for node in mapper.nodes]).reshape(-1, 2)
    if not np.array_equal(mapper.positions(), positions):
        problems.append('position cache')
    if any(not np.array_equal(mapper.index._xy[i], positions[i]) for i in range(n)):
        problems.append('spatial index')
    if any(not np.array_equal(s.pose, poses[s.node_id]) for s in mapper.chain):
        problems.append('running chain')
    if n and not np.allclose(mapper.map_to_odom, compose(poses[-1], inverse(
            mapper.nodes[-1].odom_pose))):
        problems.append('map -> odom')
    if any(max(e.a, e.b) >= n for e in mapper.graph.edges):
        problems.append('edge to a missing node')
    return problems


@pytest.mark.parametrize('graph_process', [False, True], ids=['isam2 here', 'isam2 process'])
def test_readers_never_see_a_half_applied_update(drive, graph_process):
    """Scans, loop closing and a map reader on three threads: every read is consistent."""
    mapper = Mapper(SlamParams(), background_loops=True, graph_process=graph_process)
    lock = OwnedLock()
    outside = []  # state changed without the lock

    def guarded(owner, name):
        original = getattr(owner, name)

        def call(*args, **kwargs):
            if not lock.held():
                outside.append(name)
            return original(*args, **kwargs)
        setattr(owner, name, call)

    for name in ('_commit_poses', 'apply_solved', 'loop_pick', 'loop_finish', 'loop_solved',
                 'switch_off_worst_loop', 'process_ranges'):
        guarded(mapper, name)
    for name in ('add_node', 'add_measured_edge', 'remove_edge', 'switch_off', 'take_pending',
                 'move_pending'):
        guarded(mapper.graph, name)
    closer = LoopCloser(mapper, lock)
    done = threading.Event()
    reads, problems, errors = [], [], []

    def scan_thread():
        try:
            for _, args in scans(drive):
                with lock:
                    mapper.process_ranges(*args)
                time.sleep(0.001)  # as scans arrive: the other threads get the lock between
        except Exception as err:  # reported by the test
            errors.append(err)
        finally:
            done.set()

    def loop_thread():
        try:
            while not done.is_set() or mapper.loop_queue:
                if closer.step() is None:
                    done.wait(0.005)
        except Exception as err:
            errors.append(err)

    def reader():
        while not done.is_set():
            with lock:
                problems.extend(consistent(mapper))
                mapper.map_snapshot()
                reads.append(len(mapper.nodes))
            time.sleep(0.001)  # as the map thread reads now and then, not all the time

    threads = [threading.Thread(target=f) for f in (scan_thread, loop_thread, reader)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=300)
    mapper.close()
    assert not errors and not problems and not outside
    assert len(set(reads)) > 5  # the reader looked many times, while the map grew
    assert mapper.stats['loop_closures'] >= 1
    assert any(e.kind == EDGE_LOOP for e in mapper.graph.edges)
    assert not consistent(mapper)


def test_tracking_without_odometry_moves_with_the_newest_node(drive):
    """
    Without odometry, a solve that moves the newest node moves the tracked scans with it.

    The background loop closer solves while the robot drives on, so scans are tracked past
    the newest node when the solve lands. They keep their pose relative to that node and
    their velocity; restarting from the node at rest predicted a robot that stood still,
    and once it was further than the search window the tracking fell behind for good.
    """
    mapper = Mapper(SlamParams())
    feed = iter(scans(drive))
    past = 0
    for i, (ranges, geometry, _, stamp) in feed:
        accepted = mapper.process_ranges(ranges, geometry, None, stamp).accepted
        past = 0 if accepted else past + 1
        if len(mapper.nodes) >= 20 and past == 3:  # three scans tracked past the node
            break
    else:
        pytest.fail('the drive never had three scans tracked past its 20th node')
    (t0, p0), (t1, p1) = mapper._tracked
    shift = np.array([0.3, -0.2, 0.05])  # a solve moves every node rigidly
    mapper.apply_poses(compose(shift, mapper.poses()))
    (u0, q0), (u1, q1) = mapper._tracked
    assert (u0, u1) == (t0, t1)
    np.testing.assert_allclose(q1, compose(shift, p1), atol=1e-9)
    np.testing.assert_allclose(relative(q0, q1), relative(p0, p1), atol=1e-9)
    first = drive.true_poses[0]
    for _, (ranges, geometry, _, stamp) in zip(range(30), (args for _, args in feed)):
        mapper.process_ranges(ranges, geometry, None, stamp)
    last_stamp, last_pose = mapper._tracked[-1]
    k = int(np.argmin(np.abs(drive.stamps - last_stamp)))
    expected = compose(shift, relative(first, drive.true_poses[k]))
    assert np.hypot(*(last_pose[:2] - expected[:2])) < 0.03


def _niceness_of_tasks() -> dict[int, int]:
    """Return each thread of this process (Linux task id) with its niceness (/proc stat)."""
    tasks = {}
    for stat in Path('/proc/self/task').glob('*/stat'):
        fields = stat.read_text().rsplit(')', 1)[1].split()
        tasks[int(stat.parent.name)] = int(fields[16])  # field 19 of proc(5): nice
    return tasks


UNSUPPORTED = thread_priority_unsupported()


@pytest.mark.skipif(UNSUPPORTED is not None,
                    reason=f'lower_thread_priority changes nothing: {UNSUPPORTED}')
def test_a_lowered_thread_and_its_kernel_workers_yield_but_the_caller_does_not():
    """The loop closer's niceness reaches its own numba workers and nothing else."""
    grid = np.ones((300, 300), dtype=np.int32)
    offsets = np.zeros((8, 200), dtype=np.int32)
    kernels.correlate_sliced(grid, offsets, offsets, 0, 0, 1, 20, 20)  # the caller's workers
    before = _niceness_of_tasks()
    seen = {}

    def background():
        seen['lowered'] = lower_thread_priority(7)
        kernels.correlate_sliced(grid, offsets, offsets, 0, 0, 1, 20, 20)  # its own workers
        seen['tid'] = threading.get_native_id()
        seen['tasks'] = _niceness_of_tasks()
        seen['unchanged'] = lower_thread_priority(0)

    thread = threading.Thread(target=background)
    thread.start()
    thread.join()
    own = before[threading.get_native_id()]
    lowered = min(19, own + 7)
    assert seen['lowered'] and not seen['unchanged']
    assert seen['tasks'][seen['tid']] == lowered
    new_lowered = [t for t, n in seen['tasks'].items() if t not in before and n == lowered]
    if numba.config.NUMBA_NUM_THREADS > 1:  # the thread and at least one worker of its own
        assert len(new_lowered) > 1, 'its parallel kernel ran on workers it did not lower'
    assert {t: seen['tasks'][t] for t in before if t in seen['tasks']} == \
        {t: n for t, n in before.items() if t in seen['tasks']}
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == own


def test_shared_kernel_workers_leave_every_thread_at_its_priority(monkeypatch):
    """Under TBB (one worker pool for all threads) lowering a thread would lower scans too."""
    monkeypatch.setattr(loop_closer, '_threading_layer', lambda: 'tbb')
    assert 'shares its workers' in thread_priority_unsupported() or \
        not sys.platform.startswith('linux')
    seen = {}

    def background():
        seen['lowered'] = lower_thread_priority(7)
        seen['niceness'] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    own = os.getpriority(os.PRIO_PROCESS, 0)
    thread = threading.Thread(target=background)
    thread.start()
    thread.join()
    assert seen == {'lowered': False, 'niceness': own}


@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='the iSAM2 process needs '
                    'POSIX pipes, and per-thread niceness is Linux behaviour')
def test_the_background_mappers_isam2_process_yields_and_the_inline_ones_does_not():
    """background_thread_niceness reaches the iSAM2 child of a background Mapper only."""
    params = make_params({'background_thread_niceness': 4})
    own = os.getpriority(os.PRIO_PROCESS, 0)
    background = Mapper(params, background_loops=True, graph_process=True)
    inline = Mapper(params, graph_process=True)
    # without loop closing the scan path folds every node into iSAM2 itself
    unlooped = Mapper(make_params({'background_thread_niceness': 4, 'do_loop_closing': False}),
                      background_loops=True, graph_process=True)
    try:
        deadline = time.monotonic() + 30.0  # the child lowers itself as it starts
        while (os.getpriority(os.PRIO_PROCESS, background.graph.isam_pid) != min(19, own + 4)
               and time.monotonic() < deadline):
            time.sleep(0.05)
        assert os.getpriority(os.PRIO_PROCESS, background.graph.isam_pid) == min(19, own + 4)
        assert os.getpriority(os.PRIO_PROCESS, inline.graph.isam_pid) == own
        assert os.getpriority(os.PRIO_PROCESS, unlooped.graph.isam_pid) == own
    finally:
        background.close()
        inline.close()
        unlooped.close()
