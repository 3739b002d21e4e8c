"""
The node under load: 1081-beam scans at 40 Hz from the synthetic publisher, for a bounded time.

The SLAM node runs as its own process (async, then sync), so its CPU time and memory are
its own; the publisher runs here, in real time. Printed per mode: scans received and
processed per second, scans dropped, latency from a scan's publication to the map -> odom
update carrying its stamp (p50, p95), CPU use of the node process and its peak memory,
its iSAM2 process's included (solver_process: a child of the node).
--solver both (the default) runs each mode with iSAM2 in the node's child process
(solver_process: true, the default) and in the node's process. Every run stops by itself
after --seconds; nothing leaves this machine (run it through
tools/isolated.sh, as make bench does).

Run: make bench   (or tools/isolated.sh .venv/bin/python bench/node.py)
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import re
import subprocess
import sys
import threading
import time

from machine import machine_line
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from slam_py.ros.common import TF_QOS
from slam_py.ros.sim_publisher import SyntheticScanPublisher
from tf2_msgs.msg import TFMessage

EXE = Path(sys.prefix) / 'lib' / 'slam_py'


def _family(pid: int) -> list[int]:
    """Return the process and its children (the node's iSAM2 process, solver_process)."""
    children = []
    for stat in Path('/proc').glob('[0-9]*/stat'):
        try:
            if int(stat.read_text().rsplit(')', 1)[1].split()[1]) == pid:
                children.append(int(stat.parent.name))
        except (OSError, ValueError, IndexError):  # gone meanwhile
            continue
    return [pid] + children


def _proc_times(pid: int) -> float:
    """Return user + system CPU seconds of a process and its children."""
    total = 0
    for member in _family(pid):
        fields = Path(f'/proc/{member}/stat').read_text().rsplit(')', 1)[1].split()
        total += int(fields[11]) + int(fields[12])
    return total / os.sysconf('SC_CLK_TCK')


def _peak_rss_mb(pid: int) -> float:
    """Return the peak resident memory of a process plus its children's, MB."""
    total = 0
    for member in _family(pid):
        status = Path(f'/proc/{member}/status').read_text()
        total += int(re.search(r'VmHWM:\s+(\d+)', status).group(1))
    return total / 1024


def run(mode: str, seconds: float, rate: float, solver_process: bool) -> dict:
    """Run one node process against the publisher; return its measurements."""
    proc = subprocess.Popen([str(EXE / f'{mode}_slam_toolbox_node'), '--ros-args', '-p',
                             'map_update_interval:=2.0', '-p',
                             f'solver_process:={str(solver_process).lower()}'],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = rclpy.context.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    updates: dict[float, float] = {}
    listener = rclpy.create_node('bench_listener', context=context)

    def on_tf(msg):
        now = time.monotonic()
        for t in msg.transforms:
            if t.header.frame_id == 'map':
                stamp = round(t.header.stamp.sec + t.header.stamp.nanosec * 1e-9 - 0.2, 6)
                updates.setdefault(stamp, now)

    listener.create_subscription(TFMessage, '/tf', on_tf, TF_QOS)
    time.sleep(3.0)  # let the node start and compile its kernels' cache
    pub = SyntheticScanPublisher(context=context, parameter_overrides=[
        Parameter('lidar', value='270'), Parameter('rate_hz', value=rate),
        Parameter('loop', value=True)])
    for node in (listener, pub):
        executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    cpu0, wall0 = _proc_times(proc.pid), time.monotonic()
    time.sleep(seconds)
    cpu1, wall1 = _proc_times(proc.pid), time.monotonic()
    peak = _peak_rss_mb(proc.pid)
    executor.shutdown(timeout_sec=2.0)
    pub.destroy_node()
    listener.destroy_node()
    context.try_shutdown()
    proc.terminate()
    output = proc.communicate(timeout=30)[0]
    match = re.search(r'slam_py stats: (\{.*\})', output)
    stats = json.loads(match.group(1)) if match else {}
    latencies = [updates[s] - pub.wall_times[s] for s in updates if s in pub.wall_times]
    return {'mode': mode, 'solver': 'process' if solver_process else 'here', 'stats': stats,
            'wall': wall1 - wall0, 'cpu': cpu1 - cpu0,
            'peak_mb': peak, 'latency': np.array(latencies), 'published': pub.index}


def main() -> None:
    """Run async and sync and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--seconds', type=float, default=30.0, help='load time per mode')
    parser.add_argument('--rate', type=float, default=40.0, help='scan rate (Hz)')
    parser.add_argument('--solver', choices=('process', 'here', 'both'), default='both',
                        help="solver_process: iSAM2 in the node's child process, in the "
                             "node's process, or both, side by side")
    args = parser.parse_args()
    solvers = {'process': (True,), 'here': (False,), 'both': (True, False)}[args.solver]
    rows = [run(mode, args.seconds, args.rate, solver)
            for mode in ('async', 'sync') for solver in solvers]
    print(machine_line(__file__))
    print(f'# 1081-beam 270 deg scans at {args.rate:g} Hz for {args.seconds:g} s per mode; '
          'latency: scan published -> map -> odom carrying its stamp')
    print('| mode  | iSAM2   | published | received/s | processed/s | mapped | dropped | '
          'latency p50 ms | p95 ms | CPU % | peak MB |')
    print('|-------|---------|-----------|------------|-------------|--------|---------|'
          '----------------|--------|-------|---------|')
    for r in rows:
        s, wall, lat = r['stats'], r['wall'], r['latency']
        dropped = sum(v for k, v in s.items() if k.startswith('scans_dropped'))
        p50 = f'{np.median(lat) * 1e3:.1f}' if lat.size else '-'
        p95 = f'{np.percentile(lat, 95) * 1e3:.1f}' if lat.size else '-'
        print(f"| {r['mode']:5s} | {r['solver']:7s} | {r['published']:9d} | "
              f"{s.get('scans_received', 0) / wall:10.1f} | "
              f"{s.get('scans_processed', 0) / wall:11.1f} | {s.get('scans_accepted', 0):6d} | "
              f'{dropped:7d} | {p50:>14s} | {p95:>6s} | {100 * r["cpu"] / wall:5.0f} | '
              f"{r['peak_mb']:7.0f} |")


if __name__ == '__main__':
    main()
