"""
One error path for every slam_py executable: a refusal is one line naming what was wrong.

Every error slam_py explains is a SlamPyError built from a name (a file, a topic, a
parameter) and the problem in words; ``str()`` gives ``<name>: <problem>``. InputError is
for what the user gave (exit status 2), OutputError for a file slam_py could not write
(status 1; it is an OSError, so callers that handle OSError handle it too).
:func:`run_guarded` is the one top-level handler of the command line and the nodes: it
prints ``slam_py: <name>: <problem>`` on stderr and returns the exit status; with debug
the traceback follows. Pure Python: no rclpy.
"""

from __future__ import annotations

import os
import reprlib
import sys
import traceback
from typing import Callable

EXIT_RUNTIME = 1
EXIT_INPUT = 2
EXIT_INTERRUPTED = 130
DEBUG_HINT = '(--debug shows the traceback)'

_SHORT = reprlib.Repr()
_SHORT.maxstring = 60
_SHORT.maxother = 60
_SHORT.maxlist = _SHORT.maxtuple = _SHORT.maxdict = 6
_SHORT.maxlevel = 3


def shown(value, limit: int = 100) -> str:
    """Return a short repr of a value for a message (long or deep values are cut with ...)."""
    text = _SHORT.repr(value)
    return text if len(text) <= limit else text[:limit - 3] + '...'


class SlamPyError(Exception):
    """
    An error slam_py explains in one line, ``<name>: <problem>``.

    :param name: what was wrong (a file, topic or parameter), or the whole message when
        problem is None.
    :param problem: the problem in words.
    """

    exit_status = EXIT_RUNTIME

    def __init__(self, name, problem: str | None = None) -> None:
        if problem is None:
            self.name, self.problem = None, str(name)
            message = str(name)
        else:
            self.name, self.problem = os.fspath(name) if isinstance(name, os.PathLike) \
                else str(name), problem
            message = f'{self.name}: {problem}'
        super().__init__(message)


class InputError(SlamPyError, ValueError):
    """Something the user gave (a file, an argument, a parameter) that slam_py refuses."""

    exit_status = EXIT_INPUT


class OutputError(SlamPyError, OSError):
    """A file slam_py could not write; the message names it (not a temporary file)."""

    exit_status = EXIT_RUNTIME


def os_problem(err: OSError) -> str:
    """Return an OSError's problem in words, without errno numbers or Python reprs."""
    return err.strerror or str(err) or type(err).__name__


def describe(err: BaseException) -> tuple[str, int]:
    """Return the one line (without the program name) and the exit status for an error."""
    if isinstance(err, SlamPyError):
        return str(err), err.exit_status
    if isinstance(err, KeyboardInterrupt):
        return 'interrupted', EXIT_INTERRUPTED
    if isinstance(err, OSError):
        if err.filename is not None:
            return f'{os.fspath(err.filename)}: {os_problem(err)}', EXIT_INPUT
        return f'{os_problem(err)} {DEBUG_HINT}', EXIT_RUNTIME
    if isinstance(err, MemoryError):
        return f'out of memory {DEBUG_HINT}', EXIT_RUNTIME
    text = next((line.strip() for line in str(err).splitlines() if line.strip()), '')
    return (f'unexpected error: {type(err).__name__}' + (f': {text}' if text else '')
            + f' {DEBUG_HINT}', EXIT_RUNTIME)


def run_guarded(body: Callable[[], int], *, debug: bool = False, prog: str = 'slam_py') -> int:
    """
    Run body and return its exit status; any error ends as one line on stderr.

    :param debug: print the traceback after the line.
    """
    try:
        return body()
    except (Exception, KeyboardInterrupt) as err:  # the one place errors become lines
        line, status = describe(err)
        if debug and not isinstance(err, KeyboardInterrupt):
            traceback.print_exception(err, file=sys.stderr)
        print(f'{prog}: {line}', file=sys.stderr)
        return status


def debug_requested(argv: list[str] | None = None) -> bool:
    """Return whether --debug is among the arguments or SLAM_PY_DEBUG is set (not 0)."""
    argv = sys.argv[1:] if argv is None else argv
    env = os.environ.get('SLAM_PY_DEBUG', '')
    return '--debug' in argv or env not in ('', '0')
