"""The slam_py command line: slam_py <subcommand>."""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path
import sys

from slam_py.fileio.bags import BagError, BagReader, write_recording
from slam_py.fileio.logs import LogFormatError, LogStats, read_log
from slam_py.fileio.posegraph import GraphFileError
from slam_py.params import load_params, ParameterError, SlamParams, specs_by_group

PACKAGE_ROOT = Path(__file__).resolve().parent.parent
TEXT_LOG_SUFFIXES = ('.clf', '.log', '.txt', '.dat')


def _cmd_params(args: argparse.Namespace) -> int:
    """Validate a parameter file and print every parameter with its value and range."""
    params = load_params(args.yaml, node_name=args.node_name)
    values = params.as_dict()
    for group, specs in specs_by_group().items():
        print(f'# {group}')
        for spec in specs:
            mark = '' if values[spec.name] == spec.default else '  (changed)'
            print(f'{spec.name:42s} {values[spec.name]!r:28s} {spec.allowed()}{mark}')
    return 0


def _params_of(args: argparse.Namespace) -> SlamParams:
    params = load_params(args.params) if args.params else SlamParams()
    if args.no_odometry:
        params = params.replace(use_odometry=False)
    if getattr(args, 'map', None):
        params = params.replace(map_file_name=args.map)
    if getattr(args, 'start_pose', None):
        params = params.replace(map_start_pose=tuple(args.start_pose))
    return params


def run_replay(path: Path, out: Path, params: SlamParams, *, scan_topic: str = '/scan',
               odom_topic: str | None = None, progress: bool = True) -> dict:
    """Replay a bag or a text log into out (localize it in mode localization); the report."""
    if params.mode == 'localization':
        from slam_py.localize import localize_replay as replay
    else:
        from slam_py.replay import replay
    if path.is_file() and path.suffix in TEXT_LOG_SUFFIXES:
        stats = LogStats()
        records = list(read_log(path, stats))
        if not params.use_odometry:
            records = [dataclasses.replace(r, odom_pose=None) for r in records]
        report = replay(records, out, params=params, source=str(path), total=len(records),
                        progress=progress)
        return report
    with BagReader(path, scan_topic=scan_topic, odom_topic=odom_topic,
                   odom_frame=params.odom_frame, base_frame=params.base_frame,
                   use_odometry=params.use_odometry,
                   tolerance=params.transform_timeout) as reader:
        total = reader.contents.counts.get(scan_topic)
        return replay(reader.records(), out, params=params, source=str(path), total=total,
                      progress=progress, reader_skips=reader.skipped)


def _print_report(report: dict, out: Path) -> None:
    if report.get('mode') == 'localization':
        timing = report['timing']['process_scan']
        print(f"{report['scans_read']} scans read, {report['scans_localized']} localized on "
              f"{report['map_file']}, lost {report['lost']} times, recovered "
              f"{report['recovered']}, {timing.get('median_ms', 0.0):.1f} ms per scan "
              f"(median), {report['wall_s']:.1f} s")
        print(f'outputs in {out}/: ' + ', '.join(report['outputs'].values()) + ', report.json')
        return
    loops = report['loop_closures']
    rtf = report['real_time_factor']
    print(f"{report['scans_read']} scans read, {report['scans_accepted']} mapped, "
          f"{loops['accepted']} loop closures ({loops['rejected']} candidates rejected), "
          f"{report['wall_s']:.1f} s" + (f', {rtf:.1f}x real time' if rtf else ''))
    print(f'outputs in {out}/: ' + ', '.join(report['outputs'].values()) + ', report.json')


def _cmd_replay(args: argparse.Namespace) -> int:
    """Replay a recording into map, picture, trajectory, pose graph and report."""
    out = Path(args.out)
    report = run_replay(Path(args.bag), out, _params_of(args), scan_topic=args.scan_topic,
                        odom_topic=args.odom_topic, progress=not args.no_progress)
    _print_report(report, out)
    return 130 if report['interrupted'] else 0


def _cmd_convert(args: argparse.Namespace) -> int:
    """Convert a text laser log into a rosbag2 (or ROS 1) recording."""
    stats = LogStats()
    count = write_recording(args.out, read_log(args.log, stats), storage=args.storage)
    print(f'{count} scans written to {args.out}'
          + (f'; {len(stats.bad_lines)} unreadable lines skipped' if stats.bad_lines else ''))
    return 0


def demo_recording() -> Path:
    """Return the bundled recording: in the source tree, or in the installed share folder."""
    source = PACKAGE_ROOT / 'data' / 'mit-csail'
    if source.exists():
        return source
    from ament_index_python.packages import get_package_share_directory
    return Path(get_package_share_directory('slam_py')) / 'data' / 'mit-csail'


def _cmd_play(args: argparse.Namespace) -> int:
    """Publish a rosbag2 recording on ROS topics with /clock."""
    from slam_py.ros.play import play
    count = play(args.bag, rate=args.rate)
    print(f'{count} messages published')
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    """Replay the bundled MIT CSAIL recording into ./slam_py_demo/ and say where it went."""
    out = Path(args.out)
    report = run_replay(demo_recording(), out, SlamParams(), progress=not args.no_progress)
    _print_report(report, out)
    print(f'the map picture: {(out / "map.png").resolve()}')
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of every subcommand."""
    parser = argparse.ArgumentParser(prog='slam_py', description=__doc__)
    sub = parser.add_subparsers(dest='command', required=True)
    check = sub.add_parser('params', help='validate a parameter YAML and print every value')
    check.add_argument('yaml', help='a slam_py or slam_toolbox parameter file')
    check.add_argument('--node-name', default='slam_toolbox', help='section to read')
    check.set_defaults(func=_cmd_params)

    rep = sub.add_parser('replay', help='map a recording offline into files')
    rep.add_argument('bag', help='rosbag2 folder or file (sqlite3, mcap), ROS 1 .bag, or a '
                                 'text log (.clf, .log, .txt)')
    rep.add_argument('--params', help='slam_toolbox-style parameter YAML')
    rep.add_argument('--out', default='slam_py_out', help='output folder')
    rep.add_argument('--scan-topic', default='/scan')
    rep.add_argument('--odom-topic', help='nav_msgs/Odometry topic instead of /tf')
    rep.add_argument('--no-odometry', action='store_true', help='map without odometry')
    rep.add_argument('--no-progress', action='store_true', help='no progress bar')
    rep.add_argument('--map', help='saved pose graph (.npz) to start on: map_file_name; '
                                   'with mode localization the recording is localized on it')
    rep.add_argument('--start-pose', type=float, nargs=3, metavar=('X', 'Y', 'THETA'),
                     help='where the robot starts in the saved map: map_start_pose')
    rep.set_defaults(func=_cmd_replay)

    conv = sub.add_parser('convert', help='convert a text laser log into a recording')
    conv.add_argument('log', help='CARMEN .clf/.log, DP-SLAM .log or MRPT .laser2d.txt')
    conv.add_argument('--out', required=True, help='the recording to write')
    conv.add_argument('--storage', choices=('mcap', 'sqlite3', 'ros1'), default='mcap')
    conv.set_defaults(func=_cmd_convert)

    player = sub.add_parser('play', help='publish a rosbag2 recording with /clock')
    player.add_argument('bag', help='rosbag2 folder or file (sqlite3, mcap)')
    player.add_argument('--rate', type=float, default=1.0, help='playback speed factor')
    player.set_defaults(func=_cmd_play)

    demo = sub.add_parser('demo', help='replay the bundled MIT CSAIL recording')
    demo.add_argument('--out', default='slam_py_demo')
    demo.add_argument('--no-progress', action='store_true')
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; errors in input end with a message and status 2."""
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ParameterError, BagError, LogFormatError, GraphFileError, OSError) as err:
        print(f'slam_py: {err}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
