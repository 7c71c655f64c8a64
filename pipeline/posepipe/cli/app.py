"""The command line: a thin Click layer over the stage registry.

Stage commands are built from each stage's declared options when they are invoked (stage
modules import lazily), so ``posepipe --help`` stays fast and lists every stage from
:func:`posepipe.core.registry.entries`.
"""

from __future__ import annotations

import contextlib
import os
import sys
import traceback
from pathlib import Path

import click

from posepipe import __version__
from posepipe.cli.flags import _dest, stage_values
from posepipe.core import registry
from posepipe.core.errors import InputError, PosepipeError, disk_full
from posepipe.core.stage import Argument, Option, Stage

DEFAULT_WORKDIR = "posepipe-work"


# --------------------------------------------------------------------------- errors

@contextlib.contextmanager
def reported_errors(verbose: bool, what: str = ""):
    """Turn exceptions into one ``posepipe: error: ...`` line and an exit status (2 bad input, 1 failure)."""
    try:
        yield
    except PosepipeError as exc:
        if verbose:
            traceback.print_exc()
        click.echo(f"posepipe: error: {exc.line()}", err=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        click.echo("posepipe: interrupted; the running stage wrote nothing, finished stages are kept "
                   "(rerun to go on)", err=True)
        sys.exit(130)
    except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException, SystemExit):
        raise
    except Exception as exc:  # a failed computation
        if verbose:
            traceback.print_exc()
        prefix = f"{what} failed: " if what else ""
        full, path = disk_full(exc)
        if full:  # the executor has removed the temporary output: the stage's previous one is kept
            where = f"{path}: " if path else ""
            click.echo(f"posepipe: error: {where}{prefix}the disk is full (no space left on the device); nothing "
                       "was replaced, every finished output is kept (free space and rerun)", err=True)
            sys.exit(1)
        click.echo(f"posepipe: error: {prefix}{type(exc).__name__}: {exc} (rerun with -v for the traceback)",
                   err=True)
        sys.exit(1)


def echo(line: str) -> None:
    click.echo(line)


# --------------------------------------------------------------------------- common options

def common_options() -> list[click.Parameter]:
    return [
        click.Option(["--workdir", "workdir"], type=click.Path(file_okay=False), envvar="POSEPIPE_WORKDIR",
                     default=DEFAULT_WORKDIR, show_default=True, show_envvar=True,
                     help="Work directory holding every stage's output."),
        click.Option(["--manifest", "manifest_file"], type=click.Path(dir_okay=False), default=None,
                     help="TOML file overriding keys of the stage's default manifest."),
        click.Option(["--force", "force"], is_flag=True, help="Recompute even if the output is up to date."),
        click.Option(["--jobs", "jobs"], type=click.IntRange(min=1), default=2, show_default=True,
                     help="Parallel workers."),
        click.Option(["--backend", "backend"], type=click.Choice(["loky", "threading", "dask"]), default="loky",
                     show_default=True, help="joblib backend; dask runs on a dask.distributed cluster."),
        click.Option(["--scheduler", "scheduler"], default=None, metavar="ADDRESS",
                     help="dask.distributed scheduler address for --backend dask, e.g. tcp://host:8786."),
        click.Option(["-v", "--verbose", "verbose"], is_flag=True, help="Show tracebacks and more detail."),
    ]


COMMON = {"workdir", "manifest_file", "force", "jobs", "backend", "scheduler", "verbose"}


def click_params(stage: Stage) -> list[click.Parameter]:
    params: list[click.Parameter] = []
    for p in stage.options:
        if isinstance(p, Argument):
            if p.multiple:
                params.append(click.Argument([_dest(p.key)], nargs=-1, required=p.required,
                                             metavar=p.name.upper() + " ..."))
            else:
                params.append(click.Argument([_dest(p.key)], required=p.required, metavar=p.name.upper()))
            continue
        kwargs = dict(default=None, help=p.help)
        if p.is_flag:
            kwargs.update(is_flag=True, default=False)
        elif "/" in p.flags[0]:
            pass  # boolean pair --x/--no-x: stays None unless given
        else:
            kwargs["type"] = click.Choice(p.choices) if p.choices else str
            kwargs["metavar"] = p.metavar
            kwargs["multiple"] = p.multiple
        params.append(click.Option(list(p.flags) + [_dest(p.key)], **kwargs))
    return params + common_options()


def parse_stage_flags(stage: Stage, argv: list[str], prog: str) -> dict:
    """Manifest values from ``argv`` parsed with the stage command's own arguments and flags
    (without the common options): for launchers such as ``posepipe.cli.train_distributed``."""
    params = [p for p in click_params(stage) if p.name not in COMMON]
    command = click.Command(stage.name, params=params)
    try:
        ctx = command.make_context(prog, list(argv))
    except click.ClickException as exc:
        command = " ".join(registry.entry(stage.name).command)
        raise InputError(exc.format_message(), hint=f"see `posepipe {command} --help`") from None
    return stage_values(stage, ctx.params)


def stage_help(stage: Stage, summary: str) -> str:
    """A stage command's help: the registry row's summary, the stage's examples, the output line."""
    text = summary
    if stage.examples:
        lines = stage.examples.strip().splitlines()
        if lines and lines[0].lower().startswith("example"):
            lines = lines[1:]
        text += "\n\n\b\nExamples:\n" + "\n".join("  " + line.strip() for line in lines)
    text += "\n\nOutput: the path in the work directory printed as the last line."
    return text


def command_runner(common: dict):
    """The runner of a command's ``--jobs``, ``--backend`` and ``--scheduler``, its workers' fork
    server started at once (:meth:`~posepipe.core.parallel.Runner.start_workers_early`): it starts
    while the command imports and plans."""
    from posepipe.core.parallel import Runner

    runner = Runner(jobs=common["jobs"], backend=common["backend"], scheduler=common["scheduler"])
    runner.start_workers_early()
    return runner


def run_stage_cli(stage: Stage, values: dict, common: dict) -> Path:
    runner = command_runner(common)
    from posepipe.core.executor import execute_stage
    from posepipe.core.lock import workdir_lock

    workdir = Path(common["workdir"])
    with workdir_lock(workdir, command=f"posepipe {' '.join(registry.entry(stage.name).command)}", log=echo):
        result = execute_stage(stage, workdir, values=values, manifest_file=common["manifest_file"],
                               force=common["force"], runner=runner, log=echo, verbose=common["verbose"])
    if result.skipped:
        echo(f"{stage.name}: up to date, nothing to do")
    else:
        if result.summary:
            echo(result.summary.rstrip())
        why = f" (was: {'; '.join(result.reasons)})" if result.reasons and common["verbose"] else ""
        echo(f"{stage.name}: done in {result.seconds:.1f} s{why}")
    echo(str(result.output))
    return result.output


def make_stage_command(entry: registry.Entry) -> click.Command:
    stage = registry.load(entry.name)
    cmd_name = entry.command[-1]

    def callback(**kwargs):
        common = {k: kwargs.pop(k) for k in list(kwargs) if k in COMMON}
        with reported_errors(common["verbose"], what=stage.name):
            for p in stage.options:
                if isinstance(p, Option) and p.action is not None and kwargs.get(_dest(p.key)) not in (None, False):
                    run_action(stage, p, kwargs, common)
                    return
            run_stage_cli(stage, stage_values(stage, kwargs), common)

    return click.Command(cmd_name, callback=callback, params=click_params(stage),
                         help=stage_help(stage, entry.summary), short_help=entry.summary)


def run_action(stage: Stage, option: Option, kwargs: dict, common: dict) -> None:
    from posepipe.core.lock import workdir_lock
    from posepipe.core.manifest import effective_manifest

    value = kwargs[_dest(option.key)]
    if option.parse is not None and isinstance(value, str):
        value = option.parse(value)
    manifest = effective_manifest(stage, stage_values(stage, kwargs), common["manifest_file"])
    workdir = Path(common["workdir"])
    with workdir_lock(workdir, command=f"posepipe {stage.name} {option.flags[0]}", log=echo):
        path = option.action(value, manifest, workdir, echo)
    echo(str(path))


# --------------------------------------------------------------------------- lazy groups

class StageGroup(click.Group):
    """A group whose stage subcommands are built (and their modules imported) only when used."""

    def __init__(self, *args, prefix: tuple[str, ...] = (), **kwargs):
        super().__init__(*args, **kwargs)
        self.prefix = prefix

    def _entries(self) -> dict[str, registry.Entry]:
        n = len(self.prefix)
        return {e.command[n]: e for e in registry.entries()
                if e.command[:n] == self.prefix and len(e.command) == n + 1}

    def _subgroups(self) -> dict[str, str]:
        n = len(self.prefix)
        groups = {}
        for e in registry.entries():
            if e.command[:n] == self.prefix and len(e.command) > n + 1:
                groups.setdefault(e.command[n], e.summary)
        return groups

    def list_commands(self, ctx):
        names = set(super().list_commands(ctx)) | set(self._entries()) | set(self._subgroups())
        order = [e.command[len(self.prefix)] for e in registry.entries() if e.command[:len(self.prefix)] == self.prefix]
        ordered = list(dict.fromkeys(order))
        return ordered + sorted(names - set(ordered))

    def get_command(self, ctx, name):
        cmd = super().get_command(ctx, name)
        if cmd is not None:
            return cmd
        if name in self._subgroups():
            subs = [e for e in registry.entries() if e.command[:len(self.prefix) + 1] == self.prefix + (name,)]
            return StageGroup(name, prefix=self.prefix + (name,),
                              help=f"Stages: {', '.join(' '.join(e.command) for e in subs)}.",
                              short_help=" / ".join(e.summary.split('.')[0] for e in subs)[:80])
        entry = self._entries().get(name)
        if entry is None:
            return None
        try:
            return make_stage_command(entry)
        except ImportError as exc:
            reason = str(exc)
            return click.Command(name, help=f"(not available: {reason})", short_help=f"(not available: {reason})",
                                 callback=lambda: _unavailable(entry, reason))

    def format_commands(self, ctx, formatter):
        # short help from the registry table, without importing the stage modules
        rows = []
        entries, groups = self._entries(), self._subgroups()
        for name in self.list_commands(ctx):
            if name in entries:
                rows.append((name, entries[name].summary))
            elif name in groups:
                subs = [e for e in registry.entries() if e.command[:len(self.prefix) + 1] == self.prefix + (name,)]
                rows.append((name, "; ".join(f"{e.command[-1]}: {e.summary.rstrip('.')}" for e in subs)))
            else:
                cmd = super().get_command(ctx, name)
                if cmd is not None and not cmd.hidden:
                    rows.append((name, cmd.get_short_help_str(limit=200)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


def _unavailable(entry, exc):
    click.echo(f"posepipe: error: stage {entry.name} is not available: {exc}", err=True)
    sys.exit(1)


@click.group(cls=StageGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="posepipe")
def main():
    """posepipe: Pascal3D+ to training data for monocular 3D orientation estimation, and the
    models of Mahendran et al. (geodesic regression, Bin & Delta, 3D pose jittering).

    \b
    Typical chain (each stage caches its output in the work directory):
      posepipe synth pascal3d && posepipe synth renderforcnn
      posepipe prepare pascal3d && posepipe prepare renderforcnn
      posepipe crop && posepipe jitter && posepipe dictionary
      posepipe train mg+ && posepipe evaluate mg+-axis-angle && posepipe report
    or all at once on the built-in synthetic data: posepipe demo
    """


# --------------------------------------------------------------------------- status / run

def stage_instances(stage: Stage, workdir: Path) -> list[dict]:
    """CLI values of each output of a stage to show in status: the stage's own list when it has one."""
    if stage.instances is not None:
        return stage.instances(workdir)
    required = [p for p in stage.options if isinstance(p, Argument) and p.required]
    return [] if required else [{}]


def produced_for(stage: Stage, values: dict, workdir: Path) -> list:
    """``(producer, reader)`` of each input that another stage makes for ``stage``'s output with
    ``values`` (:attr:`~posepipe.core.stage.Stage.producers`; ``reader``: e.g. ``posepipe train mg+``);
    none when its manifest cannot be built (its own row says why)."""
    from posepipe.core.executor import producers_of
    from posepipe.core.manifest import effective_manifest

    if stage.producers is None:
        return []
    try:
        manifest = effective_manifest(stage, values)
        producers = producers_of(stage, manifest)
    except PosepipeError:
        return []
    argument = " ".join(str(values[p.key]) for p in stage.options if isinstance(p, Argument) and p.key in values)
    reader = " ".join(["posepipe", *registry.entry(stage.name).command] + ([argument] if argument else []))
    return [(producer, reader) for producer in producers.values()]


# the stages that read or write one data set's release alone; the others run on either
DATASET_STAGES = {"pascal3d": ("synth-pascal3d", "prepare-pascal3d"),
                  "objectnet3d": ("synth-objectnet3d", "prepare-objectnet3d")}


def workdir_dataset(workdir: Path) -> str | None:
    """The data set of a work directory: the ``dataset`` attribute of its ``annotations.h5``
    (``objectnet3d``), ``pascal3d`` where the file names none, None where there is no readable
    file (yet)."""
    import h5py

    path = Path(workdir) / "annotations.h5"
    if not path.is_file():
        return None
    from posepipe.pascal3d.layout import dataset_name

    try:
        with h5py.File(path, "r") as fh:
            return dataset_name(fh.attrs)
    except OSError:
        return None  # status reports the damaged file on its own row


def dataset_chain(dataset: str, until: str | None = None) -> list[str]:
    """The stages ``posepipe run`` runs on a work directory of ``dataset``, in order, up to and
    including ``until``: the registry's chain (Pascal3D+'s) with the data set's own synth and
    prepare stages in place of Pascal3D+'s."""
    own = dict(zip(DATASET_STAGES["pascal3d"], DATASET_STAGES[dataset]))
    if until is not None and until in own.values():
        until = next(name for name, theirs in own.items() if theirs == until)
    elif until is not None and dataset != "pascal3d" and until in own:
        raise InputError(f"stage {until!r} is Pascal3D+'s; this work directory holds {dataset}",
                         hint=f"name {own[until]!r} instead")
    return [own.get(name, name) for name in registry.chain(until)]


def redo_command(entry: registry.Entry, dataset: str | None) -> str:
    """The command that would remake an output with the defaults: ``posepipe run`` for a stage of
    the chain it runs on this work directory's data set, else the stage's own command
    (``posepipe crop``)."""
    if entry.name in dataset_chain(dataset or "pascal3d"):
        return "posepipe run"
    return " ".join(["posepipe", *entry.command])


def status_of(stage: Stage, plan, workdir: Path, digests, redo: str = "posepipe run") -> tuple[str, str]:
    """State and reasons of one output. An output made with other manifest keys than the defaults
    (by flags, --manifest or the demo) is up to date if its own recorded manifest still gives the
    same key; the keys that differ from the defaults are named, with the command ``redo`` that
    would remake it with the defaults."""
    from posepipe.core.executor import plan_stage

    if plan.up_to_date or plan.stamp is None:
        return ("up to date" if plan.up_to_date else "stale"), "; ".join(plan.reasons)
    if any(r.kind in ("new-key", "removed-key") for r in plan.reasons):
        return "stale", "; ".join(plan.reasons)  # the stage's keys changed since: any run would redo it
    try:
        own = plan_stage(stage, workdir, manifest=plan.stamp.get("manifest", {}), digests=digests)
    except Exception:  # a stamp from an older stage version whose manifest lacks today's keys
        return "stale", "; ".join(plan.reasons)
    keyed = [r.subject for r in plan.reasons if r.kind == "changed-key"]
    if own.up_to_date:
        return "up to date", (f"made with non-default {', '.join(keyed)} (`{redo}` would redo it)"
                              if keyed else "")
    return "stale", "; ".join(own.reasons)


def _dataset_root_of(stage: Stage, plan, workdir: Path) -> Path | None:
    """The dataset folder a stage reads: with the manifest its output was made with, if any."""
    from posepipe.core.cache import read_stamp

    if stage.dataset_root is None:
        return None
    stamp = plan.stamp
    if stamp is None:  # not read when an input of today's manifest is missing
        try:
            stamp = read_stamp(plan.output, stage.output_kind)
        except Exception:  # status reports a damaged output on its own row
            stamp = None
    if stamp:
        try:
            return stage.dataset_root({**plan.manifest, **stamp.get("manifest", {})}, workdir)
        except Exception:  # a stamp from an older stage version: today's manifest below
            pass
    return stage.dataset_root(plan.manifest, workdir)


def _interrupted(stage: Stage, plan, workdir: Path) -> str:
    """A stage's note on the work an interrupted run kept (``Stage.progress``): the run with the
    planned settings, else the latest one with other settings (flags, a --manifest file)."""
    from posepipe.core.executor import scratch_folder

    assert stage.progress is not None
    own = scratch_folder(stage, workdir.absolute(), plan.key) if plan.key else None
    if own is not None and own.is_dir():
        return stage.progress(own) or ""
    others = sorted(scratch_folder(stage, workdir.absolute(), "").parent.glob(f"{stage.name}-*"),
                    key=lambda p: p.stat().st_mtime)
    note = stage.progress(others[-1]) if others else None
    return f"{note} (an interrupted run with other settings)" if note else ""


def _in_chain_order(entries: tuple[registry.Entry, ...]) -> list[registry.Entry]:
    """The entries in chain order; in the registry's order when a stage cannot be imported (status
    then names it on its row)."""
    try:
        order = registry.chain()
    except ImportError:
        return list(entries)
    by_name = {e.name: e for e in entries}
    return [by_name[name] for name in order] + [e for e in entries if e.name not in order]  # then the others


@main.command("status")
@click.option("--workdir", type=click.Path(file_okay=False), envvar="POSEPIPE_WORKDIR", default=DEFAULT_WORKDIR,
              show_default=True, help="Work directory.")
@click.option("-v", "--verbose", is_flag=True, help="Show tracebacks.")
def status_command(workdir, verbose):
    """Every stage with its output path, whether it is up to date, and why not.

    \b
    Examples:
      posepipe status
      posepipe status --workdir runs-on-real-data
    """
    from posepipe.core.cache import DigestCache
    from posepipe.core.executor import plan_stage
    from posepipe.core.tables import text_table
    from posepipe.io.h5 import stored_root

    workdir = Path(workdir)
    digests = DigestCache(workdir)
    rows, roots = [], []
    with reported_errors(verbose, what="status"):
        stages, instances, made = [], {}, {}
        for entry in _in_chain_order(registry.entries()):
            try:
                stage = registry.load(entry.name)
            except ImportError as exc:
                rows.append((" ".join(entry.command), "-", "not available", str(exc)))
                continue
            stages.append((entry, stage))
            instances[stage.name] = [(values, "") for values in stage_instances(stage, workdir)]
            for values in instances[stage.name]:  # the inputs other stages make for these outputs
                for producer, reader in produced_for(stage, values[0], workdir):
                    made.setdefault(producer.stage, []).append((producer.values, reader))
        dataset = workdir_dataset(workdir)
        for entry, stage in stages:
            label = " ".join(entry.command)
            other = [d for d, names in DATASET_STAGES.items() if dataset and stage.name in names and d != dataset]
            if other:
                rows.append((label, "-", "other data set",
                             f"annotations.h5 holds {dataset}, not {other[0]} (a work directory holds one)"))
                continue
            todo = made.get(stage.name, []) + instances[stage.name]
            if not todo:
                rows.append((label, "-", "no runs yet", ""))
            planned: dict = {}  # output -> (plan, values, the commands that read it as a made input)
            for values, reader in todo:
                try:
                    plan = plan_stage(stage, workdir, values, digests=digests)
                except PosepipeError as exc:
                    rows.append((label, "-", "cannot plan", exc.line()))
                    continue
                entry_of = planned.setdefault(plan.output, (plan, values, []))
                if reader and reader not in entry_of[2]:
                    entry_of[2].append(reader)
            for plan, values, readers in planned.values():
                try:
                    state, why = status_of(stage, plan, workdir, digests, redo_command(entry, dataset))
                    if stage.progress is not None and state != "up to date":
                        why = "; ".join(part for part in (why, _interrupted(stage, plan, workdir)) if part)
                except PosepipeError as exc:
                    rows.append((label, "-", "cannot plan", exc.line()))
                    continue
                if readers:  # an input other stages make first: the commands that read it
                    why = "for " + ", ".join(f"`{r}`" for r in readers) + (f": {why}" if why else "")
                rel = os.path.relpath(plan.output, workdir.absolute())
                name = f"{label} {rel.split(os.sep, 1)[-1]}" if values else label
                rows.append((name, rel, state, why))
                root = _dataset_root_of(stage, plan, workdir)
                if root is not None:
                    roots.append((name, root))
        digests.save()
    for line in text_table(("stage", "output", "state", "why"), rows, align="<<<<"):
        click.echo(line)
    if roots:
        click.echo("dataset roots read:")
        shown = [(name, stored_root(root, workdir) + ("" if Path(root).is_dir() else "  (not found)"))
                 for name, root in roots]
        for line in text_table(("", ""), shown, align="<<")[1:]:  # no header row
            click.echo("  " + line)
    click.echo(str(workdir.absolute()))


@main.command("run", context_settings={"ignore_unknown_options": False})
@click.option("--until", "until", default=None, metavar="STAGE",
              help="Last stage to run (a registry name such as crop or prepare-pascal3d).")
@click.option("--dataset", type=click.Choice(list(DATASET_STAGES)), default=None,
              help="The data set whose synth and prepare stages start the chain (default: the work "
                   "directory's, from its annotations.h5; pascal3d in a new one).")
@click.pass_context
def run_command(ctx, until, dataset, **common):
    """Run the chain in order with each stage's default manifest, skipping what is up to date.

    On a work directory of ObjectNet3D (its annotations.h5 says so, or --dataset objectnet3d)
    the chain starts with synth objectnet3d and prepare objectnet3d instead of Pascal3D+'s.

    \b
    Examples:
      posepipe run --until crop
      posepipe run --workdir work --jobs 2
      posepipe run --dataset objectnet3d --workdir work-objectnet3d --until jitter
    """
    from posepipe.core.executor import Step, run_chain
    from posepipe.core.lock import workdir_lock

    def hand_over(result, rest):  # evaluate scores the run the chain just trained
        for step in rest:
            if step.stage == "evaluate":
                step.values = {"run": result.output.name}

    with reported_errors(common["verbose"], what="run"):
        if common["manifest_file"]:
            raise InputError("posepipe run uses each stage's default manifest; pass --manifest to a stage command")
        workdir = Path(common["workdir"])
        held = workdir_dataset(workdir)
        if dataset and held and dataset != held:
            raise InputError(f"holds {held}, not {dataset}", path=workdir / "annotations.h5",
                             hint="a work directory holds one data set: give the other one a work directory of its own")
        chain = dataset_chain(dataset or held or "pascal3d", until)
        steps = [Step(name, after=hand_over if name == "train" else None) for name in chain]
        runner = command_runner(common)
        with workdir_lock(workdir, command="posepipe run", log=echo):
            results = run_chain(steps, workdir, force=common["force"], runner=runner, log=echo,
                                verbose=common["verbose"])
            last = results[-1].output if results else None
        echo(str(last))


for _param in common_options():
    run_command.params.append(_param)


@main.command("demo")
@click.option("--quick", is_flag=True, help="A smaller chain (3 classes, 2 models, 1 epoch), for a first look.")
@click.option("--dataset", type=click.Choice(["pascal3d", "objectnet3d"]), default="pascal3d", show_default=True,
              help="The built-in synthetic data set the chain starts from (one a work directory).")
@click.pass_context
def demo_command(ctx, quick, dataset, **common):
    """The whole chain on the built-in synthetic Pascal3D+: synth, prepare, crop, jitter,
    dictionary, train (re, rg, c, mg, mg+ on the small CNN), evaluate and report.

    Rerunning does nothing (every stage is cached). --manifest FILE overrides keys of the
    [full] / [quick] tables of manifests/demo.toml (manifests/demo_objectnet3d.toml with
    --dataset objectnet3d: synth objectnet3d and prepare objectnet3d first, 5 classes, evaluated
    on its own test set objectnet3d-val, with the toolbox's AP / AVP / AVS of the synthetic
    detections synth writes).

    \b
    Examples:
      posepipe demo
      posepipe demo --quick --workdir demo-work
      posepipe demo --dataset objectnet3d --quick --workdir objectnet3d-demo
    """
    from posepipe.cli.demo import run_demo
    from posepipe.core.lock import workdir_lock

    with reported_errors(common["verbose"], what="demo"):
        workdir = Path(common["workdir"])
        runner = command_runner(common)
        with workdir_lock(workdir, command="posepipe demo", log=echo):
            report = run_demo(workdir, quick, runner, echo, force=common["force"], verbose=common["verbose"],
                              manifest_file=common["manifest_file"], dataset=dataset)
        echo(str(report / "index.html"))


for _param in common_options():
    demo_command.params.append(_param)


if __name__ == "__main__":  # pragma: no cover
    main()
