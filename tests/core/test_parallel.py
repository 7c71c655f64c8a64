"""The parallel runner (posepipe.core.parallel): its process workers, the backends (same results
in item order, dask included), its refusals, and Ctrl-C in a pool's worker."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.core.parallel import Runner

from helpers.digests import file_digest
from helpers.work_items import triple

# A task that keeps 350 MB alive in its worker: loky restarts a worker whose memory grew by
# more than 300 MB since its first task (its leak check, psutil installed), as a training does
# that preloads its images; the work goes on in a fresh worker.
GROWING_TASK = """
import numpy as np

KEPT = []


def grow(i):
    KEPT.append(np.ones(350 << 20, dtype=np.uint8))
    return i * i
"""

SCRIPT = """
import time
from posepipe.core.parallel import Runner

results = list(Runner(jobs=2, show_progress=False).map(__import__("growing").grow, range(6)))
time.sleep(2)  # the executor's manager thread reports the restarts after the results
print(results)
"""


def test_a_worker_restarted_for_its_memory_gives_every_result_in_order_and_no_warning(tmp_path):
    (tmp_path / "growing.py").write_text(textwrap.dedent(GROWING_TASK))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str([i * i for i in range(6)])
    assert "A worker stopped" not in done.stderr, done.stderr


FAILING_TASK = """
def fail_at_3(i):
    if i == 3:
        raise ValueError("item 3")
    return i
"""

# a reused pool stopped by a failed item, and one the caller stops between results: the threads
# the pool started (loky's queue feeder, whose clean-up of a named semaphore must not be cut off by
# the process's exit) are gone when map gives control back, also when the feeder takes half a
# second to end; tqdm's monitor thread belongs to the progress bars
STOPPED_POOL_SCRIPT = """
import threading, time
from joblib.externals.loky.backend.queues import Queue
from posepipe.core.parallel import Runner
from failing import fail_at_3

feed = Queue._feed
Queue._feed = staticmethod(lambda *args: (feed(*args), time.sleep(0.5)))

before = set(threading.enumerate())
left = lambda: sorted(t.name for t in threading.enumerate() if t not in before and t.name != "tqdm_monitor")
print("a finished map:", list(Runner(jobs=2, show_progress=False).map(abs, [-1, -2])))  # its pool is reused
try:
    list(Runner(jobs=2, show_progress=False).map(fail_at_3, range(40)))
except ValueError as exc:
    print("raised", exc)
print("after a failed item:", left())
results = Runner(jobs=2, show_progress=False).map(abs, range(-40, 0))
print("first result", next(results))
time.sleep(1)  # the items given to the workers come back meanwhile, unused: joblib's other warning
results.close()
print("after the caller stopped:", left())
"""


def test_a_stopped_pool_leaves_no_thread_of_its_own_running(tmp_path):
    (tmp_path / "failing.py").write_text(textwrap.dedent(FAILING_TASK))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", STOPPED_POOL_SCRIPT], capture_output=True, text=True, env=env,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["a finished map: [1, 2]", "raised item 3", "after a failed item: []",
                                        "first result 40",
                                        "after the caller stopped: []"], done.stdout + done.stderr
    assert done.stderr == "", done.stderr  # no leaked semaphore, no warning about the cancelled items


# --------------------------------------------------------------------------- backends, refusals, Ctrl-C

def test_a_pool_work_item_ignores_ctrl_c_in_its_worker(tmp_path):
    """A worker that loky starts in place of another (outside
    :func:`posepipe.core.parallel.ctrl_c_ignored_while_the_pool_starts`) ignores SIGINT from its
    first item on; in the parent process the item leaves SIGINT alone."""
    from posepipe.core.parallel import PoolWorkItem

    # Python's own handler first, whatever this process inherited (a shell without job control
    # starts its background commands with SIGINT ignored)
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        PoolWorkItem(abs, os.getpid())(-1)  # in the parent: fn alone
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, inherited)
    code = ("import os, signal; from posepipe.core.parallel import PoolWorkItem; "
            "before = signal.getsignal(signal.SIGINT); "
            "after = PoolWorkItem(lambda x: signal.getsignal(signal.SIGINT), os.getppid())(0); "
            "print(before is signal.default_int_handler, after is signal.SIG_IGN)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert out.stdout.split() == ["True", "True"], out.stdout + out.stderr


def test_runner_backends_agree_and_keep_order():
    items = list(range(40))
    expected = [3 * x for x in items]
    assert list(Runner(jobs=1).map(triple, items)) == expected
    assert list(Runner(jobs=2).map(triple, items)) == expected
    assert list(Runner(jobs=2, backend="threading").map(triple, items)) == expected


def test_runner_refuses_unpicklable_items_before_starting():
    import threading

    with pytest.raises(InputError) as err:
        list(Runner(jobs=2).map(triple, [1, threading.Lock()]))
    assert "work item 1" in err.value.line()


def test_runner_bad_backend_and_missing_scheduler():
    with pytest.raises(InputError):
        Runner(backend="spark")
    with pytest.raises(InputError):
        Runner(backend="dask")


def test_runner_on_dask_local_cluster_same_bytes(toy, tmp_path):
    distributed = pytest.importorskip("distributed")
    outs = {}
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None,
                                  processes=True) as cluster:
        runners = (("one", Runner(jobs=1)), ("dask", Runner(backend="dask", scheduler=cluster.scheduler_address)))
        for name, runner in runners:
            wd = tmp_path / name
            wd.mkdir()
            (wd / "input.txt").write_text("hello")
            execute_stage("toy-source", wd)
            outs[name] = file_digest(execute_stage("toy-square", wd, runner=runner).output)
    assert outs["one"] == outs["dask"]


def _slow_item(x):
    time.sleep(0.5)
    return x


@pytest.mark.filterwarnings("ignore:.*tasks:UserWarning")  # joblib counts the items it dropped
def test_a_stopped_thread_pool_has_no_worker_left_in_its_item():
    """Threads of this process (``in_threads``): when the caller stops between results (a failed
    write), map returns only after the pool's workers have ended, so that none is still in native
    code when posepipe exits (which aborts the process)."""
    before = set(threading.enumerate())
    results = Runner(jobs=2, show_progress=False).in_threads().map(_slow_item, list(range(8)), pre_dispatch="all")
    assert next(results) == 0
    running = {t for t in set(threading.enumerate()) - before if t.name != "tqdm_monitor"}
    assert running, "the pool's workers should be running"
    results.close()
    assert [t.name for t in running if t.is_alive()] == []


# a 24 MiB malloc in a fresh process, and whether glibc mapped it (mallinfo2's count of mapped blocks)
MAPPED_SCRIPT = """
import ctypes, os, sys
from posepipe.core.parallel import PoolWorkItem

libc = ctypes.CDLL("libc.so.6")
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                  "fsmblks", "uordblks", "fordblks", "keepcost")]
libc.mallinfo2.restype = Info
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]

def mapped(_=None):
    before = libc.mallinfo2().hblks
    block = libc.malloc(24 << 20)
    grew = libc.mallinfo2().hblks - before
    libc.free(block)
    return grew

print(PoolWorkItem(mapped, os.getppid())(0) if sys.argv[1] == "worker" else mapped())
"""


def test_a_pool_worker_keeps_large_buffers_in_its_heap():
    """In a fresh process glibc maps a 24 MiB buffer of its own (and unmaps it when freed); in a
    pool worker, from its first item on, the buffer comes from the heap
    (:func:`posepipe.core.parallel.keep_large_buffers`)."""
    import ctypes.util

    if not ctypes.util.find_library("c") or not hasattr(ctypes.CDLL(ctypes.util.find_library("c")), "mallinfo2"):
        pytest.skip("needs glibc 2.33 or later (mallinfo2)")
    runs = {mode: subprocess.run([sys.executable, "-c", MAPPED_SCRIPT, mode], capture_output=True, text=True,
                                 timeout=60) for mode in ("plain", "worker")}
    assert {mode: run.stdout.strip() for mode, run in runs.items()} == {"plain": "1", "worker": "0"}, runs


# --------------------------------------------------------------------------- the fork server

FORK_SERVER_SCRIPT = """
import os, sys
from posepipe.core.parallel import Runner

def where(_):
    return os.getppid(), "cv2" in sys.modules  # OpenCV there before this item imports anything

print(os.getpid(), sorted(set(Runner(jobs=2, show_progress=False).map(where, range(4)))))
"""


def test_pool_workers_come_from_the_fork_server_with_its_imports():
    """Where the platform has a fork server, a pool's workers are forked from it
    (:func:`posepipe.core.parallel.start_fork_server`), not started by the pool's process, and
    find OpenCV imported (the server's preload): a worker starts in milliseconds."""
    import multiprocessing

    if "forkserver" not in multiprocessing.get_all_start_methods():
        pytest.skip("no fork server on this platform")
    out = subprocess.run([sys.executable, "-c", FORK_SERVER_SCRIPT], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    parent, found = out.stdout.split(" ", 1)
    parents = {ppid for ppid, _ in eval(found)}
    assert len(parents) == 1 and parents != {int(parent)}, out.stdout  # one server, not the pool's process
    assert {imported for _, imported in eval(found)} == {True}, out.stdout


THREADED_OPENCV_SCRIPT = """
import cv2, numpy as np
from posepipe.core.parallel import Runner

cv2.setNumThreads(2)
big = np.zeros((1500, 1500, 3), np.uint8)
for _ in range(5):  # OpenCV's own threads run in this process
    cv2.resize(big, (700, 700))

def warp(i):
    cv2.setNumThreads(1)
    return int(cv2.warpAffine(np.full((300, 300, 3), i, np.uint8), np.eye(2, 3), (64, 64)).sum())

print(list(Runner(jobs=2, show_progress=False).map(warp, range(4))))
"""


def test_pool_workers_of_a_process_whose_opencv_ran_threads_do_their_work():
    """A process that ran OpenCV's threads (an earlier stage, a test suite) still gets working
    workers: they come from the fork server, which never ran any. A child forked from the process
    itself hangs in its first OpenCV call (the reason posepipe does not fork it)."""
    out = subprocess.run([sys.executable, "-c", THREADED_OPENCV_SCRIPT], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[0] == str([64 * 64 * 3 * i for i in range(4)]), out.stdout + out.stderr
