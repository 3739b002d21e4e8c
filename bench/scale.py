"""
Cost as the map grows: a random walk through a synthetic town, 10,000+ nodes.

The run (slam_py.sim.scenarios.street_walk: a 6 x 6 street grid of blocks with varied
facades and poles, 541-beam 270-degree scans, drifting odometry, poses 0.5 m apart so nearly
every scan becomes a node, revisits everywhere) is generated in memory and mapped at
slam_toolbox's default parameters. Per quarter of the run the table gives the median, p95
and max milliseconds per accepted scan and per stage:

- scan path: the scan without its loop search and the loop's solves, which the node runs
  on its background loop closer (its scan thread does less still: the loop closer also
  takes over the iSAM2 update);
- matching: the sequential match against the running chain;
- near chains: matching and linking near chains of older passes (Karto's LinkNearChains);
- loop search: candidate chains and their loop matches, without the solves;
- optimisation: iSAM2's fold of the nodes (with a loop solve, or mapper.FOLD_BATCH at a
  time) plus the solves (and pruning) of its loops, and the reads of estimates that small
  solves left unread (mapper.UNREAD_SMALL_SOLVES);
- map: building the occupancy grid from Mapper.map_snapshot, as the node's map thread does
  every map_update_interval of data time (off the scan path there, on a thread of its own;
  timed here apart from the scan);

then nodes, loop edges at the quarter's end, ATE over the whole run, peak RSS, and the
final graph's false loop edges (as bench/loops.py counts them, against the exact truth).

The background part maps the same run with the node's split, in this process and without
ROS: the Mapper made with background_loops, a LoopCloser stepping on a thread of its own and
iSAM2 in a child process (graph.IsamProcess), one lock between them, as the SLAM node runs
them; the scans are fed at --background-rate (40 Hz: a feed as fast as the scan path takes
them holds the lock all the time and the loop closer never gets it). Per quarter: the ms
per accepted scan (process_ranges with the wait for the lock, median, p95, max), the nodes,
the loop edges accepted so far and the loop searches still queued at the quarter's end.
After the last scan the queue is run to its end; then ATE, loop closures, peak RSS, and the
loop closer's time per search solving outside the lock and applying solves under it.

The live part runs the SLAM node (sync, in this process, launch-free) on the first scans of
the same run, fed as fast as it keeps up: each scan (with its odometry on /tf) is published
once the map -> odom carrying the previous scan's stamp has arrived. Per quarter of the
scans fed: the latency from a scan's publication to the map -> odom publication carrying its
stamp (wall clock; the run's stamps are simulated time), median, p95 and max; nodes and loop
closures at the quarter's end and the loop searches still queued behind the background loop
closer; peak RSS of the node's process and of its iSAM2 process (the node solves in a
process of its own: graph.IsamProcess). It is bounded by --live-nodes and --live-seconds;
it needs ROS (run it through tools/isolated.sh, so that nothing leaves this machine).
The scans are published by a feeder (bench/live_feeder.py) in a process of its own, as a
laser driver is on a robot (--feeder here: in the node's process, where its publishing and
callbacks share the node's interpreter and executor; both: one run each).

Run: tools/isolated.sh .venv/bin/python bench/scale.py [--nodes N] [--seed S]
         [--live-nodes M] [--live-seconds T] [--part offline|background|live|both|all]
         [--background-rate HZ] [--transform-on-scan true|false|both]
         [--solver process|here|both] [--feeder process|here|both] [--niceness N [N ...]]

--part both (the default) runs the offline and the live part; all runs the three.

--niceness sets background_thread_niceness (the loop closer's and map builder's threads
and the iSAM2 process yield to the scan thread); several values run the background and the
live part once per value.

--solver both (the default) runs the live part twice, iSAM2 in a process of its own (the
node's default) and then in the node's process, side by side.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import os
import resource
import threading
import time

from machine import machine_line
import numpy as np
from slam_py.core.loop_closer import LoopCloser, lower_thread_priority
from slam_py.core.mapper import Mapper
from slam_py.core.warmup import warm_up_kernels
from slam_py.gcpolicy import LongLivedFreezer
from slam_py.params import make_params, SlamParams
from slam_py.sim.metrics import ate_rmse, false_edges, graph_edge_errors
from slam_py.sim.scenarios import geometry_of, street_walk

STAGES = ('scan', 'scan path', 'matching', 'near chains', 'loop search', 'optimisation', 'map')


def peak_rss_mb() -> float:
    """Return this process's peak resident set size in MB (Linux reports kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def process_peak_mb(pid: int | None) -> float:
    """Return another process's peak resident set size in MB (0 if it is not there)."""
    try:
        with open(f'/proc/{pid}/status') as status:
            for line in status:
                if line.startswith('VmHWM:'):
                    return int(line.split()[1]) / 1024.0
    except (OSError, TypeError, ValueError):
        pass
    return 0.0


def map_the_run(seq, params: SlamParams):
    """Map a simulated run; return the mapper, indices taken, per-stage seconds, map times."""
    mapper = Mapper(params)
    geometry = geometry_of(seq.model)
    taken, loops_at, map_seconds, map_at = [], [], [], []
    next_map = seq.stamps[0] + params.map_update_interval
    freeze = LongLivedFreezer()  # as the node and the replay do
    for i, (stamp, odom, ranges) in enumerate(zip(seq.stamps, seq.odom_poses, seq.ranges)):
        if mapper.process_ranges(ranges, geometry, odom, stamp).accepted:
            taken.append(i)
            loops_at.append(mapper.stats['loop_closures'])
            freeze(len(mapper.nodes))
        if stamp >= next_map and mapper.nodes:
            began = time.perf_counter()
            mapper.map_builder.update(*mapper.map_snapshot())  # the node's map thread
            map_seconds.append(time.perf_counter() - began)
            map_at.append(len(mapper.nodes))
            next_map = stamp + params.map_update_interval
    mapper.settle()  # the last small loop solves' estimate, as the replay reads it
    t = mapper.timing
    n = len(taken)
    loops = np.concatenate([[0.0], t['loop_search']])[:n]  # with its solves
    stages = {
        'scan': np.array(t['process'][:n]),
        'scan path': np.array(t['process'][:n]) - loops,
        'matching': np.array(t['matching'][:n]),
        'near chains': np.concatenate([[0.0], t['near_chains']])[:n],
        'loop search': (np.array(t['loop_search'][:n - 1]) -
                        np.array(t['loop_solve'][1:n])) if n > 1 else np.zeros(0),
        'optimisation': np.array(t['graph_update'][:n]) + np.array(t['loop_solve'][:n]),
    }
    return mapper, taken, loops_at, stages, np.array(map_seconds), np.array(map_at)


def background(seq, rate: float, niceness: int) -> None:
    """Map the run with the loop closer on a thread of its own, as the node does; print it."""
    params = make_params({'background_thread_niceness': niceness})
    print(f'# background: kernels warmed up first ({warm_up_kernels(params):.1f} s)')
    mapper = Mapper(params, background_loops=True, graph_process=True)
    lock = threading.Lock()
    closer = LoopCloser(mapper, lock)
    due, stop = threading.Event(), threading.Event()
    failed = []

    def close_loops():
        lower_thread_priority(params.background_thread_niceness)  # as the node's thread
        try:
            while not stop.is_set():
                if not due.wait(0.05):
                    continue
                due.clear()
                while not stop.is_set() and closer.step() is not None:
                    pass
        except Exception as err:  # re-raised once the feed is over
            failed.append(err)

    thread = threading.Thread(target=close_loops, daemon=True)
    geometry = geometry_of(seq.model)
    taken, seconds, loops_at, queued_at = [], [], [], []
    freeze = LongLivedFreezer()
    began = time.perf_counter()
    thread.start()
    try:
        for i, (stamp, odom, ranges) in enumerate(zip(seq.stamps, seq.odom_poses,
                                                      seq.ranges)):
            wait = began + i / rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            started = time.perf_counter()
            with lock:
                accepted = mapper.process_ranges(ranges, geometry, odom, stamp).accepted
                if accepted:
                    seconds.append(time.perf_counter() - started)
                    taken.append(i)
                    loops_at.append(mapper.stats['loop_closures'])
                    queued_at.append(len(mapper.loop_queue))
            if accepted:
                freeze(len(mapper.nodes))
                due.set()
            if failed:
                break
        fed = time.perf_counter() - began
        stop.set()
        thread.join()
        if failed:
            raise RuntimeError('the loop closer failed') from failed[0]
        closer.run_all()  # the searches still queued, to the end
        wall = time.perf_counter() - began
        ate = ate_rmse(mapper.poses(), seq.true_poses[taken])
        false = false_loop_edges(mapper, seq.true_poses[taken])
        child = process_peak_mb(mapper.graph.isam_pid)
    finally:
        stop.set()
        thread.join(timeout=60.0)
        mapper.close()
    ms = np.array(seconds) * 1e3
    n = len(taken)
    print(f'# background: {rate:.0f} scans/s fed; loop closer on a thread, iSAM2 in a '
          f'process, both at niceness {niceness} (background_thread_niceness)')
    print('| quarter | nodes | scan ms median / p95 / max | loop edges | loop searches queued |')
    print('|---------|-------|----------------------------|------------|----------------------|')
    for k, lo, hi in _quarters(n):
        print(f'| {k + 1} | {hi:5d} | {_stats(ms[lo:hi])} | {loops_at[hi - 1]} | '
              f'{queued_at[hi - 1]} |')
    print(f'| all | {n:5d} | {_stats(ms)} | {loops_at[-1]} | {max(queued_at)} (peak) |')
    for key, label in (('background_loop_solve', 'solves outside the lock'),
                       ('background_apply', 'applying a solve, under the lock')):
        print(f'# loop closer, {label}: ms median / p95 / max '
              f'{_stats(np.array(mapper.timing.get(key, [])) * 1e3)}')
    print(f'# fed in {fed:.0f} s, queue run out at {wall:.0f} s; then ATE {ate:.3f} m, loop '
          f'closures {mapper.stats["loop_closures"]}, pruned {mapper.stats["loop_pruned"]}, '
          f'{false}; peak RSS {peak_rss_mb():.0f} MB (this process, every part run so far) + '
          f'{child:.0f} MB (its iSAM2 process)')


def false_loop_edges(mapper, truth: np.ndarray) -> str:
    """
    Say how many of the final graph's loop edges are false against the true poses.

    False as bench/loops.py counts them (sim.metrics.false_edges: the edge's measurement
    more than 0.3 m or 5 degrees from the true relative pose of its two nodes); the street
    walk's truth is exact, so no false edge here can be the reference's fault.
    """
    loops = mapper.graph.loop_edges()
    errors = graph_edge_errors(loops, truth)
    false = false_edges(errors)
    worst = f'; the largest {errors[false, 0].max():.2f} m' if false.any() else ''
    return f'false loop edges {int(false.sum())} of {len(loops)}{worst}'


def _quarters(n: int):
    """Yield (k, first, end) of each quarter of n items: the rows of every table here."""
    bounds = [round(k * n / 4) for k in range(5)]
    for k in range(4):
        yield k, bounds[k], bounds[k + 1]


def _variants(choice: str) -> tuple[bool, ...]:
    """Return the settings a true|false (or process|here) or both option asks for."""
    return {'true': (True,), 'process': (True,), 'false': (False,), 'here': (False,),
            'both': (True, False)}[choice]


def _stats(ms: np.ndarray) -> str:
    if len(ms) == 0:
        return '-'
    return f'{np.median(ms):.1f} / {np.percentile(ms, 95):.1f} / {ms.max():.0f}'


def main() -> None:
    """Map the town and print the per-quarter tables."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--nodes', type=int, default=10500, help='about this many nodes')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--live-nodes', type=int, default=1500,
                        help='the live node maps at most this many nodes')
    parser.add_argument('--live-seconds', type=float, default=240.0,
                        help='the live node is fed for at most this long')
    parser.add_argument('--part', choices=('offline', 'background', 'live', 'both', 'all'),
                        default='both')
    parser.add_argument('--transform-on-scan', choices=('true', 'false', 'both'),
                        default='true', help="the live node's transform_publish_on_scan")
    parser.add_argument('--background-rate', type=float, default=40.0,
                        help='scans per second fed to the background part')
    parser.add_argument('--niceness', type=int, nargs='+',
                        default=[SlamParams().background_thread_niceness],
                        help='background_thread_niceness of the background and live parts; '
                             'several values run each part once per value (default: '
                             "the parameter's default)")
    parser.add_argument('--feeder', choices=('process', 'here', 'both'), default='process',
                        help="the live part's scan publisher: in a process of its own (as a "
                             "laser driver is), in the node's process, or both runs")
    parser.add_argument('--solver', choices=('process', 'here', 'both'), default='both',
                        help="the live node's solver_process: iSAM2 in a process of its "
                             "own, in the node's process, or both runs, one after the other")
    args = parser.parse_args()
    print(machine_line(__file__))
    began = time.perf_counter()
    nodes = args.nodes if args.part != 'live' else min(args.nodes, args.live_nodes + 100)
    seq = street_walk(nodes, seed=args.seed)
    print(f'# street_walk: {len(seq.stamps)} scans of {seq.model.n_beams} beams, '
          f'{len(seq.world.segments)} segments, simulated in '
          f'{time.perf_counter() - began:.0f} s; slam_toolbox default parameters')
    if args.part in ('offline', 'both', 'all'):
        offline(seq)
    if args.part in ('background', 'all'):
        for niceness in args.niceness:
            background(seq, args.background_rate, niceness)
    if args.part in ('live', 'both', 'all'):
        for child_feeder in _variants(args.feeder):
            for solver_process in _variants(args.solver):
                for on_scan in _variants(args.transform_on_scan):
                    for niceness in args.niceness:
                        live(seq, args.live_nodes, args.live_seconds, solver_process, on_scan,
                             niceness, child_feeder)


def offline(seq) -> None:
    """Map the run with the Mapper (loops closed inline) and print its table."""
    params = SlamParams()
    print(f'# kernels warmed up first ({warm_up_kernels(params):.1f} s: numba loads each kernel '
          'on its first call), then the run is timed')
    began = time.perf_counter()
    mapper, taken, loops_at, stages, map_s, map_at = map_the_run(seq, params)
    wall = time.perf_counter() - began
    truth = seq.true_poses[taken]
    ate = ate_rmse(mapper.poses(), truth)
    n = len(taken)
    header = ('| quarter | nodes | ' + ' | '.join(f'{s} ms median / p95 / max' for s in STAGES)
              + ' | loop edges |')
    print(header)
    print('|' + '|'.join('-' * len(c) for c in header.split('|')[1:-1]) + '|')
    for k, lo, hi in _quarters(n):
        cells = [_stats(stages[s][lo:hi] * 1e3) for s in STAGES[:-1]]
        in_quarter = (map_at > lo) & (map_at <= hi)
        cells.append(_stats(map_s[in_quarter] * 1e3))
        print(f'| {k + 1} | {hi:5d} | ' + ' | '.join(cells) + f' | {loops_at[hi - 1]} |')
    loop_edges = len(mapper.graph.loop_edges())
    whole = stages['scan'] * 1e3
    print(f'| all | {n:5d} | {_stats(whole)} | ' + ' | '.join(
        _stats(stages[s] * 1e3) for s in STAGES[1:-1]) + f' | {_stats(map_s * 1e3)} | '
        f'{loop_edges} |')
    print(f'# ATE {ate:.3f} m; peak RSS {peak_rss_mb():.0f} MB; mapping wall {wall:.0f} s; '
          f'loop closures {mapper.stats["loop_closures"]}, pruned {mapper.stats["loop_pruned"]}; '
          f'{false_loop_edges(mapper, truth)}')


@dataclass
class LiveRun:
    """Per scan fed to the live node: latency (s), nodes, loop closures, queued searches."""

    latency: np.ndarray
    nodes: list[int]
    loops: list[int]
    queued: list[int]
    missed: int
    ate: float
    drain_s: float
    timing: dict
    isam_peak_mb: float  # the node's iSAM2 process


def feed_node(seq, max_nodes: int, max_seconds: float, solver_process: bool,
              on_scan: bool, niceness: int, child_feeder: bool = True) -> LiveRun:
    """
    Run the SLAM node in this process and feed it the run, each scan once the last is done.

    A scan is done when the map -> odom carrying its stamp arrives (the node publishes it
    as soon as the scan is mapped and every transform_publish_period, stamped
    transform_timeout ahead; --transform-on-scan false: on the period only), or after 2 s.
    The feeder runs in a process of its own (child_feeder) or in this one (ScanFeeder).
    """
    import multiprocessing
    import tempfile
    from live_feeder import feed_in_child, ScanFeeder  # the live part alone needs ROS
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.executors import SingleThreadedExecutor
    from slam_py.ros.node import SlamToolboxNode

    context = rclpy.context.Context()
    rclpy.init(context=context)
    slam = SlamToolboxNode('sync', context=context, parameter_overrides=[
        Parameter('solver_process', value=solver_process),
        Parameter('transform_publish_on_scan', value=on_scan),
        Parameter('background_thread_niceness', value=niceness)])
    p = slam.params
    settings = {'topic': p.scan_topic, 'map_frame': p.map_frame, 'odom_frame': p.odom_frame,
                'base_frame': p.base_frame, 'lead': p.transform_timeout}
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(slam)
    latency, nodes, loops, queued = [], [], [], []
    missed = 0
    deadline = time.perf_counter() + max_seconds

    def record(value) -> bool:
        """Keep one scan's outcome; return whether the feed should go on."""
        nonlocal missed
        if value is None:
            missed += 1
        else:
            latency.append(value)
            nodes.append(len(slam.mapper.nodes))
            loops.append(slam.mapper.stats['loop_closures'])
            queued.append(slam.loops_pending())
        return len(slam.mapper.nodes) < max_nodes and time.perf_counter() <= deadline

    with tempfile.TemporaryDirectory() as folder:
        child = None
        if child_feeder:
            data_path = os.path.join(folder, 'scans.npz')
            np.savez(data_path, stamps=seq.stamps, odom_poses=seq.odom_poses,
                     ranges=seq.ranges)
            spawn = multiprocessing.get_context('spawn')
            conn, child_conn = spawn.Pipe()
            model = {f: getattr(seq.model, f) for f in seq.model.__dataclass_fields__}
            child = spawn.Process(target=feed_in_child, daemon=True, args=(
                child_conn, data_path, {**settings, 'model': model}))
            child.start()
            child_conn.close()  # this end is the child's: its exit reads as end of file here
        else:
            feeder = ScanFeeder(context, seq.model, **settings)
            executor.add_node(feeder.node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        if child is not None:
            try:
                if (state := conn.recv()) != 'ready':
                    raise RuntimeError(f'the feeder process: {state}')
                time.sleep(1.0)  # discovery: the node hears the feeder's /tf_static too
                conn.send('go')
                stopped = False
                while (item := conn.recv()) != 'done':
                    if not record(item) and not stopped:
                        conn.send('stop')
                        stopped = True
            except EOFError:
                raise RuntimeError('the feeder process ended without finishing') from None
            finally:
                child.join(timeout=30.0)
                if child.is_alive():
                    child.terminate()
        else:
            feeder.publish_static()
            time.sleep(1.0)  # discovery: the node hears the feeder
            for stamp, odom, ranges in zip(seq.stamps, seq.odom_poses, seq.ranges):
                if not record(feeder.feed(stamp, odom, ranges)):
                    break
    began = time.perf_counter()
    while slam.loops_pending() and time.perf_counter() - began < 600:
        time.sleep(0.05)
    drain = time.perf_counter() - began
    with slam._mapper_lock:
        estimate = slam.mapper.poses()
        stamps = slam.mapper.stamps()
    taken = np.searchsorted(np.round(ScanFeeder.START + seq.stamps, 6), np.round(stamps, 6))
    ate = ate_rmse(estimate, seq.true_poses[taken]) if len(taken) else float('nan')
    isam_peak = process_peak_mb(slam.mapper.graph.isam_pid)
    executor.shutdown(timeout_sec=2.0)
    spinner.join(timeout=10.0)  # the nodes go only once the executor's thread is out of spin
    if not child_feeder:
        feeder.node.destroy_node()
    slam.destroy_node()
    context.try_shutdown()
    timing = {k: list(v) for k, v in slam.mapper.timing.items()}
    slam.mapper.close()  # its iSAM2 process ends before the next run
    return LiveRun(np.array(latency), nodes, loops, queued, missed, ate, drain, timing,
                   isam_peak)


def live(seq, max_nodes: int, max_seconds: float, solver_process: bool, on_scan: bool,
         niceness: int, child_feeder: bool = True) -> None:
    """Feed the run to the SLAM node as fast as it keeps up; print the latency table."""
    began = time.perf_counter()
    run = feed_node(seq, max_nodes, max_seconds, solver_process, on_scan, niceness,
                    child_feeder)
    wall = time.perf_counter() - began
    n = len(run.latency)
    where = 'a process of its own' if solver_process else "the node's process"
    where += '' if on_scan else '; map -> odom on its timer only'  # transform_publish_on_scan
    where += f'; background threads at niceness {niceness}'  # background_thread_niceness
    where += ('; scans published by a process of its own' if child_feeder
              else "; scans published in the node's process")
    print(f'# live node (sync, background loop closer, iSAM2 in {where}): {n} scans fed in '
          f'{wall:.0f} s, '
          f'{run.nodes[-1] if n else 0} nodes; latency: scan published -> map -> odom '
          'carrying its stamp (wall clock)')
    print('| quarter | scans | nodes | latency ms median / p95 / max | loop closures | '
          'loop searches queued |')
    print('|---------|-------|-------|-------------------------------|---------------|'
          '----------------------|')
    for k, lo, hi in _quarters(n):
        if hi <= lo:
            continue
        print(f'| {k + 1} | {hi:5d} | {run.nodes[hi - 1]:5d} | '
              f'{_stats(run.latency[lo:hi] * 1e3)} | {run.loops[hi - 1]} | '
              f'{run.queued[hi - 1]} |')
    if n:
        print(f'| all | {n:5d} | {run.nodes[-1]:5d} | {_stats(run.latency * 1e3)} | '
              f'{run.loops[-1]} | max {max(run.queued)} |')
    for key, label in (('background_loop_search', 'loop search (its solves included)'),
                       ('background_loop_solve', 'solves outside the lock'),
                       ('background_apply', 'applying a solve, under the lock')):
        print(f'# live loop closer, {label}: ms median / p95 / max '
              f'{_stats(np.array(run.timing.get(key, [])) * 1e3)}')
    print(f'# live: ATE {run.ate:.3f} m after the loop closer caught up ({run.drain_s:.1f} s); '
          f'scans without a map -> odom in 2 s: {run.missed}; peak RSS {peak_rss_mb():.0f} MB '
          f"(this process, every part run so far) + {run.isam_peak_mb:.0f} MB (the node's "
          'iSAM2 process)')


if __name__ == '__main__':
    main()
