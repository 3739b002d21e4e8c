"""
Cut the small excerpts in test/data/ from the full recordings (see test/data/README.md).

Run from the repository root with the datasets beside it:
`.venv/bin/python tools/make_test_data.py ../shared/datasets`. The tests never need the
full recordings; this script only documents how the excerpts were made.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rosbags.rosbag1 import Reader, Writer

OUT = Path(__file__).resolve().parent.parent / 'test' / 'data'
SCANS = 10  # scans kept from the start of each text log
BAG_SECONDS = 16.0  # of the hand-held ROS 1 bag


def head_lines(source: Path, target: Path, keep, scans: int = SCANS, tail: int = 0) -> None:
    """Copy the lines before and including the first `scans` scan lines, then the last lines."""
    lines = source.read_bytes().splitlines(keepends=True)
    out, count = [], 0
    for line in lines:
        if count == scans:
            break
        out.append(line)
        count += bool(keep(line))
    out.extend(lines[len(lines) - tail:] if tail else [])
    target.write_bytes(b''.join(out))


def cut_bag(source: Path, target: Path, seconds: float) -> None:
    """Copy the first seconds of a ROS 1 bag, messages untouched, bz2-compressed."""
    target.unlink(missing_ok=True)
    with Reader(source) as reader:
        writer = Writer(target)
        writer.set_compression(Writer.CompressionFormat.BZ2)
        with writer:
            links = {c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data,
                                                 md5sum=c.digest)
                     for c in reader.connections}
            for connection, timestamp, raw in reader.messages():
                if timestamp - reader.start_time > seconds * 1e9:
                    break
                writer.write(links[connection.id], timestamp, raw)


def main() -> None:
    """Write every excerpt."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('datasets', type=Path)
    root = parser.parse_args().datasets
    OUT.mkdir(parents=True, exist_ok=True)
    head_lines(root / 'mit-csail' / 'mit-csail.clf', OUT / 'mit-csail-head.clf',
               lambda line: line.startswith(b'FLASER'))
    head_lines(root / 'dpslam_duke' / 'loop5.log', OUT / 'duke-loop5-head.log',
               lambda line: line.startswith(b'Laser'))
    head_lines(root / 'mrpt_malaga' / 'sena_one_loop.laser2d.txt',
               OUT / 'malaga-sena-head.laser2d.txt', lambda line: line.startswith(b'LASER2D'))
    head_lines(root / 'coreslam_mines' / 'exp1.dat', OUT / 'mines-exp1-head.dat', bytes.strip)
    # test_lab*: the file name tells the reader the right wheel counts backwards; the
    # recording's last line is cut short, and the excerpt keeps it.
    head_lines(root / 'coreslam_mines' / 'test_lab.dat', OUT / 'test_lab-head.dat',
               bytes.strip, tail=1)
    cut_bag(root / 'scan_tools_demo' / 'laser_scan_matcher_demo.bag',
            OUT / 'handheld-head.bag', BAG_SECONDS)


if __name__ == '__main__':
    main()
