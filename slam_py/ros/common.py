"""
What every slam_py executable shares on ROS: TF and map QoS, and the spin helper.

Kept apart from the SLAM node so that the small executables (play, the synthetic publisher)
start without the SLAM core: nothing here imports numba or gtsam.
"""

from __future__ import annotations

from contextlib import contextmanager
import os
import re
import sys
import tempfile
import traceback

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from slam_py.errors import debug_requested, InputError
from slam_py.params import ParameterError, read_parameter_document

TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
TF_STATIC_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL,
                           history=HistoryPolicy.KEEP_LAST)
MAP_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def ros_arguments(args: list[str]) -> list[str]:
    """Return the arguments between --ros-args and the next -- (or the end), every group."""
    found, inside = [], False
    for arg in args:
        if arg == '--ros-args':
            inside = True
        elif arg == '--':
            inside = False
        elif inside:
            found.append(arg)
    return found


def check_parameter_files(args: list[str]) -> None:
    """
    Read every --params-file with slam_py's reader, which names the file and the problem.

    rcl's own error for an unreadable file is a traceback-shaped message naming C sources;
    this runs first so that such a file gets one clear line (ParameterError).
    """
    ros = ros_arguments(args)
    for flag, value in zip(ros, ros[1:]):
        if flag == '--params-file':
            read_parameter_document(value)


def _rcl_problem(err: Exception) -> InputError:
    """Turn rcl's initialisation error into one line naming the parameter file if it can."""
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    text = re.sub(r', at [^,]*:\d+', '', text)  # rcl's C source locations
    text = text.replace('failed to initialize rcl: ', '')
    found = re.search(r"'--params-file ([^']*)'\.? *(?:Error: )?(.*)", text)
    if found:
        return InputError(found.group(1), 'rcl cannot parse the parameter file: '
                          + (found.group(2) or text))
    return InputError('ROS arguments', f'rcl refused them: {text}')


class _Held:
    drop = False


@contextmanager
def _stderr_held():
    """
    Hold back what C code writes to stderr meanwhile; pass it on unless told to drop it.

    rcl logs its own line before rclpy raises on a file it cannot parse.
    """
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable stderr: nothing to hold
        yield _Held()
        return
    held = _Held()
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield held
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            text = capture.read()
            if text and not held.drop:
                sys.stderr.flush()
                os.write(2, text)


def spin_until_shutdown(make_node, args: list[str] | None = None, *,
                        debug: bool | None = None) -> int:
    """
    Run one node the rclpy way (Humble to Jazzy) until shut down; return the exit status.

    The --params-file files are read first (one line naming a file rcl could not parse),
    then rclpy.init, spin, destroy and try_shutdown whatever happened. A bad parameter file
    or value, or ROS arguments rcl refuses, end with one line and status 2 (the traceback
    too with debug, which defaults to --debug or SLAM_PY_DEBUG); an error while the node
    runs is not a refusal to start and propagates (the entry points' run_guarded makes it
    one line). rclpy's MultiThreadedExecutor costs more than it gives here: callbacks only
    store messages, and scans and maps have threads of their own.
    """
    argv = sys.argv if args is None else args
    debug = debug_requested(argv) if debug is None else debug
    try:
        check_parameter_files(argv)
        with _stderr_held() as held:
            try:
                rclpy.init(args=args)
            except Exception as err:  # rclpy's RCLError: a file or argument rcl refuses
                held.drop = not debug  # rcl's own '[ERROR] [rcl]: ...' line: ours replaces it
                raise _rcl_problem(err) from err
    except InputError as err:
        return _refuse(err, debug)
    node = None
    try:
        try:
            node = make_node()
        except (ParameterError, ValueError) as err:
            return _refuse(err, debug)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _refuse(err: Exception, debug: bool) -> int:
    """Print why the node does not start, in one line (and the traceback with debug)."""
    if debug:
        traceback.print_exception(err, file=sys.stderr)
    print(f'slam_py: refusing to start: {err}', file=sys.stderr)
    return 2
