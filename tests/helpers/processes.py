"""Real ``posepipe`` commands in subprocesses, driven by events (marker files), never by sleeps.

- :func:`run_posepipe`: run the command line in a subprocess (its own session, so a SIGKILL
  reaches every worker it started).
- :func:`kill_mid_work`: start a command, wait until its temporary output
  ``.posepipe-tmp-*`` appears (the stage is working), wait a seeded random extra delay, SIGKILL.
  The command runs with ``POSEPIPE_TEST_HOLD`` (see :func:`posepipe.core.executor._test_hold`) on a
  file never created, so it cannot finish before the kill however slow the machine is.
- :func:`hold` / :func:`wait_for`: drive concurrent commands by marker files.
- :func:`descendant_pids` / :func:`alive`: the processes a command started (and theirs) (Linux ``/proc``).
"""

from __future__ import annotations

import glob
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from posepipe.core.executor import HOLD_ENV, TMP_PREFIX


def posepipe_command() -> list[str]:
    """The console script beside this interpreter, else the same entry point through ``-c``."""
    script = Path(sys.executable).with_name("posepipe")
    if script.is_file():
        return [str(script)]
    found = shutil.which("posepipe")
    if found:
        return [found]
    return [sys.executable, "-c", "from posepipe.cli.app import main; main(prog_name='posepipe')"]


def environment(extra: dict | None = None) -> dict:
    return {**os.environ, "POSEPIPE_PROGRESS": "0", **(extra or {})}


def start(args: list[str], workdir: Path, log: Path, env: dict | None = None) -> subprocess.Popen:
    """Start ``posepipe ARGS --workdir W`` with stdout and stderr to ``log`` (never a full pipe)."""
    handle = open(log, "wb")
    try:
        return subprocess.Popen(posepipe_command() + list(args) + ["--workdir", str(workdir)], stdout=handle,
                                stderr=subprocess.STDOUT, env=environment(env), start_new_session=True)
    finally:
        handle.close()  # the child holds its own copy


@dataclass
class Completed:
    returncode: int
    output: str

    @property
    def error_lines(self) -> list[str]:
        return [line for line in self.output.splitlines() if line.startswith("posepipe: error:")]


def run_posepipe(args: list[str], workdir: Path, tmp: Path, env: dict | None = None, timeout: float = 900) -> Completed:
    """Run ``posepipe ARGS --workdir W`` to the end (``timeout`` only stops a hung command)."""
    log = Path(tmp) / f"posepipe-{time.monotonic_ns()}.log"
    proc = start(args, workdir, log, env)
    try:
        proc.wait(timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return Completed(proc.returncode, log.read_text(errors="replace"))


def hold(marker: Path) -> dict:
    """Environment that pauses a command's stage before its install until ``marker`` exists;
    the command writes ``marker.started`` once it is paused (holding its lock and temporary output)."""
    return {HOLD_ENV: str(marker)}


def wait_for(condition, proc: subprocess.Popen | None = None, log: Path | None = None, what: str = "") -> None:
    """Poll ``condition()`` until true; fail at once if ``proc`` exits first (with its log).

    The 600-second guard only stops a hung test: nothing here depends on how fast the machine is.
    """
    deadline = time.monotonic() + 600
    while not condition():
        if proc is not None and proc.poll() is not None and not condition():
            output = Path(log).read_text(errors="replace") if log else ""
            raise AssertionError(f"the command exited ({proc.returncode}) before {what}:\n{output}")
        if time.monotonic() > deadline:
            raise AssertionError(f"still waiting for {what} after 600 s")
        time.sleep(0.005)


# --------------------------------------------------------------------------- kill -9

def descendant_pids(pid: int) -> list[int]:
    """The processes below ``pid``: its children, theirs, and so on (Linux ``/proc``); a pool's
    workers forked from a fork server are the server's children."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # the process ended meanwhile
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    out, below = [], {pid}
    while True:
        found = [child for child, parent in parents.items() if parent in below and child not in out]
        if not found:
            return out
        out += found
        below = set(found)


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie or a vanished process does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def temporaries(output: Path) -> list[str]:
    """Temporary outputs of ``output`` (the executor's ``.posepipe-tmp-<name>-<pid>``)."""
    return sorted(glob.glob(str(Path(output).parent / f"{TMP_PREFIX}{Path(output).name}-*")))


@dataclass
class Kill:
    attempts: int  # runs started until one was killed while its temporary output existed
    delay: float  # the extra delay of that run, seconds
    leftovers: list[str]  # what the killed run left behind
    log: str


def kill_mid_work(args: list[str], workdir: Path, output: Path, tmp: Path, rng, max_delay: float,
                  reset=None, attempts: int = 8, env: dict | None = None) -> Kill:
    """Start ``posepipe ARGS``; SIGKILL it a seeded random delay after its temporary output appears.

    The run is held before its install (:func:`hold` on a file never created), so the kill lands
    mid-work or at the latest just before the install, never after it; a run that still exits
    on its own (a stage writing no temporary) is undone with ``reset()`` and tried again with a
    shorter delay. Returns once a run died holding its temporary output.
    """
    delay_limit = max_delay
    for attempt in range(1, attempts + 1):
        log = Path(tmp) / f"killed-{attempt}.log"
        proc = start(args, workdir, log, {**(env or {}), **hold(Path(tmp) / f"never-{attempt}")})
        deadline = time.monotonic() + 300
        while proc.poll() is None and not temporaries(output) and time.monotonic() < deadline:
            time.sleep(0.002)
        delay = float(rng.uniform(0.0, delay_limit))
        if proc.poll() is None:
            time.sleep(delay)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(60)
        leftovers = temporaries(output)
        if proc.returncode == -signal.SIGKILL and leftovers:
            return Kill(attempt, delay, leftovers, log.read_text(errors="replace"))
        if proc.returncode not in (0, -signal.SIGKILL):
            raise AssertionError(f"posepipe {' '.join(args)} failed (exit {proc.returncode}):\n{log.read_text()}")
        if reset is not None:
            reset()
        delay_limit /= 4
    raise AssertionError(f"posepipe {' '.join(args)} always finished before it could be killed")
