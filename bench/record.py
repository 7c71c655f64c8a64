"""Benchmark records: every bench script's results, stamped and dated, under ``bench/results/<bench>/``.

Each script in bench/ ends with ``sys.exit(record.run("<bench>", main))``. :func:`run` takes the
stamp (:func:`stamp`: date, git commit and whether the tree is dirty, CPU model and flags, core
counts, load average, Python and library versions, the command line), runs ``main`` with its
standard output copied, takes the load average and the wall time at the end, and writes

- ``bench/results/<bench>/<date>-<commit>.md``: the stamp as a table, then the results (what
  ``main`` printed, or what it handed to :func:`results`), and its JSON twin (``.json``);
- ``bench/results/README.md``: the index, the latest record of every benchmark (:func:`write_index`).

A rerun on the same day and commit with the same command line replaces its record; another
command line gets a file of its own (``-2``, ``-3``, ...). A script names a variant of its
benchmark (``accuracy-smoke``) with :func:`variant`. A run that raises, or exits through
``SystemExit`` (``--help``, a refused argument), writes nothing. ``POSEPIPE_BENCH_RECORD=0``
turns records off; ``POSEPIPE_BENCH_RESULTS=DIR`` writes them under DIR instead.

The tree is dirty when ``git status`` shows a change outside ``bench/results/`` (records
written since the last commit do not make the next measurement dirty).
"""

from __future__ import annotations

import datetime as _datetime
import io
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
CPU_FLAGS = ("avx512_bf16", "amx_bf16", "avx512f", "avx2")
# (name shown, distributions that provide it): versions read from the installed metadata, so
# nothing is imported; absent libraries are left out
LIBRARIES = (("torch", ("torch",)), ("numpy", ("numpy",)), ("h5py", ("h5py",)),
             ("torchvision", ("torchvision",)),
             ("opencv", ("opencv-python-headless", "opencv-python", "opencv-contrib-python")),
             ("lz4", ("lz4",)))
NOT_RECORDED = "not recorded"
SAMPLE_SECONDS = 0.05  # how often measured() samples the resident memory
_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]*$")

_current: Recording | None = None


def _git(*args: str, root: Path) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout if done.returncode == 0 else None


def git_state(root: Path = ROOT) -> dict:
    """``commit`` (full hash or None), ``dirty`` (bool or None) and ``dirty_files`` (the first 20
    paths ``git status`` shows outside bench/results/)."""
    commit = _git("rev-parse", "HEAD", root=root)
    status = _git("status", "--porcelain", "--untracked-files=normal", "--", ".", ":(exclude)bench/results",
                  root=root)
    files = [line[3:] for line in (status or "").splitlines() if line.strip()]
    return {"commit": commit.strip() if commit else None,
            "dirty": None if status is None else bool(files),
            "dirty_files": files[:20]}


def cpu_info(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    """The CPU's model name and whether it has each of :data:`CPU_FLAGS` (None where unknown)."""
    model, flags = None, None
    try:
        text = cpuinfo.read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key == "flags" and flags is None:
            flags = set(value.split())
    return {"cpu_model": model or platform.processor() or None,
            "cpu_flags": {flag: (None if flags is None else flag in flags) for flag in CPU_FLAGS}}


def library_versions() -> dict:
    versions = {}
    for name, distributions in LIBRARIES:
        for distribution in distributions:
            try:
                versions[name] = metadata.version(distribution)
                break
            except metadata.PackageNotFoundError:
                continue
    return versions


def command_line(argv: list[str] | None = None, root: Path = ROOT) -> str:
    """The command as typed from the repository root: the interpreter relative to it when it lies
    inside (``.venv/bin/python``), then ``sys.argv``."""
    argv = list(sys.argv if argv is None else argv)
    python = Path(sys.executable)
    try:
        shown = str(python.relative_to(root))
    except ValueError:
        shown = python.name
    if argv:
        try:
            argv[0] = str(Path(argv[0]).resolve().relative_to(root))
        except ValueError:
            pass
    return shlex.join([shown, *argv])


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (OSError, AttributeError):
        return None


def stamp(bench: str, argv: list[str] | None = None, root: Path = ROOT) -> dict:
    """Everything a result needs to be read later, taken now (the start of a measurement)."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    return {
        "bench": bench,
        "date": _datetime.datetime.now(_datetime.UTC).isoformat(timespec="seconds"),
        **git_state(root),
        **cpu_info(),
        "cpu_count": os.cpu_count(),
        "affinity_count": affinity,
        "load_start": load_average(),
        "load_end": None,
        "python": platform.python_version(),
        "versions": library_versions(),
        "command": command_line(argv, root),
        "wall_s": None,
        "exit_status": None,
        "note": None,
    }


class _Tee(io.TextIOBase):
    """A text stream that writes to ``stream`` and keeps a copy."""

    def __init__(self, stream):
        self.stream, self.copy = stream, io.StringIO()

    def write(self, text: str) -> int:
        self.copy.write(text)
        return self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()

    def isatty(self) -> bool:
        return self.stream.isatty()

    def fileno(self) -> int:
        return self.stream.fileno()

    @property
    def encoding(self):
        return getattr(self.stream, "encoding", "utf-8")


class Recording:
    """One run of a benchmark: its stamp and its results (see :func:`run`)."""

    def __init__(self, bench: str, markdown: bool = False, results_dir: Path | None = None):
        if not _NAME.match(bench):
            raise ValueError(f"benchmark name {bench!r}: lower-case letters, digits, '-' and '_' only")
        self.base = self.bench = bench
        self.markdown = markdown
        self.results_dir = results_dir
        self.text: str | None = None
        self.stamp = stamp(bench)


def variant(name: str) -> None:
    """Name the running benchmark's variant: ``accuracy`` run with ``--smoke`` records as
    ``accuracy-smoke``. Does nothing outside :func:`run` or with an empty name."""
    if _current is not None and name:
        if not _NAME.match(name):
            raise ValueError(f"variant name {name!r}: lower-case letters, digits, '-' and '_' only")
        _current.bench = f"{_current.base}-{name}"
        _current.stamp["bench"] = _current.bench


def results(text: str, markdown: bool = True) -> None:
    """Record ``text`` as the results instead of everything the script printed (a long run's
    log stays on the terminal). Does nothing outside :func:`run`."""
    if _current is not None:
        _current.text, _current.markdown = text, markdown


def note(text: str) -> None:
    """Add a line to the stamp's ``note`` (what a reader must know about the conditions)."""
    if _current is not None:
        old = _current.stamp.get("note")
        _current.stamp["note"] = f"{old} {text}" if old else text


def enabled() -> bool:
    return os.environ.get("POSEPIPE_BENCH_RECORD", "1") not in ("0", "no", "false", "off")


def results_root(results_dir: Path | None = None) -> Path:
    if results_dir is not None:
        return Path(results_dir)
    return Path(os.environ.get("POSEPIPE_BENCH_RESULTS") or RESULTS)


def run(bench: str, main: Callable[..., int | None], *args, markdown: bool = False,
        results_dir: Path | None = None) -> int:
    """Run ``main(*args)`` as benchmark ``bench`` and record it; returns its exit status.

    ``markdown``: what the script prints is Markdown (tables) and goes into the record as it is;
    otherwise it goes in as a text block."""
    global _current
    if not enabled():
        return main(*args) or 0
    recording = Recording(bench, markdown, results_dir)
    previous, _current = _current, recording
    tee, saved = _Tee(sys.stdout), sys.stdout
    start = time.perf_counter()
    sys.stdout = tee
    try:
        status = main(*args)
    finally:
        sys.stdout = saved
        _current = previous
    recording.stamp["wall_s"] = round(time.perf_counter() - start, 2)
    recording.stamp["load_end"] = load_average()
    recording.stamp["exit_status"] = int(status or 0)
    text = recording.text if recording.text is not None else tee.copy.getvalue()
    path = write_record(recording.bench, recording.stamp, text, markdown=recording.markdown,
                        results_dir=results_root(results_dir))
    print(f"record: {_shown(path)}", file=sys.stderr)
    return int(status or 0)


def _shown(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def _cell(value) -> str:
    return NOT_RECORDED if value is None or value == [] or value == {} else str(value)


def _yes(value) -> str:
    return NOT_RECORDED if value is None else ("yes" if value else "no")


def stamp_table(s: dict) -> str:
    """The stamp as a two-column Markdown table."""
    commit = s.get("commit")
    flags = s.get("cpu_flags") or {}
    flag_text = ", ".join(f"{flag} {_yes(flags.get(flag))}" for flag in CPU_FLAGS) if flags else NOT_RECORDED
    versions = s.get("versions") or {}
    loads = [s.get("load_start"), s.get("load_end")]
    load_text = "; ".join(f"{label} {' '.join(str(x) for x in value) if value else NOT_RECORDED}"
                          for label, value in zip(("start", "end"), loads))
    dirty = s.get("dirty")
    dirty_text = _yes(dirty)
    if dirty and s.get("dirty_files"):
        dirty_text += " (" + ", ".join(f"`{f}`" for f in s["dirty_files"][:5]) + (
            ", ..." if len(s["dirty_files"]) > 5 else "") + ")"
    rows = [
        ("date", _cell(s.get("date"))),
        ("commit", f"`{commit[:12]}`" if commit else NOT_RECORDED),
        ("tree dirty", dirty_text),
        ("CPU", _cell(s.get("cpu_model"))),
        ("CPU flags", flag_text),
        ("cores", f"{_cell(s.get('cpu_count'))} (os.cpu_count); usable (affinity): {_cell(s.get('affinity_count'))}"),
        ("load average (1, 5, 15 min)", load_text),
        ("Python", _cell(s.get("python"))),
        ("libraries", ", ".join(f"{k} {v}" for k, v in versions.items()) if versions else NOT_RECORDED),
        ("command", f"`{s['command']}`" if s.get("command") else NOT_RECORDED),
        ("wall time", f"{s['wall_s']:.1f} s" if isinstance(s.get("wall_s"), int | float) else NOT_RECORDED),
    ]
    if s.get("exit_status"):
        rows.append(("exit status", str(s["exit_status"])))
    if s.get("note"):
        rows.append(("note", s["note"]))
    return "\n".join(["| stamp | |", "| --- | --- |", *(f"| {k} | {v.replace('|', '/')} |" for k, v in rows)])


def render(s: dict, text: str, markdown: bool) -> str:
    commit = (s.get("commit") or "")[:7] or NOT_RECORDED
    body = text.rstrip("\n")
    if markdown:  # a table needs a blank line before it
        lines = body.split("\n")
        body = "\n".join(f"\n{line}" if line.startswith("|") and i and lines[i - 1].strip()
                         and not lines[i - 1].startswith("|") else line for i, line in enumerate(lines))
    else:
        fence = "````" if "```" in body else "```"
        body = f"{fence}text\n{body}\n{fence}"
    return f"# `{s['bench']}`, {(s.get('date') or NOT_RECORDED)[:10]} ({commit})\n\n{stamp_table(s)}\n\n" \
           f"## Results\n\n{body}\n"


def record_name(s: dict) -> str:
    date = (s.get("date") or "undated")[:10]
    commit = (s.get("commit") or "nocommit")[:7]
    return f"{date}-{commit}" + ("-dirty" if s.get("dirty") else "")


def write_record(bench: str, s: dict, text: str, markdown: bool = False, results_dir: Path | None = None) -> Path:
    """Write the record ``<results>/<bench>/<date>-<commit>[-dirty][-N].md`` and its ``.json``
    twin, regenerate the index, and return the Markdown file's path."""
    folder = results_root(results_dir) / bench
    folder.mkdir(parents=True, exist_ok=True)
    s = {**s, "bench": bench}
    base, n = record_name(s), 1
    while True:
        name = base if n == 1 else f"{base}-{n}"
        twin = folder / f"{name}.json"
        if not twin.exists() or json.loads(twin.read_text()).get("stamp", {}).get("command") == s.get("command"):
            break
        n += 1
    path = folder / f"{name}.md"
    path.write_text(render(s, text, markdown))
    twin.write_text(json.dumps({"stamp": s, "results": text, "markdown": markdown}, indent=1) + "\n")
    write_index(results_root(results_dir))
    return path


def records(results_dir: Path | None = None) -> list[tuple[dict, Path]]:
    """Every record under the results folder: (stamp, path of its Markdown file)."""
    found = []
    for twin in sorted(results_root(results_dir).glob("*/*.json")):
        try:
            data = json.loads(twin.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(data, dict) and isinstance(data.get("stamp"), dict):
            found.append((data["stamp"], twin.with_suffix(".md")))
    return found


def latest(results_dir: Path | None = None) -> dict[str, tuple[dict, Path]]:
    """The latest record of each benchmark (by the stamp's date, then the file name)."""
    best: dict[str, tuple[dict, Path]] = {}
    for s, path in records(results_dir):
        bench = path.parent.name
        key = (s.get("date") or "", path.name)
        if bench not in best or key > ((best[bench][0].get("date") or ""), best[bench][1].name):
            best[bench] = (s, path)
    return dict(sorted(best.items()))


INDEX_HEAD = """# Benchmark records

Every script in `bench/` writes its results here through `bench/record.py`: one dated file a
run, `bench/results/<bench>/<date>-<commit>.md` (and its `.json` twin), that starts with the
stamp of the run (date, commit and whether the tree was dirty, CPU model and flags, cores, load
average at the start and the end, Python and library versions, the command line) and then gives
the results. Wall-clock figures from a shared machine are comparable only within one record;
the load average says how shared it was. A record whose note says *carried* holds figures that
were written down before the records existed: its stamp is the commit that last changed them
and says which fields were not recorded.

This file is regenerated by every record (`bench/record.py`, `write_index`). The latest record
of each benchmark:
"""


def write_index(results_dir: Path | None = None) -> Path:
    root = results_root(results_dir)
    rows = ["| benchmark | date | commit | CPU | load at start | records | latest |",
            "| --- | --- | --- | --- | ---: | ---: | --- |"]
    counts: dict[str, int] = {}
    for _, path in records(root):
        counts[path.parent.name] = counts.get(path.parent.name, 0) + 1
    for bench, (s, path) in latest(root).items():
        load = s.get("load_start")
        rows.append(f"| `{bench}` | {(s.get('date') or NOT_RECORDED)[:10]} | "
                    f"{(s.get('commit') or NOT_RECORDED)[:7]}{' (dirty)' if s.get('dirty') else ''} | "
                    f"{_cell(s.get('cpu_model'))} | {load[0] if load else NOT_RECORDED} | {counts[bench]} | "
                    f"[{path.name}]({bench}/{path.name}) |")
    index = root / "README.md"
    root.mkdir(parents=True, exist_ok=True)
    index.write_text(INDEX_HEAD + "\n" + "\n".join(rows) + "\n")
    return index


# --------------------------------------------------------------------------- measuring a command

def children_cpu() -> dict[int, float]:
    """CPU seconds (user + system) of each child process of this one so far, recursively (a
    pool's workers): compare two calls by pid to get what each spent in between."""
    import psutil

    out = {}
    for child in psutil.Process().children(recursive=True):
        try:
            times = child.cpu_times()
        except psutil.Error:
            continue
        out[child.pid] = times.user + times.system
    return out


def measured(command: list[str], env: dict | None = None, extra_pids: Callable[[], list[int]] = lambda: [],
             label: str | None = None) -> dict:
    """Run ``command`` (its output captured): ``wall`` and ``cpu`` seconds (the command and its
    children, plus the processes ``extra_pids()`` names, such as dask workers, over the run),
    the peak resident memory of its process tree plus those processes (``tree_mib``) and of its
    main process (``main_mib``), sampled every :data:`SAMPLE_SECONDS` by a thread, and its
    ``output``. A failing command raises :class:`RuntimeError` with one line (``label``, default
    the command, its exit status and the output's last line); the output's tail goes to stderr."""
    import psutil

    extra = [psutil.Process(p) for p in extra_pids()]
    extra_cpu = sum(sum(p.cpu_times()[:2]) for p in extra)
    before = os.times()
    start = time.perf_counter()
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={**os.environ, **(env or {})})
    peak = {"tree": 0, "main": 0}

    def rss(p) -> int:
        try:
            return p.memory_info().rss
        except psutil.Error:
            return 0

    def sample() -> None:
        try:
            main = psutil.Process(proc.pid)
            while proc.poll() is None:
                own = rss(main)
                peak["main"] = max(peak["main"], own)
                total = own + sum(rss(c) for c in main.children(recursive=True)) + sum(rss(p) for p in extra)
                peak["tree"] = max(peak["tree"], total)
                time.sleep(SAMPLE_SECONDS)
        except psutil.Error:
            pass

    watcher = threading.Thread(target=sample, daemon=True)
    watcher.start()
    output = proc.communicate()[0].decode(errors="replace")
    watcher.join()
    wall = time.perf_counter() - start
    after = os.times()
    if proc.returncode != 0:
        sys.stderr.write(output[-3000:])
        last = next((line.strip() for line in reversed(output.splitlines()) if line.strip()), "no output")
        raise RuntimeError(f"{label or shlex.join(command)} failed (exit status {proc.returncode}): {last}")
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    cpu += sum(sum(p.cpu_times()[:2]) for p in extra) - extra_cpu
    return {"wall": wall, "cpu": cpu, "tree_mib": peak["tree"] / 2**20, "main_mib": peak["main"] / 2**20,
            "output": output}
