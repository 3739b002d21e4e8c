"""
Batch runs: many replays at once, in local worker processes or on a Ray cluster.

A batch is a list of :class:`Job`; each runs in a worker of its own (never in the process
that started the batch), and each ends as one row: its result, or its error in one line. A
job that raises, or runs past its time limit, is a row with that error; the rest of the
batch goes on. Each finished row is recorded as one JSON file (written atomically) in the
batch's record folder; a batch started again over the same folder skips the jobs whose
row is recorded with the same job description, so an interrupted sweep resumes where it
stopped. Rows that ended with an error are run again.

Backends (the same rows from both): ``local`` runs a concurrent.futures process pool
(spawn context) of ``workers`` processes; ``ray`` sends each job as a Ray task (one CPU
each) to the cluster at ``address``, or to a Ray instance started here with ``workers``
CPUs when the address is ``local`` (bound to loopback, usage statistics off). On a
cluster, every node must have slam_py installed and see the recordings and the output
folder at the same paths (a shared filesystem): the workers read and write them there.

The time limit is enforced inside the worker (an interval timer that raises in the job),
so a job stuck in Python code stops; a worker that dies outright (a crash of native code,
the out-of-memory killer) breaks the local pool: the jobs it held are run again, each
alone in a fresh worker, and the one that breaks that too is a row saying its worker died.
Every worker maps with one numba thread (WORKER_ENVIRONMENT, in its environment from its
start: the local pool's workers inherit it, Ray's get it through runtime_env): a batch's
parallelism is across runs, and two runs never fight over the cores for their threads.
"""

from __future__ import annotations

from concurrent.futures import as_completed, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
import hashlib
import importlib
import json
import logging
import multiprocessing
import os
from pathlib import Path
import signal
import sys
import threading
import time
from typing import Any, Callable, Iterable

from slam_py.errors import describe, InputError

_LOG = logging.getLogger(__name__)
STATUS_OK = 'ok'
STATUS_ERROR = 'error'
STATUS_TIMEOUT = 'timeout'
ROW_FORMAT = 'slam_py.batch.row/1'
# Every worker maps with one numba thread: runs in parallel, not threads within a run.
WORKER_ENVIRONMENT = {'NUMBA_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1'}
RAY_ENVIRONMENT = {'RAY_USAGE_STATS_ENABLED': '0'}


@dataclass(frozen=True)
class Job:
    """
    One replay of a batch: what to run and on what.

    :param key: unique in the batch; names the row's record file (letters, digits, -_.=).
    :param task: 'module:function' of a function of slam_py taking the job and returning a
        JSON-ready dict; imported in the worker, after the worker is configured.
    :param spec: what the job is (recording, parameters, ...), JSON-ready: a recorded row
        is reused only for a job with the same spec.
    :param timeout_s: the run's time limit (None: none).
    """

    key: str
    task: str
    spec: dict = field(default_factory=dict)
    timeout_s: float | None = None


class JobTimeout(BaseException):
    """A job ran past its time limit (a BaseException: no handler in the job keeps it)."""


def spec_hash(spec: dict) -> str:
    """Return a short stable hash of a job description (for keys and record names)."""
    text = json.dumps(spec, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _safe_key(key: str) -> str:
    bad = [c for c in key if not (c.isalnum() or c in '-_.=')]
    if not key or bad or key.startswith('.'):
        raise InputError(key, 'not a batch key: letters, digits and -_.= only')
    return key


# -- the worker side -----------------------------------------------------------------------

def _configure_worker() -> None:
    """Prepare a fresh worker: one numba thread, Ctrl-C left to the batch's process."""
    for name, value in WORKER_ENVIRONMENT.items():
        os.environ.setdefault(name, value)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.getLogger().setLevel(logging.ERROR)


def _raise_timeout(number, frame) -> None:
    raise JobTimeout


def _task(name: str) -> Callable[[Job], dict]:
    """Return the function a job names ('slam_py.module:function'; nothing else runs)."""
    module, _, function = name.partition(':')
    if not (module == 'slam_py' or module.startswith('slam_py.')) or not function:
        raise InputError(name, 'not a slam_py batch task')
    return getattr(importlib.import_module(module), function)


def run_job(job: Job) -> dict:
    """
    Run one job in this process and return its row (never raises, except SystemExit).

    The row holds the key, the spec, the status (ok, error or timeout), the error's one
    line, the task's result, the run's wall and CPU time (its task's modules imported
    first, not counted) and the worker's process id.
    """
    started, cpu = time.perf_counter(), time.process_time()
    timer = (job.timeout_s is not None and job.timeout_s > 0
             and threading.current_thread() is threading.main_thread())
    previous = None
    row = {'format': ROW_FORMAT, 'key': job.key, 'spec': job.spec, 'status': STATUS_OK,
           'error': None, 'result': None, 'pid': os.getpid()}
    try:
        task = _task(job.task)
        started, cpu = time.perf_counter(), time.process_time()
        if timer:
            previous = signal.signal(signal.SIGALRM, _raise_timeout)
            signal.setitimer(signal.ITIMER_REAL, float(job.timeout_s))
        try:
            row['result'] = task(job)
        finally:
            if timer:
                signal.setitimer(signal.ITIMER_REAL, 0.0)
                signal.signal(signal.SIGALRM, previous)
    except JobTimeout:
        row.update(status=STATUS_TIMEOUT, error=f'timed out after {job.timeout_s:g} s')
    except Exception as err:  # the job's error becomes its row
        row.update(status=STATUS_ERROR, error=describe(err)[0])
    row['elapsed_s'] = time.perf_counter() - started
    if timer and row['status'] == STATUS_OK and row['elapsed_s'] > job.timeout_s:
        # The alarm can be lost (raised where Python ignores exceptions: a finalizer, say);
        # a run past its limit is still a timeout row, not a result.
        row.update(status=STATUS_TIMEOUT, result=None,
                   error=f'timed out after {job.timeout_s:g} s')
    row['cpu_s'] = time.process_time() - cpu  # this process's CPU time over the run
    return row


def run_job_in_worker(job: Job) -> dict:
    """Run one job as a worker does: configured first (Ray tasks start here)."""
    _configure_worker()
    return run_job(job)


def error_row(job: Job, message: str, status: str = STATUS_ERROR) -> dict:
    """Return the row of a job that could not run to its end, for a reason in words."""
    return {'format': ROW_FORMAT, 'key': job.key, 'spec': job.spec, 'status': status,
            'error': message, 'result': None, 'pid': None, 'elapsed_s': None, 'cpu_s': None}


# -- records ---------------------------------------------------------------------------------

class RowRecords:
    """
    The record folder of a batch: one JSON file per finished row, each written atomically.

    :param folder: where the rows go (created on the first row).
    """

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = Path(folder)

    def path(self, key: str) -> Path:
        """Return the record file of a key."""
        return self.folder / f'{_safe_key(key)}.json'

    def load(self, job: Job) -> dict | None:
        """Return the recorded row of a job: finished, for the same spec; else None."""
        path = self.path(job.key)
        try:
            row = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        if (not isinstance(row, dict) or row.get('format') != ROW_FORMAT
                or row.get('status') != STATUS_OK
                or row.get('spec') != json.loads(json.dumps(job.spec, default=str))):
            return None
        return row

    def save(self, row: dict) -> None:
        """Record one row (atomically: a reader sees the old file or the new one)."""
        from slam_py.fileio.outputs import write_json
        write_json(self.path(row['key']), row)


# -- backends --------------------------------------------------------------------------------

def _progress(total: int, done: int, enabled: bool):
    if not enabled or not sys.stderr.isatty():
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=done, unit='run', dynamic_ncols=True)


@contextmanager
def _worker_environment():
    """Give the workers started meanwhile WORKER_ENVIRONMENT (spawn re-imports __main__)."""
    saved = {name: os.environ.get(name) for name in WORKER_ENVIRONMENT}
    os.environ.update(WORKER_ENVIRONMENT)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _run_local(jobs: list[Job], workers: int, emit: Callable[[dict], None]) -> None:
    """Run jobs in a spawn-context process pool; a broken pool's jobs go again, alone."""
    with _worker_environment():
        _run_pools(jobs, workers, emit)


def _run_pools(jobs: list[Job], workers: int, emit: Callable[[dict], None]) -> None:
    context = multiprocessing.get_context('spawn')
    suspects: list[Job] = []
    with ProcessPoolExecutor(max_workers=max(1, min(workers, len(jobs))), mp_context=context,
                             initializer=_configure_worker) as pool:
        futures = {pool.submit(run_job, job): job for job in jobs}
        try:
            for future in as_completed(futures):
                job = futures[future]
                try:
                    emit(future.result())
                except BrokenProcessPool:
                    suspects.append(job)
        except BaseException:
            for future in futures:
                future.cancel()
            _stop_workers(pool)
            raise
    for job in suspects:  # each alone: a pool it breaks holds no other job
        with ProcessPoolExecutor(max_workers=1, mp_context=context,
                                 initializer=_configure_worker) as pool:
            try:
                emit(pool.submit(run_job, job).result())
            except BrokenProcessPool:
                emit(error_row(job, 'its worker process died (a crash or the out-of-memory '
                                    'killer); see the system log'))


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Terminate a pool's worker processes (on Ctrl-C: their rows are not waited for)."""
    for process in list(getattr(pool, '_processes', {}).values()):
        process.terminate()


def ray_init(address: str, workers: int):
    """Connect to a Ray cluster, or start one here for address 'local'; return ray."""
    for name, value in RAY_ENVIRONMENT.items():
        os.environ.setdefault(name, value)
    try:
        import ray
    except ImportError:
        msg = "Ray is not installed: pip install 'slam_py[ray]' (or: pip install ray)"
        raise InputError('--ray', msg) from None
    if ray.is_initialized():
        return ray
    env = {'env_vars': dict(WORKER_ENVIRONMENT, **RAY_ENVIRONMENT)}
    try:
        if address == 'local':
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False,
                     _node_ip_address='127.0.0.1', runtime_env=env, configure_logging=False)
        else:
            ray.init(address=address, log_to_driver=False, runtime_env=env,
                     configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as err:
        first = next((line for line in str(err).splitlines() if line.strip()), '')
        raise InputError('--ray', f'cannot connect to Ray at {address}: {first}') from None
    return ray


def _run_ray(jobs: list[Job], address: str, workers: int,
             emit: Callable[[dict], None]) -> None:
    """Run jobs as Ray tasks (one CPU each); results are taken as they finish."""
    running = sys.modules.get('ray')  # a Ray this process runs already is used, left running
    started_here = address == 'local' and not (running is not None and running.is_initialized())
    ray = ray_init(address, workers)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_job_in_worker)
        refs = {remote.remote(job): job for job in jobs}
        try:
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1)
                for ref in done:
                    job = refs.pop(ref)
                    try:
                        emit(ray.get(ref))
                    except ray.exceptions.RayError as err:
                        first = next((line for line in str(err).splitlines() if line.strip()),
                                     type(err).__name__)
                        emit(error_row(job, f'the Ray task failed: {first}'))
        except BaseException:
            for ref in refs:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started_here:
            ray.shutdown()


def run_batch(jobs: Iterable[Job], *, records: RowRecords | None = None, workers: int = 1,
              ray_address: str | None = None, progress: bool = True,
              on_row: Callable[[dict], None] | None = None) -> list[dict]:
    """
    Run every job and return their rows, in the jobs' order.

    :param records: where rows are recorded; a recorded finished row is reused, not run.
    :param workers: local worker processes (or the CPUs of a Ray started here).
    :param ray_address: run on Ray: a cluster's address, or 'local' to start one here.
    :param on_row: called with each new row as it arrives (in the batch's process).
    """
    jobs = list(jobs)
    keys = [job.key for job in jobs]
    if len(set(keys)) != len(keys):
        dupes = sorted({k for k in keys if keys.count(k) > 1})
        raise InputError(dupes[0], 'two jobs of one batch have this key')
    for key in keys:
        _safe_key(key)
    rows: dict[str, dict] = {}
    todo = []
    for job in jobs:
        row = records.load(job) if records is not None else None
        if row is not None:
            row['skipped'] = True
            rows[job.key] = row
        else:
            todo.append(job)
    if rows:
        _LOG.info('%d of %d runs already recorded; running the other %d', len(rows),
                  len(jobs), len(todo))
    bar = _progress(len(jobs), len(rows), progress)
    failed = 0

    def emit(row: dict) -> None:
        nonlocal failed
        row['skipped'] = False
        rows[row['key']] = row
        if records is not None:
            records.save(row)
        failed += row['status'] != STATUS_OK
        if bar is not None:
            bar.set_postfix(failed=failed, refresh=False)
            bar.update(1)
        if on_row is not None:
            on_row(row)

    try:
        if todo:
            if ray_address:
                _run_ray(todo, ray_address, workers, emit)
            else:
                _run_local(todo, workers, emit)
    finally:
        if bar is not None:
            bar.close()
    return [rows[key] for key in keys]


def rows_as_dicts(rows: Iterable[dict]) -> list[dict[str, Any]]:
    """Return rows without the fields that differ between two runs of one batch."""
    volatile = ('pid', 'elapsed_s', 'cpu_s', 'skipped')
    return [{k: v for k, v in row.items() if k not in volatile} for row in rows]
