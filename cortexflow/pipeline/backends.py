"""Execution backends: map a per-frame function over frames, streaming.

Every backend calls the same pure function ``func(frame) -> (values, diagnostics)``
on the same input arrays, so results are identical across backends. Frames are
produced lazily by ``get_frame(i)`` and consumed by ``on_result(i, values, diag)``
in the calling process as they finish (in any order); at most ``window`` frames
are in flight, so memory stays bounded however long the recording.
"""
from __future__ import annotations

import concurrent.futures as cf
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import deque

from ..utils import Registry, check_option, progress_bar

__all__ = ["BACKENDS", "run_frames", "default_workers"]

#: where frames run; results are identical on every backend
BACKENDS = Registry("backend", [
    ("serial", None, "one frame after another in this process"),
    ("processes", None, "a pool of local worker processes"),
    ("dask", None, "a Dask cluster (a local one, or the scheduler the operator names)"),
])


def default_workers() -> int:
    """Number of usable CPU cores."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def run_frames(func, get_frame, todo, on_result, *, backend="serial", workers=None, scheduler=None,
               window=None, quiet=False, total=None, desc="frames"):
    """Compute ``func(get_frame(i))`` for every ``i`` in ``todo`` and hand each result to ``on_result``.

    Parameters
    ----------
    func : callable
        ``func(frame) -> (values, diagnostics)``; must be picklable for the
        ``processes`` and ``dask`` backends (a module-level function or an
        instance of a module-level class).
    get_frame : callable
        ``get_frame(i) -> ndarray``, called in this process just before frame
        ``i`` is submitted.
    todo : sequence of int
        Frame indices to compute.
    on_result : callable
        ``on_result(i, values, diagnostics)``, called in this process.
    backend : {'serial', 'processes', 'dask'}
    workers : int, optional
        Worker processes (default: the number of cores). For ``dask`` without a
        ``scheduler``, the size of the LocalCluster.
    scheduler : str or distributed.Client, optional
        Address of a running Dask scheduler (``tcp://host:8786``) or a Client.
    window : int, optional
        Frames in flight at once (default ``2 * workers``).
    quiet : bool
        No progress bar (by default one is shown when the package logger is at INFO
        and stderr is a terminal; see :func:`cortexflow.set_log_level`).
    total : int, optional
        Total frame count for the progress bar (default ``len(todo)``).
    """
    todo = [int(i) for i in todo]
    check_option("backend", backend, BACKENDS.names)
    total = len(todo) if total is None else int(total)
    # one frame: the flow's own bar (its steps) says how far it is
    bar = progress_bar(total, desc, "frame", initial=total - len(todo), show=False if quiet or total == 1 else None)
    try:
        if not todo:
            return
        if backend == "serial":
            for i in todo:
                values, diag = func(get_frame(i))
                on_result(i, values, diag)
                bar.update()
            return
        workers = int(workers or default_workers())
        window = int(window or 2 * workers)
        if backend == "processes":
            _run_processes(func, get_frame, todo, on_result, workers, window, bar)
        else:
            _run_dask(func, get_frame, todo, on_result, workers, scheduler, window, bar)
    finally:
        bar.close()


# -- local processes ---------------------------------------------------------
_WORKER_FUNC = None
_WATCH_SECONDS = 0.2


def _install(func, parent):
    global _WORKER_FUNC
    _WORKER_FUNC = func
    _die_with(parent)


def _die_with(parent):
    """End this worker when process ``parent`` ends, however it ends (SIGKILL included): its pipes stay
    open in the other workers, so no read ever fails to tell it. Linux: the kernel's parent-death
    signal; elsewhere (and for a parent gone before that was set) a thread watching the parent's pid."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:
        os._exit(1)

    def watch():
        while os.getppid() == parent:
            time.sleep(_WATCH_SECONDS)
        os._exit(1)

    if not sys.platform.startswith("linux"):
        threading.Thread(target=watch, name="cortexflow-parent-watch", daemon=True).start()


_PR_SET_PDEATHSIG = 1


def _call_installed(frame):
    return _WORKER_FUNC(frame)


def _run_processes(func, get_frame, todo, on_result, workers, window, bar):
    # spawn: a fresh interpreter per worker (fork is unsafe with numba's and BLAS's threads);
    # the function is sent once per worker, not once per frame
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_install,
                                initargs=(func, os.getpid())) as pool:
        _drain(lambda frame: pool.submit(_call_installed, frame), get_frame, todo, on_result, window, bar,
               wait=lambda fs: cf.wait(fs, return_when=cf.FIRST_COMPLETED)[0])


def _drain(submit, get_frame, todo, on_result, window, bar, wait):
    """Keep ``window`` futures in flight; hand results over as they complete."""
    pending = deque(todo)
    running = {}
    while pending or running:
        while pending and len(running) < window:
            i = pending.popleft()
            running[submit(get_frame(i))] = i
        for fut in wait(list(running)):
            i = running.pop(fut)
            values, diag = fut.result()
            on_result(i, values, diag)
            bar.update()


# -- Dask distributed --------------------------------------------------------
def _apply_boxed(box, frame):
    return box[0](frame)


def _run_dask(func, get_frame, todo, on_result, workers, scheduler, window, bar):
    from distributed import Client, LocalCluster, wait

    own_cluster = None
    if scheduler is None:
        own_cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=":0")
        client = Client(own_cluster)
    elif isinstance(scheduler, Client):
        client = scheduler
    else:
        client = Client(scheduler)
    try:
        # the function goes to every worker once; a list keeps Dask from treating it as a task
        box = client.scatter([func], broadcast=True)
        _drain(lambda frame: client.submit(_apply_boxed, box, frame, pure=False), get_frame, todo, on_result,
               window, bar, wait=lambda fs: wait(fs, return_when="FIRST_COMPLETED").done)
    finally:
        if client is not scheduler:
            client.close()
        if own_cluster is not None:
            own_cluster.close()
