"""Run a stage through the cache: plan (key, reasons), run into a temporary output, stamp, rename.

Used by the CLI and by the tests, with the same registry.
"""

from __future__ import annotations

import glob
import itertools
import os
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from posepipe.core import registry
from posepipe.core.cache import (
    DigestCache,
    Reason,
    StampError,
    cache_key,
    make_stamp,
    read_stamp,
    stale_reasons,
    write_stamp,
)
from posepipe.core.errors import InputError
from posepipe.core.files import TMP_PREFIX
from posepipe.core.manifest import effective_manifest, key_manifest, lookup, with_neutral
from posepipe.core.parallel import Runner
from posepipe.core.stage import Argument, Producer, Stage, StageInputs

HOLD_ENV = "POSEPIPE_TEST_HOLD"  # the one test hook of the product: see _test_hold


def _test_hold(stage: Stage) -> None:
    """Test hook: with ``POSEPIPE_TEST_HOLD=FILE`` set, pause a stage between its work and its install.

    The stage has written its temporary output and the command still holds the work-directory
    lock; this writes ``FILE.started`` (the pid and the stage name) and waits until ``FILE``
    exists, so tests drive concurrent commands by marker files instead of sleeps.
    """
    hold = os.environ.get(HOLD_ENV)
    if not hold:
        return
    Path(hold + ".part").write_text(f"{os.getpid()} {stage.name}\n")
    os.replace(hold + ".part", hold + ".started")  # appears complete
    while not Path(hold).exists():
        time.sleep(0.01)


@dataclass
class Plan:
    stage: Stage
    manifest: dict
    output: Path
    key: str = ""
    inputs: dict[str, Path] = field(default_factory=dict)
    input_files: dict[str, dict[str, str]] = field(default_factory=dict)
    stamp: dict | None = None
    stamp_error: str | None = None
    missing: list[str] = field(default_factory=list)
    reasons: list[Reason] = field(default_factory=list)

    @property
    def up_to_date(self) -> bool:
        return not self.reasons


@dataclass
class StageResult:
    name: str
    output: Path
    skipped: bool
    reasons: list[Reason]
    summary: str = ""
    seconds: float = 0.0
    manifest: dict = field(default_factory=dict)


def _resolve(stage: Stage | str) -> Stage:
    return registry.load(stage) if isinstance(stage, str) else stage


def output_path(stage: Stage, manifest: dict, workdir: Path) -> Path:
    return (Path(workdir) / stage.output_path(manifest)).absolute()


def produced_output(producer: Producer, workdir: Path) -> Path:
    """Where ``producer``'s stage writes with its values: the path of the input it makes."""
    stage = registry.load(producer.stage)
    return output_path(stage, effective_manifest(stage, producer.values), Path(workdir))


def producers_of(stage: Stage, manifest: dict) -> dict[str, Producer]:
    """The inputs of ``stage`` (with its effective ``manifest``) that other stages make first."""
    return stage.producers(manifest) if stage.producers is not None else {}


def make_inputs(stage: Stage | str, workdir: Path | str, manifest: dict, runner: Runner | None = None, log=None,
                verbose: bool = False) -> list[StageResult]:
    """Run the producers of ``stage``'s inputs (:attr:`Stage.producers`) through the cache, each
    skipped when its output is up to date; a producer that cannot run is one
    :class:`InputError` line naming what it makes for whom and what is missing. The caller holds
    the work-directory lock."""
    stage = _resolve(stage)
    workdir = Path(workdir).absolute()
    log = log or (lambda line: None)
    reader = " ".join([stage.name] + [str(lookup(manifest, a.key)) for a in stage.options if isinstance(a, Argument)
                                      and not a.multiple and lookup(manifest, a.key) is not None])
    results = []
    for producer in producers_of(stage, manifest).values():
        start = time.monotonic()
        try:
            result = execute_stage(producer.stage, workdir, values=producer.values, runner=runner, log=log,
                                   verbose=verbose)
        except InputError as exc:
            raise InputError(f"cannot make {producer.what}, which {reader} reads: {exc.message}",
                             path=exc.path, hint=exc.hint) from None
        if not result.skipped:
            rel = os.path.relpath(result.output, workdir)
            log(f"{producer.stage} {rel} (for {reader}): done in {time.monotonic() - start:.1f} s")
        results.append(result)
    return results


def _producer_hint(stage: Stage, path: Path, workdir: Path) -> str | None:
    for name in stage.upstream:
        try:
            up = registry.load(name)
            up_output = output_path(up, effective_manifest(up), workdir)
        except Exception:  # only a hint: an upstream that cannot say its default output gives none
            continue
        if up_output == Path(path).absolute():
            return f"run `posepipe {' '.join(registry.entry(name).command)}` first"
    return None


def plan_stage(stage: Stage | str, workdir: Path, values: dict | None = None, manifest_file=None,
               digests: DigestCache | None = None, manifest: dict | None = None) -> Plan:
    """Everything known before running: effective manifest, output, key, and why it would rerun."""
    stage = _resolve(stage)
    workdir = Path(workdir)
    manifest = effective_manifest(stage, values, manifest_file) if manifest is None else manifest
    plan = Plan(stage=stage, manifest=manifest, output=output_path(stage, manifest, workdir))
    plan.inputs = {name: Path(p) for name, p in stage.inputs(manifest, workdir).items()}
    digests = digests or DigestCache(workdir)
    for name, path in plan.inputs.items():
        if not Path(path).exists():
            plan.missing.append(name)
            continue
        plan.input_files[name] = digests.tree_digests(path)
    if plan.missing:
        plan.reasons = [Reason("missing-input", name, f"missing input {name} ({plan.inputs[name]})")
                        for name in plan.missing]
        return plan
    keyed = key_manifest(manifest, stage.neutral)
    plan.key = cache_key(stage.name, stage.version, keyed, {n: f for n, f in plan.input_files.items()})
    try:
        plan.stamp = read_stamp(plan.output, stage.output_kind)
    except StampError as exc:
        plan.stamp_error = str(exc)
        plan.reasons = [Reason("damaged-output", "", f"output {exc}")]
        return plan
    stamp = plan.stamp if plan.stamp is None else \
        {**plan.stamp, "manifest": with_neutral(plan.stamp.get("manifest", {}), stage.neutral)}
    plan.reasons = stale_reasons(stamp, stage.name, stage.version, with_neutral(manifest, stage.neutral),
                                 plan.input_files, plan.key)
    return plan


def scratch_folder(stage: Stage, workdir: Path, key: str) -> Path:
    """The folder that survives an interrupted run of ``stage`` with cache key ``key``."""
    return Path(workdir) / ".posepipe" / "scratch" / f"{stage.name}-{key[:16]}"


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink(missing_ok=True)  # a background removal (see _install) may get there first


_REMOVALS: list[threading.Thread] = []
_ASIDE = itertools.count()


def _remove_in_background(path: Path) -> None:
    """Remove a replaced output in a (non-daemon) thread: freeing a large file's blocks takes
    the kernel a while, and nothing needs to wait for it but the process's exit. A run killed
    first leaves it as a ``-old-`` leftover: the next run of the output removes it
    (:func:`_clean_temporaries`)."""
    thread = threading.Thread(target=_remove, args=(path,), name=f"posepipe-remove-{path.name}")
    thread.start()
    _REMOVALS[:] = [t for t in _REMOVALS if t.is_alive()] + [thread]


def wait_for_removals() -> None:
    """Wait until every background removal of replaced outputs has finished."""
    for thread in list(_REMOVALS):
        thread.join()


def _clean_temporaries(output: Path) -> None:
    """Leftovers of interrupted runs of this output (we hold the workdir lock, so none is live).

    A folder output is replaced by two renames (old aside, new in); a run killed between them
    leaves the old, complete folder aside: it is put back rather than deleted.
    """
    aside = sorted(glob.glob(str(output.parent / f"{TMP_PREFIX}{output.name}-old-*")))
    if aside and not output.exists():
        os.replace(aside[0], output)
    for leftover in glob.glob(str(output.parent / f"{TMP_PREFIX}{output.name}-*")):
        _remove(Path(leftover))


def _plan_after_cleaning(stage: Stage, workdir: Path, values: dict | None, manifest_file=None,
                         digests: DigestCache | None = None) -> Plan:
    """:func:`plan_stage` of a run about to start, after clearing the leftovers of interrupted runs
    of its output (also when the output is up to date)."""
    manifest = effective_manifest(stage, values, manifest_file)
    _clean_temporaries(output_path(stage, manifest, workdir))
    return plan_stage(stage, workdir, manifest=manifest, digests=digests)


def execute_stage(stage: Stage | str, workdir: Path | str, values: dict | None = None, manifest_file=None,
                  force: bool = False, runner: Runner | None = None, log=None, verbose: bool = False,
                  plan: Plan | None = None) -> StageResult:
    """Run one stage unless its output is up to date; return what happened. The producers of its
    inputs run first (:func:`make_inputs`), unless ``plan`` is given (the caller made them).

    The caller holds the work-directory lock (the CLI does; tests calling this directly
    run one command at a time).
    """
    stage = _resolve(stage)
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    log = log or (lambda line: None)
    runner = runner or Runner(jobs=1)
    if plan is None:
        manifest = effective_manifest(stage, values, manifest_file)
        make_inputs(stage, workdir, manifest, runner, log, verbose)
        digests = DigestCache(workdir)
        _clean_temporaries(output_path(stage, manifest, workdir))
        plan = plan_stage(stage, workdir, manifest=manifest, digests=digests)
    else:
        digests = DigestCache(workdir)
    if plan.missing:
        name = plan.missing[0]
        path = plan.inputs[name]
        raise InputError(f"input {name!r} not found", path=path, hint=_producer_hint(stage, path, workdir))
    if plan.up_to_date and not force:
        digests.save()
        return StageResult(stage.name, plan.output, True, [], manifest=plan.manifest)
    if plan.stamp_error and not force:
        raise InputError(f"{plan.stamp_error}; nothing was changed", path=plan.output,
                         hint="rerun with --force to replace it")

    output = plan.output
    output.parent.mkdir(parents=True, exist_ok=True)
    _clean_temporaries(output)
    tmp = output.parent / f"{TMP_PREFIX}{output.name}-{os.getpid()}"
    if stage.output_kind == "dir":
        tmp.mkdir()
    scratch = scratch_folder(stage, workdir, plan.key)
    inputs = StageInputs(paths=plan.inputs, output=tmp, final_output=output, workdir=workdir, scratch=scratch,
                         runner=runner, log=log, key=plan.key, verbose=verbose)
    start = time.monotonic()
    try:
        result = stage.run(plan.manifest, inputs) or {}
        if stage.output_kind == "h5" and not tmp.exists():
            raise RuntimeError(f"stage {stage.name} wrote no output")
        _test_hold(stage)
        stamp = make_stamp(stage.name, stage.version, plan.manifest, plan.key, plan.input_files,
                           extra=result.get("attrs"))
        write_stamp(tmp, stage.output_kind, stamp)
        _install(tmp, output)
    except BaseException:
        _remove(tmp)
        raise
    shutil.rmtree(scratch, ignore_errors=True)
    digests.save()
    return StageResult(stage.name, output, False, plan.reasons, summary=result.get("summary", ""),
                       seconds=time.monotonic() - start, manifest=plan.manifest)


def _install(tmp: Path, output: Path) -> None:
    """Move the finished temporary output into place: one atomic rename for a file (the old
    version kept by a hard link until then), two for a folder (old aside, new in); the
    replaced version is then removed in the background (:func:`_remove_in_background`)."""
    old = None
    if output.exists() or output.is_symlink():
        old = output.parent / f"{TMP_PREFIX}{output.name}-old-{os.getpid()}-{next(_ASIDE)}"
        if tmp.is_dir():
            os.replace(output, old)
        else:
            try:
                os.link(output, old, follow_symlinks=False)
            except OSError:  # no hard links on this file system: the rename frees the old file
                old = None
    os.replace(tmp, output)
    fd = os.open(output.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    if old is not None:
        _remove_in_background(old)


@dataclass
class Step:
    """One step of a chain: a stage (registry name or :class:`Stage`) with its manifest values.

    ``label`` is what the log shows (default: the stage name). ``after`` is a hook called with the
    step's :class:`StageResult` and the steps still to run, e.g. to hand the run that ``train``
    made over to ``evaluate``. ``group``: a name shared by consecutive steps that read none of
    each other's outputs (e.g. the demo's trainings of different models), which
    :func:`run_chain` may run side by side. ``group_jobs`` (read from a group's first step):
    how many of the group run at once, 0 for the runner's ``--jobs``; more than the cores makes
    the operating system share them, so that no core idles at the end when the steps take
    about as long as each other and are more than the cores (5 trainings on 2 cores: 2 + 2 + 1
    leaves one idle for a whole training, 5 at once do not).
    """

    stage: Stage | str
    values: dict = field(default_factory=dict)
    label: str = ""
    after: Callable[[StageResult, list[Step]], None] | None = None
    group: str = ""  # consecutive steps of one group are independent: run side by side (see run_chain)
    group_jobs: int = 0  # steps of the group at once (0: the runner's jobs)

    @property
    def name(self) -> str:
        """The stage's name."""
        return self.stage if isinstance(self.stage, str) else self.stage.name


def _execute_in_worker(job: tuple) -> StageResult:
    """One step of a side-by-side group, in a worker process: silent (no log, no progress bars),
    its own work sequential (``--jobs 1``: the group already fills the workers)."""
    stage, workdir, values, force, verbose = job
    os.environ["POSEPIPE_PROGRESS"] = "0"
    return execute_stage(stage, workdir, values=values or None, force=force, runner=Runner(jobs=1),
                         verbose=verbose)


def side_by_side(runner: Runner | None, count: int) -> bool:
    """Whether a group of ``count`` independent steps runs in ``runner``'s worker processes.

    Only process backends (loky, dask) with more than one job and the default stage registry
    (workers import it by name): threads would share torch's global seed and thread count, so
    a group runs one step after another with ``threading`` and gives the same bytes either way.
    """
    return (runner is not None and runner.jobs > 1 and runner.backend in ("loky", "dask") and count > 1
            and registry.current() is registry.default())


def run_chain(steps: list[Step], workdir: Path | str, force: bool = False, runner: Runner | None = None,
              log=None, verbose: bool = False, announce: bool = False) -> list[StageResult]:
    """Run ``steps`` in order through :func:`execute_stage`, each skipped when up to date.

    Logs ``[i/N] label: done in S s`` or ``[i/N] label: up to date`` after each step (and
    ``[i/N] label ...`` before it with ``announce``). The caller holds the work-directory lock.
    """
    log = log or (lambda line: None)
    steps = list(steps)
    results: list[StageResult] = []
    i = 0
    while i < len(steps):
        group = [steps[i]]
        while steps[i].group and i + len(group) < len(steps) and steps[i + len(group)].group == steps[i].group \
                and group[-1].after is None:
            group.append(steps[i + len(group)])
        if runner is not None and side_by_side(runner, len(group)) and all(isinstance(s.stage, str) for s in group):
            results += _run_group(group, i, len(steps), workdir, force, runner, log, verbose, announce)
            i += len(group)
            continue
        step = steps[i]
        i += 1
        label = step.label or step.name
        if announce:
            log(f"[{i}/{len(steps)}] {label} ...")
        start = time.monotonic()
        result = execute_stage(step.stage, workdir, values=step.values or None, force=force, runner=runner,
                               log=log, verbose=verbose)
        state = "up to date" if result.skipped else f"done in {time.monotonic() - start:.1f} s"
        log(f"[{i}/{len(steps)}] {label}: {state}")
        results.append(result)
        if step.after is not None:
            step.after(result, steps[i:])
    return results


def _run_group(group: list[Step], done: int, total: int, workdir, force: bool, runner: Runner, log,
               verbose: bool, announce: bool) -> list[StageResult]:
    """A group of independent steps: the up-to-date ones checked here, the others side by side in
    ``runner``'s workers (one step a worker, at most ``group_jobs`` of the first step or else
    ``runner.jobs`` at once), results in order."""
    workdir = Path(workdir).absolute()
    number = {id(step): done + k + 1 for k, step in enumerate(group)}

    def label(step: Step) -> str:
        return step.label or step.name

    results: dict[int, StageResult] = {}
    stale = []
    for step in group:  # the inputs the steps have made first, here: one process makes each once
        make_inputs(_resolve(step.stage), workdir, effective_manifest(_resolve(step.stage), step.values or None),
                    runner, log, verbose)
    digests = DigestCache(workdir)
    for step in group:
        if not force:
            plan = _plan_after_cleaning(_resolve(step.stage), workdir, step.values or None, digests=digests)
            if plan.up_to_date:
                results[id(step)] = StageResult(step.name, plan.output, True, [], manifest=plan.manifest)
                log(f"[{number[id(step)]}/{total}] {label(step)}: up to date")
                continue
        stale.append(step)
    digests.save()
    if not stale:
        return [results[id(step)] for step in group]
    at_once = min(group[0].group_jobs or runner.jobs, len(stale))
    if announce:
        log(f"[{number[id(stale[0])]}-{number[id(stale[-1])]}/{total}] {', '.join(label(s) for s in stale)}: "
            f"{len(stale)} side by side, {at_once} at a time ...")
    start = time.monotonic()
    jobs = [(step.name, str(workdir), step.values, force, verbose) for step in stale]
    worker = Runner(jobs=at_once, backend=runner.backend, scheduler=runner.scheduler,
                    show_progress=runner.show_progress)
    for step, result in zip(stale, worker.map(_execute_in_worker, jobs, desc="side by side", unit="step",
                                               batch_size=1)):
        results[id(step)] = result
        log(f"[{number[id(step)]}/{total}] {label(step)}: done in {result.seconds:.1f} s "
            f"({time.monotonic() - start:.1f} s since the group started)")
    return [results[id(step)] for step in group]
