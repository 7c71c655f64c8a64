"""The parallel runner: one helper that maps a function over work items with joblib.

Backends: ``loky`` (processes, the default), ``threading``, and ``dask`` (joblib's dask
backend on a ``dask.distributed`` cluster given by ``scheduler``, e.g. ``tcp://host:8786``).
Results always come back in item order, so a stage that writes them as they come produces
the same bytes for ``jobs=1``, ``jobs=2`` and dask. Results are yielded lazily (bounded
memory): a stage can write each result before the next ones are computed.

Where the platform has one, loky starts its workers from a fork server (:func:`start_fork_server`):
a process started once, clean (it never ran a thread of posepipe's, OpenCV's or torch's), that has
imported what the data stages' workers need and forks a worker in a few milliseconds, instead of
each worker starting a Python of its own and importing numpy and OpenCV again.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import threading
import time
import warnings
import weakref
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any

from posepipe.core.errors import InputError
from posepipe.core.progress import progress

BACKENDS = ("loky", "threading", "dask")

# loky replaces a worker whose memory grew by more than 300 MB over its tasks (its leak check,
# with psutil), as a training that preloads its images does; the work goes on in a fresh worker
# and every result comes back, so its warning about it is noise to a user
warnings.filterwarnings("ignore", message="A worker stopped while some jobs were given to the executor",
                        category=UserWarning)
# when posepipe stops a pool before its last result (Ctrl-C, a failed item, a stage that failed
# between results), joblib warns that results came back unused and / or that the items in the
# workers were cancelled: posepipe meant it
warnings.filterwarnings("ignore", message=r"\d+ tasks (have been successfully executed +but not used|which were still "
                        "being processed by the workers have been cancelled)", category=UserWarning)


@dataclass
class Runner:
    jobs: int = 2
    backend: str = "loky"
    scheduler: str | None = None
    show_progress: bool = True

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise InputError(f"unknown backend {self.backend!r}; expected one of {', '.join(BACKENDS)}")
        if self.jobs < 1:
            raise InputError(f"--jobs must be at least 1, got {self.jobs}")
        if self.backend == "dask" and not self.scheduler:
            raise InputError("--backend dask needs --scheduler tcp://HOST:PORT (a dask.distributed scheduler)")

    @property
    def in_other_processes(self) -> bool:
        """Whether :meth:`map` runs the work items in other processes (loky with more than one
        job, dask): their results then come back pickled through the pool."""
        return self.backend == "dask" or (self.backend == "loky" and self.jobs > 1)

    def start_workers_early(self) -> None:
        """Start now, in the background, the fork server that this runner's worker processes will
        come from (:func:`start_fork_server`; loky with more than one job), so that it is ready when
        the first pool starts: a command calls it before its own imports and planning."""
        if self.backend == "loky" and self.jobs > 1:
            start_fork_server()

    def in_threads(self) -> Runner:
        """This runner with threads of this process in place of this machine's worker processes
        (loky), for work that spends its time in code that releases the GIL (decoding, warping,
        compressing images): nothing is pickled or copied between processes, and results come
        back as they are. One job, threads and dask: the runner itself."""
        if self.backend != "loky" or self.jobs == 1:
            return self
        return replace(self, backend="threading")

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any], desc: str = "", total: int | None = None,
            unit: str = "item", batch_size: int | str = "auto", sizes: Sequence[int] | None = None,
            pre_dispatch: str = "2*n_jobs") -> Iterator[Any]:
        """Yield ``fn(item)`` for every item, in order, with a progress bar.

        ``sizes``: how many ``unit`` each item is (a work item of several images, say); the bar
        then counts those (``total``: their sum by default). ``pre_dispatch``: the items sent
        to the pool ahead of the results taken (joblib's; ``"all"``: every item at once, so that a
        worker never waits for this process to send it the next one; for small items whose
        results are small). A :class:`~collections.abc.Sequence` of items is read as it goes (one
        whose items are made on demand stays lazy), any other iterable is listed first."""
        if not isinstance(items, Sequence):
            items = list(items)
        steps = [1] * len(items) if sizes is None else [int(n) for n in sizes]
        if len(steps) != len(items):
            raise ValueError(f"{len(steps)} sizes for {len(items)} items")
        total = sum(steps) if total is None else total
        sequential = self.jobs == 1 and self.backend != "dask"
        if not sequential and self.backend != "threading":
            check_picklable(fn, items)
        bar = progress(total=total, desc=desc, unit=unit, disable=not self.show_progress)
        with bar:
            if sequential:
                for item, step in zip(items, steps):
                    result = fn(item)
                    bar.update(step)
                    yield result
                return
            import joblib

            processes = self.backend == "loky"  # worker processes of this machine
            if processes:
                start_fork_server()
                fn = PoolWorkItem(fn, os.getpid())
            with self._backend_context() as n_jobs:
                parallel = joblib.Parallel(n_jobs=n_jobs, return_as="generator", batch_size=batch_size,
                                           pre_dispatch=pre_dispatch)
                threads_before = set(threading.enumerate())
                with ctrl_c_ignored_while_the_pool_starts() if processes else contextlib.nullcontext():
                    results = parallel(joblib.delayed(fn)(item) for item in items)  # starts the pool
                started = set(threading.enumerate()) - threads_before
                if processes:  # a reused pool's threads are in there from the call that started them
                    POOL_THREADS.update(started)
                try:
                    for result, step in zip(results, steps):
                        bar.update(step)
                        yield result
                except BaseException:  # Ctrl-C, a failed item, or the caller stopped between results
                    results.close()  # joblib stops the pool, if it has not already
                    if processes:
                        wait_for_the_stopped_pools_threads()
                    elif self.backend == "threading":
                        wait_for_worker_threads(started)
                    raise

    @contextlib.contextmanager
    def _backend_context(self):
        import joblib

        if self.backend == "dask":
            try:
                from distributed import Client
            except ImportError as exc:  # pragma: no cover
                raise InputError("--backend dask needs the 'distributed' package") from exc
            try:
                client = Client(self.scheduler, timeout="10s", set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot reach the dask scheduler at {self.scheduler}: {exc}") from exc
            try:
                with joblib.parallel_config(backend="dask", client=client):
                    yield -1
            finally:
                client.close()
        else:
            with joblib.parallel_config(backend=self.backend):
                yield self.jobs


@contextlib.contextmanager
def ctrl_c_ignored_while_the_pool_starts():
    """SIGINT ignored while a process pool starts, so that the workers it starts inherit the
    ignored SIGINT and a terminal's Ctrl-C (SIGINT to the whole process group) reaches posepipe
    alone: it gets a ``KeyboardInterrupt`` and stops the pool (joblib kills the workers), and no
    worker is interrupted in its start-up or in an item, printing a traceback of its own (an
    ignored signal stays ignored through ``exec``; Python installs its own SIGINT handler only
    where it starts with the default one). A worker started later, in place of one that stopped,
    ignores SIGINT from its first item on (:class:`PoolWorkItem`).

    SIGINT is blocked in this thread meanwhile, so that one coming in that moment is held (Linux
    does not discard a blocked signal, ignored or not) and delivered once the handler is back;
    only a thread of the process that does not block SIGINT (torch's compute threads, say) could
    take it meanwhile and drop it, and then a second Ctrl-C stops posepipe. Outside the main
    thread, or without ``pthread_sigmask``, it does nothing.
    """
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


# what the fork server imports before it forks any worker: the workers' loop, the modules of the data
# stages' work items (numpy, OpenCV, the crop cutting) and the command line's, whose script each
# worker runs again as its main module on its start (multiprocessing does so for a fork server's
# children: with the command line's modules already there, that is a few lines)
FORK_SERVER_PRELOAD = ("numpy", "cv2", "joblib.externals.loky.process_executor", "posepipe.core.parallel",
                       "posepipe.pascal3d.cutting", "posepipe.cli.app")
_fork_server_started = False


def start_fork_server(also: Sequence[str] = ()) -> bool:
    """Have loky start this process's worker processes from a fork server, and start it now, in
    the background (:data:`FORK_SERVER_PRELOAD` imported in it, and the modules ``also``: those a
    main script other than the command line's imports, such as a benchmark's, which each worker
    would otherwise import again). Once per process; returns whether workers come from it
    (``False`` where the platform has none: Windows).

    Why: a loky worker started afresh runs a Python of its own and imports what its first item
    needs (numpy and OpenCV for a data stage: about half a second of a core each worker, which both
    cores pay at every pool's start, a sixth of a 3 s ``crop``). Forked from the server, which
    imported them once, a worker starts in milliseconds. Forking this process itself would be as
    quick but is not safe: a child forked from a process whose OpenCV (or OpenMP) ran threads can
    hang in its first call. The server never ran any. It starts with SIGINT ignored
    (:func:`ctrl_c_ignored_while_the_pool_starts`), so that its workers too leave a terminal's
    Ctrl-C to posepipe; it ends once this process and the last of its workers have ended (a
    worker ends with this process, :class:`PoolWorkItem`)."""
    global _fork_server_started
    import multiprocessing

    if _fork_server_started:
        return True
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return False
    from multiprocessing import forkserver

    from joblib.externals.loky.backend import context

    context.set_start_method("forkserver", force=True)
    multiprocessing.set_forkserver_preload([*FORK_SERVER_PRELOAD, *also])
    with ctrl_c_ignored_while_the_pool_starts():
        forkserver.ensure_running()
    _fork_server_started = True
    return True


POOL_THREADS_WAIT_S = 5.0  # the most a stopped pool's threads are waited for, all together
POOL_THREADS: weakref.WeakSet[threading.Thread] = weakref.WeakSet()  # the threads the process pools started


def wait_for_the_stopped_pools_threads(timeout: float = POOL_THREADS_WAIT_S) -> None:
    """Wait (at most ``timeout`` seconds in all) for the threads the process pools started as they
    started (:data:`POOL_THREADS`: loky's executor manager and queue feeder) to end, once joblib
    has stopped the pool.

    Why: a stopped pool's queue feeder is a daemon thread that goes on for a moment, and the last
    reference it drops can be one of the queue's named semaphores, whose clean-up (unlink, then
    a message to loky's resource tracker) then runs in it. If posepipe exited meanwhile, the
    thread stopped between the two, and the resource tracker printed "There appear to be 1
    leaked semlock objects" and a ``FileNotFoundError`` after posepipe's own line (after some
    Ctrl-C, not all)."""
    join_threads(list(POOL_THREADS), timeout)


THREAD_TASK_WAIT_S = 120.0  # the most a stopped thread pool's workers are waited for, all together


def wait_for_worker_threads(threads, timeout: float = THREAD_TASK_WAIT_S) -> None:
    """Wait (at most ``timeout`` seconds in all) for a stopped thread pool's ``threads`` to end:
    each finishes the item it is on, then stops.

    Why: joblib stops a thread pool without joining its workers, so a worker can still be inside
    native code that released the GIL (OpenCV decoding a photo) when posepipe exits after the
    error; at exit such a thread is unwound through C++ frames and the process aborts
    ("terminate called without an active exception", exit status -6) after posepipe's own line."""
    join_threads(threads, timeout)


def join_threads(threads, timeout: float) -> None:
    """Join each of ``threads`` but the calling one, within ``timeout`` seconds for them all."""
    deadline = time.monotonic() + timeout
    for thread in threads:
        if thread is not threading.current_thread():
            thread.join(max(0.0, deadline - time.monotonic()))


class PoolWorkItem:
    """``fn`` for a loky worker process, which belongs to the process that started the pool.

    - It ends with that process: killing only ``posepipe`` (``kill -9``) leaves no worker
      computing for nobody (a training can take minutes). The first call in a worker starts a
      daemon thread that waits for that process to end (:func:`_waiter_for_the_end_of`: it may
      not be the worker's parent, the fork server that forked it is); then the worker exits at
      once (``os._exit``: its temporary outputs are left for the next run to clear, as after any
      kill), and the fork server, which lives as long as a worker does, ends after it.
    - Ctrl-C is the parent's: the first call ignores SIGINT in the worker (the workers the pool
      starts with ignore it from their start, :func:`ctrl_c_ignored_while_the_pool_starts`).
    - Its large buffers stay in its heap (:func:`keep_large_buffers`).

    Called in the parent process itself it is ``fn``."""

    def __init__(self, fn: Callable[[Any], Any], parent_pid: int):
        self.fn, self.parent_pid = fn, parent_pid

    def __call__(self, item: Any) -> Any:
        _become_worker_of(self.parent_pid)
        return self.fn(item)


PARENT_POLL_S = 0.5
_parent: int | None = None


def _become_worker_of(parent_pid: int) -> None:
    global _parent
    if os.getpid() == parent_pid or _parent == parent_pid:
        return
    _parent = parent_pid
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    keep_large_buffers()
    ended = _waiter_for_the_end_of(parent_pid)

    def watch() -> None:
        ended()
        os._exit(1)

    threading.Thread(target=watch, name="posepipe-exit-with-parent", daemon=True).start()


def _waiter_for_the_end_of(pid: int) -> Callable[[], None]:
    """A function that returns once the process ``pid`` (this worker's pool's) has ended.

    The worker's parent is that process (loky started it) or the fork server that forked it for
    it, which outlives the pool's process as long as any of its workers lives: so the process
    itself is watched, through a pidfd (Linux 5.3 on: it names that process, never another one
    that gets its pid later), else by polling every :data:`PARENT_POLL_S` seconds whether it is
    still there (as its child: whether this process's parent is still it)."""
    import select

    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:  # it has already ended
        return lambda: None
    except (AttributeError, OSError):  # no pidfd here
        child = os.getppid() == pid

        def poll() -> None:
            while (os.getppid() == pid) if child else _exists(pid):
                time.sleep(PARENT_POLL_S)

        return poll

    def wait() -> None:
        select.select([fd], [], [])  # readable once the process has ended, not before

    return wait


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # there, another user's
        return True
    return True


# glibc's mallopt parameters (malloc.h) and the values a worker sets: the most glibc allows for the
# mmap threshold on 64 bits, and a trim threshold of four times that
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 32 << 20
TRIM_THRESHOLD_BYTES = 128 << 20


def keep_large_buffers() -> bool:
    """Let this process's C allocator (glibc) serve buffers of up to 32 MiB from its heap and keep
    up to 128 MiB of freed heap, instead of mapping every buffer over 128 KiB afresh and unmapping it
    when freed. Returns whether it took effect (``False`` off glibc).

    Why: a fresh worker process decodes a photo, cuts and stores crops in a loop whose every buffer
    (the decoded image, each crop) is larger than glibc's initial mmap threshold: each is mapped,
    its pages faulted in and zeroed by the kernel, and unmapped when freed; glibc raises its
    threshold only step by step, and trims its heap again whenever the top is free. In ``crop``'s
    worker processes that cost 1.0 ms of CPU a crop against 0.75 ms with the buffers kept (one
    run, 4,468 crops of 224 px, docs/prepare.md). The numbers only move where memory comes from;
    no computed value changes."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS)
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD,
                                                                                 TRIM_THRESHOLD_BYTES))


def check_picklable(fn: Callable, items: Sequence) -> None:
    """Raise :class:`InputError` naming the first work item (or the function) that cannot be pickled.

    Process and cluster backends send both to other processes; failing inside the pool gives
    an unreadable traceback, so we check before it starts.
    """
    try:
        import cloudpickle as pickler
    except ImportError:  # pragma: no cover
        pickler = pickle
    try:
        pickler.dumps(fn)
    except Exception as exc:
        raise InputError(f"work function {getattr(fn, '__name__', fn)!r} cannot be pickled for a "
                         f"process pool: {exc}", hint="use --backend threading or a module-level function") from exc
    for i, item in enumerate(items):
        try:
            pickle.dumps(item)
        except Exception as exc:
            raise InputError(f"work item {i} ({type(item).__name__}) cannot be pickled for a process pool: {exc}",
                             hint="use --backend threading") from exc
