"""The slam_py command line: slam_py <subcommand>."""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import math
import os
from pathlib import Path
import sys

from slam_py import __version__
from slam_py.errors import InputError, run_guarded
from slam_py.fileio.bags import BagReader, write_recording
from slam_py.fileio.logs import LogFormatError, LogStats, read_log
from slam_py.params import load_params, SlamParams, specs_by_group

PACKAGE_ROOT = Path(__file__).resolve().parent.parent
TEXT_LOG_SUFFIXES = ('.clf', '.log', '.txt', '.dat')
RECORDINGS = ('a rosbag2 recording (folder, or its .mcap or .db3 file), a ROS 1 .bag, or a text '
              'laser log: CARMEN .clf/.log, DP-SLAM .log, MRPT .laser2d.txt, CoreSLAM .dat')
TEXT_LOGS = 'CARMEN .clf/.log, DP-SLAM .log, MRPT .laser2d.txt or CoreSLAM .dat'
EPILOG = ('Exit status: 0 done, 1 a runtime error (such as a full disk), 2 bad input or '
          'usage, 130 interrupted. An error is one line naming the file, topic or parameter; '
          '--debug adds the traceback.')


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
        if not params.map_file_name:
            raise InputError('--start-pose', 'is a pose in a saved map: give the map with '
                                             '--map (or map_file_name in --params)')
        params = params.replace(map_start_pose=tuple(args.start_pose))
    return params


def run_replay(path: Path, out: Path, params: SlamParams, *, scan_topic: str = '/scan',
               odom_topic: str | None = None, progress: bool = True, on_done=None) -> dict:
    """
    Replay a bag or a text log into out (localize it in mode localization); the report.

    :param on_done: mapping only: called with the Mapper and the report at the end.
    """
    extra = {}
    if params.mode == 'localization':
        from slam_py.localize import localize_replay as replay
        if on_done is not None:
            raise InputError('mode', 'a localization replay cannot be measured (mapping only)')
    else:
        from slam_py.replay import replay
        extra = {'on_done': on_done} if on_done is not None else {}
    if path.is_file() and path.suffix in TEXT_LOG_SUFFIXES:
        stats = LogStats()
        records = list(read_log(path, stats))
        if not params.use_odometry:
            records = [dataclasses.replace(r, odom_pose=None) for r in records]
        report = replay(records, out, params=params, source=str(path), total=len(records),
                        progress=progress, unreadable_lines=stats.bad_lines, **extra)
        return report
    with BagReader(path, scan_topic=scan_topic, odom_topic=odom_topic,
                   odom_frame=params.odom_frame, base_frame=params.base_frame,
                   use_odometry=params.use_odometry,
                   tolerance=params.transform_timeout) as reader:
        total = reader.contents.counts.get(scan_topic)
        return replay(reader.records(), out, params=params, source=str(path), total=total,
                      progress=progress, reader_skips=reader.skipped,
                      message_counts=reader.message_counts, **extra)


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
    if report.get('messages_lost'):
        print(f"{report['messages_lost']} messages the recording lists could not be read "
              "(damaged): see the warnings and 'messages' in report.json")


def _cmd_replay(args: argparse.Namespace) -> int:
    """Replay a recording into map, picture, trajectory, pose graph and report."""
    out = Path(args.out)
    if len(args.bag) > 1 or args.ray:
        return _replay_many(args, out)
    report = run_replay(Path(args.bag[0]), out, _params_of(args), scan_topic=args.scan_topic,
                        odom_topic=args.odom_topic, progress=not args.no_progress)
    _print_report(report, out)
    return 130 if report['interrupted'] else 0


REPLAY_TASK = 'slam_py.cli:replay_task'
REPLAY_ROWS = '.slam_py-rows'


def replay_task(job) -> dict:
    """Replay one recording of a batch into its folder; the report without candidates."""
    from slam_py.tune import params_of_spec
    spec = job.spec
    report = run_replay(Path(spec['bag']), Path(spec['out']), params_of_spec(spec),
                        scan_topic=spec['scan_topic'], odom_topic=spec['odom_topic'],
                        progress=False)
    loops = report.get('loop_closures')
    if loops is not None:
        report['loop_closures'] = {k: v for k, v in loops.items()
                                   if k not in ('candidates', 'pruned_edges')}
    return report


def _replay_many(args: argparse.Namespace, out: Path) -> int:
    """Replay several recordings, one folder each, through the batch runner."""
    from slam_py.batch import Job, RowRecords, run_batch
    from slam_py.fileio.outputs import OutputSet, write_json
    from slam_py.tune import labels, replay_spec
    _params_of(args)  # the parameters are checked once, before any run
    overrides = {}
    if args.map:
        overrides['map_file_name'] = str(Path(args.map).resolve())
    if args.start_pose:
        overrides['map_start_pose'] = list(args.start_pose)
    bags = [Path(b) for b in args.bag]
    outputs = OutputSet(out, ['replays.json'])
    jobs = []
    for bag, label in zip(bags, labels(bags)):
        spec = replay_spec(bag, out / label, params_file=args.params, overrides=overrides,
                           scan_topic=args.scan_topic, odom_topic=args.odom_topic,
                           no_odometry=args.no_odometry)
        jobs.append(Job(label, REPLAY_TASK, spec, args.timeout))
    rows = run_batch(jobs, records=RowRecords(out / REPLAY_ROWS), workers=_workers(args),
                     ray_address=args.ray, progress=not args.no_progress)
    failed = 0
    for row in rows:
        report = row['result']
        if report is None:
            failed += 1
            print(f"{row['key']}: {row['status']}: {row['error']}")
            continue
        loops = report.get('loop_closures', {})
        print(f"{row['key']}: {report['scans_read']} scans read, "
              f"{report.get('scans_accepted', report.get('scans_localized'))} used, "
              f"{loops.get('accepted', 0)} loop closures, {report['wall_s']:.1f} s"
              + (' (recorded before)' if row.get('skipped') else ''))
    with outputs:
        write_json(outputs.staging / 'replays.json', rows)
    print(f'outputs in {out}/<recording>/; {len(rows) - failed} of {len(rows)} replays done'
          + (f', {failed} failed' if failed else ''))
    return 1 if failed else 0


def _workers(args: argparse.Namespace) -> int:
    return args.jobs if args.jobs else max(1, os.cpu_count() or 1)


def _cmd_tune(args: argparse.Namespace) -> int:
    """Replay recordings over a grid of parameter values; say which values changed what."""
    from slam_py.tune import parse_vary, tune
    varied = parse_vary(args.vary)
    out = Path(args.out)
    found = tune([Path(b) for b in args.bag], varied, out, params_file=args.params,
                 ground_truth=args.ground_truth, workers=_workers(args), ray_address=args.ray,
                 progress=not args.no_progress, timeout_s=args.timeout,
                 scan_topic=args.scan_topic, odom_topic=args.odom_topic,
                 no_odometry=args.no_odometry)
    for line in found['summary']:
        print(line)
    print(f'{len(found["lines"])} runs: {out}/results.csv, results.json, summary.txt, '
          + ', '.join(f'plot_{n}.png' for n in varied))
    return 0


def _cmd_explain(args: argparse.Namespace) -> int:
    """Say why a replay's loop candidates were accepted or refused, gate by gate."""
    from slam_py.explain import explain, read_report
    report, folder = read_report(args.report)
    for line in explain(report, folder, shown=1 << 30 if args.all else 8):
        print(line)
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    """Convert a text laser log into a rosbag2 (or ROS 1) recording."""
    stats = LogStats()
    records = read_log(args.log, stats)
    first = next(records, None)
    if first is None:
        raise LogFormatError(args.log, f'no readable scan ({len(stats.bad_lines)} unreadable '
                             'lines); nothing written')
    count = write_recording(args.out, itertools.chain([first], records), storage=args.storage)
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
    count = play(args.bag, rate=args.rate, delay=args.delay, wait_for=tuple(args.wait_for))
    print(f'{count} messages published')
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    """Replay the bundled MIT CSAIL recording into ./slam_py_demo/ and say where it went."""
    out = Path(args.out)
    report = run_replay(demo_recording(), out, SlamParams(), progress=not args.no_progress)
    _print_report(report, out)
    print(f'the map picture: {(out / "map.png").resolve()}')
    return 0


def _number(text: str, *, zero_ok: bool) -> float:
    """Parse a finite number that is positive (or zero, with zero_ok)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and (value > 0.0 or (zero_ok and value == 0.0))):
        msg = f'{text!r} is not a {"non-negative" if zero_ok else "positive"} number'
        raise argparse.ArgumentTypeError(msg)
    return value


def _rate(text: str) -> float:
    """Parse --rate: a positive, finite speed factor."""
    return _number(text, zero_ok=False)


def _seconds(text: str) -> float:
    """Parse a duration in seconds: finite, zero or more."""
    return _number(text, zero_ok=True)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's help with defaults, except where none is worth showing or help has one."""

    def _get_help_string(self, action):
        text = action.help or ''
        default = action.default
        if '(default' in text or default is None or default is False or default == [] \
                or default == argparse.SUPPRESS:
            return text
        return super()._get_help_string(action)


def _positive_int(text: str) -> int:
    """Parse a count of at least 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        msg = f'{text!r} is not a whole number of at least 1'
        raise argparse.ArgumentTypeError(msg)
    return value


def _batch_options(cmd: argparse.ArgumentParser) -> None:
    """Add the batch runner's options: workers, Ray, the time limit of a run."""
    cmd.add_argument('--jobs', type=_positive_int, default=None, metavar='N',
                     help='runs at once: local worker processes, or the CPUs of --ray local '
                          '(default: one per CPU)')
    cmd.add_argument('--ray', metavar='ADDRESS',
                     help='run on a Ray cluster (its address, such as auto or '
                          "ray://host:10001), or 'local' to start Ray here; the recordings "
                          'and --out must be at the same paths on every node')
    cmd.add_argument('--timeout', type=_rate, default=3600.0, metavar='SECONDS',
                     help='time limit of one run; a run past it is a row with its error')


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of every subcommand."""
    formatter = _HelpFormatter
    parser = argparse.ArgumentParser(prog='slam_py', description=__doc__, epilog=EPILOG,
                                     formatter_class=formatter)
    parser.add_argument('--version', action='version', version=f'%(prog)s {__version__}')
    parser.add_argument('--debug', action='store_true',
                        help='print the traceback of an error after its one line')
    sub = parser.add_subparsers(dest='command', required=True)

    def command(name: str, text: str) -> argparse.ArgumentParser:
        cmd = sub.add_parser(name, help=text, description=text, epilog=EPILOG,
                             formatter_class=formatter)
        cmd.add_argument('--debug', action='store_true', default=argparse.SUPPRESS,
                         help='print the traceback of an error after its one line')
        return cmd

    check = command('params', 'validate a parameter YAML and print every value')
    check.add_argument('yaml', help='a slam_py or slam_toolbox parameter file (ROS 2 YAML)')
    check.add_argument('--node-name', default='slam_toolbox', help='node whose section is read')
    check.set_defaults(func=_cmd_params)

    rep = command('replay', 'map a recording offline into map.pgm, map.yaml, map.png, '
                            'trajectory.tum, posegraph.npz and report.json')
    rep.add_argument('bag', nargs='+', help=RECORDINGS + '; with several, each goes to its '
                                                         'own subfolder of --out, in parallel')
    rep.add_argument('--params', help='slam_toolbox-style parameter YAML (default: the '
                                      'online_async defaults)')
    rep.add_argument('--out', default='slam_py_out', help='output folder')
    rep.add_argument('--scan-topic', default='/scan', help='LaserScan or MultiEchoLaserScan '
                                                           'topic (recordings only)')
    rep.add_argument('--odom-topic', help='nav_msgs/Odometry topic (default: odom -> '
                                          'base_frame on /tf)')
    rep.add_argument('--no-odometry', action='store_true', help='map without odometry')
    rep.add_argument('--no-progress', action='store_true', help='no progress bar')
    rep.add_argument('--map', help='saved pose graph (.npz) to start on: map_file_name; '
                                   'with mode localization the recording is localized on it')
    rep.add_argument('--start-pose', type=float, nargs=3, metavar=('X', 'Y', 'THETA'),
                     help='where the robot starts in the saved map: map_start_pose')
    _batch_options(rep)
    rep.set_defaults(func=_cmd_replay)

    tun = command('tune', 'replay recordings over a grid of parameter values and say which '
                          'values changed the loop closures and the trajectory')
    tun.add_argument('bag', nargs='+', help=RECORDINGS)
    tun.add_argument('--params', help='base parameter YAML (default: the online_async '
                                      'defaults)')
    tun.add_argument('--vary', action='append', required=True, metavar='NAME=V1,V2',
                     help='a parameter and its values; repeat for more (the full grid runs)')
    tun.add_argument('--ground-truth', nargs='+', metavar='TUM',
                     help='true trajectories (TUM: stamp x y z qx qy qz qw), one per '
                          'recording in order: ATE and 1 m relative error')
    tun.add_argument('--out', default='slam_py_tune', help='output folder')
    tun.add_argument('--scan-topic', default='/scan', help='LaserScan topic')
    tun.add_argument('--odom-topic', help='nav_msgs/Odometry topic (default: /tf)')
    tun.add_argument('--no-odometry', action='store_true', help='map without odometry')
    tun.add_argument('--no-progress', action='store_true', help='no progress bar')
    _batch_options(tun)
    tun.set_defaults(func=_cmd_tune)

    why = command('explain', 'say why a replay closed its loops or did not: per gate, the '
                             'values measured, the thresholds and the parameter to change')
    why.add_argument('report', help="a replay's report.json (or its output folder)")
    why.add_argument('--all', action='store_true', help='list every refused candidate '
                                                        '(default: 8 per gate)')
    why.set_defaults(func=_cmd_explain)

    conv = command('convert', 'convert a text laser log into a recording')
    conv.add_argument('log', help=f'a text laser log: {TEXT_LOGS}')
    conv.add_argument('--out', required=True, help='the recording to write (must not exist)')
    conv.add_argument('--storage', choices=('mcap', 'sqlite3', 'ros1'), default='mcap',
                      help='rosbag2 mcap or sqlite3, or a ROS 1 bag')
    conv.set_defaults(func=_cmd_convert)

    player = command('play', 'publish a rosbag2 recording on ROS topics with /clock')
    player.add_argument('bag', help='a rosbag2 recording (folder, or its .mcap or .db3 file)')
    player.add_argument('--rate', type=_rate, default=1.0, help='playback speed factor')
    player.add_argument('--delay', type=_seconds, default=0.5,
                        help='seconds for subscribers to connect before the first message')
    player.add_argument('--wait-for', action='append', default=[], metavar='TOPIC',
                        help='wait (up to 30 s) until TOPIC has a subscriber before the delay; '
                             'may be given more than once')
    player.set_defaults(func=_cmd_play)

    demo = command('demo', 'replay the bundled MIT CSAIL recording')
    demo.add_argument('--out', default='slam_py_demo', help='output folder')
    demo.add_argument('--no-progress', action='store_true', help='no progress bar')
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; any error ends as one line on stderr and a non-zero status."""
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    args = build_parser().parse_args(argv)
    return run_guarded(lambda: args.func(args), debug=args.debug)


if __name__ == '__main__':
    sys.exit(main())
