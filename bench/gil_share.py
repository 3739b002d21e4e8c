"""
Who holds the GIL in the live node: a sampling profile of bench/scale.py's live part.

The node's threads (scans, loop closer, map builder, rclpy's executor) share one
interpreter: numba kernels release the GIL, everything else (numpy calls, Python, rclpy
message handling) holds it, and a thread that gives it up for a kernel waits to take it
back from whichever thread holds it then. This runs the live part (the SLAM node fed a
street walk as fast as it keeps up, its feeder in a process of its own) under py-spy
(`record --gil --threads`: only samples where a thread holds the GIL), from the node's
start to the end of the run, and prints per thread its share of the wall time holding the
GIL and the GIL milliseconds per scan fed, then the scan thread's functions that hold it
longest (inclusive). py-spy counts a sample for the thread that last took the GIL, so a
thread inside a kernel still counts until another thread takes the GIL from it: the
figures are upper bounds, for comparing two versions of the code side by side.

py-spy is one of the benchmarks' requirements (bench/requirements.txt, `make bench`). Run
it through tools/isolated.sh, so that nothing leaves this machine:

    tools/isolated.sh .venv/bin/python bench/gil_share.py [--live-nodes N] [--rate HZ]
"""

from __future__ import annotations

import argparse
from collections import Counter
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

from machine import machine_line

THREADS = ('slam_py_scans', 'slam_py_loops', 'slam_py_map', '(spin)', 'MainThread')
NAMES = {'slam_py_scans': 'scan worker', 'slam_py_loops': 'loop closer',
         'slam_py_map': 'map builder', '(spin)': "rclpy's executor",
         'MainThread': 'main (the bench)'}


def read_samples(path: str) -> list[tuple[list[str], int]]:
    """Return py-spy raw (collapsed) stacks: (frames, thread name first; count)."""
    samples = []
    with open(path, encoding='utf-8') as stream:
        for line in stream:
            stack, _, count = line.rstrip('\n').rpartition(' ')
            if stack:
                samples.append((stack.split(';'), int(count)))
    return samples


def thread_of(frames: list[str]) -> str:
    """Return which of THREADS a stack's first frame names, or 'other'."""
    return next((t for t in THREADS if t in frames[0]), 'other')


def function_of(frame: str) -> str:
    """Return 'function (file)' of a py-spy frame 'function (path:line)'."""
    match = re.match(r'(.*?) \((.*?)(?::\d+)?\)$', frame)
    if not match:
        return frame
    return f'{match.group(1)} ({os.path.basename(match.group(2))})'


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--live-nodes', type=int, default=4000)
    parser.add_argument('--rate', type=int, default=200, help='samples a second')
    parser.add_argument('--top', type=int, default=15, help="the scan thread's functions shown")
    args = parser.parse_args()
    spy = shutil.which('py-spy') or os.path.join(os.path.dirname(sys.executable), 'py-spy')
    if not os.path.exists(spy):
        print('bench/gil_share.py: py-spy is not installed '
              '(pip install -r bench/requirements.txt)', file=sys.stderr)
        return 2
    here = os.path.dirname(os.path.abspath(__file__))
    command = [sys.executable, os.path.join(here, 'scale.py'), '--part', 'live',
               '--live-nodes', str(args.live_nodes), '--live-seconds', '900',
               '--solver', 'process']
    child = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
    lines = []
    with tempfile.TemporaryDirectory() as folder:
        raw = os.path.join(folder, 'gil.txt')
        spying = None
        for line in child.stdout:
            lines.append(line)
            if spying is None and 'node up' in line:  # from here to the end of the run
                spying = subprocess.Popen([spy, 'record', '-p', str(child.pid), '--gil',
                                           '--threads', '--rate', str(args.rate), '-f', 'raw',
                                           '-o', raw], stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL)
                began = time.perf_counter()
        child.wait()
        if spying is None:
            print(''.join(lines[-20:]), file=sys.stderr)
            print('bench/gil_share.py: the live part never started its node', file=sys.stderr)
            return 1
        spying.wait(timeout=60)
        wall = time.perf_counter() - began
        samples = read_samples(raw)
    fed = next((re.search(r'(\d+) scans fed in (\d+) s', line) for line in lines
                if 'scans fed in' in line), None)
    if child.returncode != 0 or fed is None:
        print(''.join(lines[-20:]), file=sys.stderr)
        print(f'bench/gil_share.py: the live part failed (exit {child.returncode})',
              file=sys.stderr)
        return 1
    scans, feed_seconds = int(fed.group(1)), int(fed.group(2))
    per_thread = Counter()
    inclusive = Counter()
    for frames, count in samples:
        thread = thread_of(frames)
        per_thread[thread] += count
        if thread == 'slam_py_scans':
            for function in {function_of(f) for f in frames[1:]}:
                inclusive[function] += count
    source = os.path.dirname(os.path.dirname(__import__('slam_py').__file__))
    print(machine_line(__file__, f'; slam_py from {source}'))
    print(f'# live part: {args.live_nodes} nodes, {scans} scans fed in {feed_seconds} s; '
          f'py-spy --gil at {args.rate} Hz for {wall:.0f} s (node up to the end of the run, '
          f'its drain included): {sum(per_thread.values())} samples holding the GIL')
    print('| thread | GIL held, share of the wall time | GIL ms per scan fed |')
    print('|---|---|---|')
    for thread in THREADS + ('other',):
        held = per_thread[thread] / args.rate
        print(f'| {NAMES.get(thread, thread)} | {100 * held / wall:.1f} % | '
              f'{1e3 * held / scans:.2f} |')
    total = sum(per_thread.values()) / args.rate
    print(f'| all | {100 * total / wall:.1f} % | {1e3 * total / scans:.2f} |')
    print()
    print("| the scan thread's functions (inclusive) | share of its GIL samples | "
          'ms per scan fed |')
    print('|---|---|---|')
    scan_samples = max(per_thread['slam_py_scans'], 1)
    skip = ('Thread.', 'SlamToolboxNode._work ')
    shown = [(f, n) for f, n in inclusive.most_common() if not f.startswith(skip)]
    for function, count in shown[:args.top]:
        print(f'| {function} | {100 * count / scan_samples:.1f} % | '
              f'{1e3 * count / args.rate / scans:.2f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
