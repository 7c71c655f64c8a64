"""The small synthetic chain of the reliability and scale-out tests, and how to run it.

- :data:`CHAIN`: three classes, 48-pixel images, one ``rg`` run, as ``(stage name, manifest
  values)`` pairs, each stage's values exactly as the CLI flags of :func:`cli_args` set them, so
  an in-process run and a ``posepipe`` subprocess have the same cache key and write the same bytes.
- :func:`build_chain`: run it in-process; :func:`cli`: one command in-process (click's runner);
  :func:`assert_one_error_line`: the one-line error the CLI promises for bad input.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from posepipe.core import registry
from posepipe.core.executor import execute_stage, output_path
from posepipe.core.manifest import effective_manifest
from posepipe.core.parallel import Runner
from posepipe.core.stage import Argument

from helpers.processes import environment

CLASSES = ["car", "chair", "bus"]
SIZE = 48
MODEL = "rg"
RUN = f"{MODEL}-axis-angle"

# The chain of `posepipe demo --quick` with one model: every stage, small and fast.
CHAIN: list[tuple[str, dict]] = [
    ("synth-pascal3d", {"per_class": 8, "classes": CLASSES, "seed": 0}),
    ("prepare-pascal3d", {}),
    ("synth-renderforcnn", {"per_class": 24, "classes": CLASSES, "seed": 0, "resolution_percentage": 12}),
    ("prepare-renderforcnn", {"size": SIZE}),
    ("crop", {"size": SIZE}),
    ("jitter", {"size": SIZE}),
    ("dictionary", {"k": 8, "reduce_k": True}),
    ("train", {"model": MODEL, "network.backbone": "small", "network.image_size": SIZE, "epochs": 1,
               "trials": 1, "seed": 0, "data.steps_per_epoch": 6, "device": "cpu"}),
    ("evaluate", {"run": RUN}),
    ("report", {"runs": [RUN]}),
]
VALUES = dict(CHAIN)


def chain_until(name: str) -> list[tuple[str, dict]]:
    names = [n for n, _ in CHAIN]
    return CHAIN[: names.index(name) + 1]


def quiet_runner(jobs: int = 1, **kwargs) -> Runner:
    return Runner(jobs=jobs, show_progress=False, **kwargs)


def build_chain(workdir: Path, until: str, runner: Runner | None = None) -> dict[str, float]:
    """Run the chain in-process up to ``until``; returns each stage's seconds."""
    seconds = {}
    for name, values in chain_until(until):
        result = execute_stage(name, workdir, values=values, runner=runner or quiet_runner())
        seconds[name] = result.seconds
    return seconds


def stage_output(name: str, workdir: Path, values: dict | None = None) -> Path:
    stage = registry.load(name)
    return output_path(stage, effective_manifest(stage, VALUES.get(name, {}) if values is None else values),
                       Path(workdir))


def cli_args(name: str, values: dict) -> list[str]:
    """The ``posepipe`` command words and flags that set exactly ``values`` (dotted keys)."""
    stage = registry.load(name)
    args = list(registry.entry(name).command)
    used = set()
    for param in stage.options:
        if param.key not in values or (not isinstance(param, Argument) and param.action is not None):
            continue
        value = values[param.key]
        used.add(param.key)
        if isinstance(param, Argument):
            args += [str(v) for v in value] if param.multiple else [str(value)]
        elif param.is_flag:
            args += [param.flags[0]] if value else []
        elif "/" in param.flags[0]:
            positive, negative = param.flags[0].split("/")
            args.append(positive if value else negative)
        else:
            args += [param.flags[0], ",".join(map(str, value)) if isinstance(value, list) else str(value)]
    missing = set(values) - used
    if missing:
        raise ValueError(f"no flag of {name} sets {sorted(missing)}")
    return args


def move_aside(path: Path, where: Path) -> Path:
    """Move an output out of the work directory (to compare with or restore later)."""
    where.mkdir(parents=True, exist_ok=True)
    target = where / f"{path.name}-{time.monotonic_ns()}"
    shutil.move(str(path), target)
    return target


def remove(path: Path) -> None:
    path = Path(path)
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def fresh_workdir(synthetic_data: Path, tmp: Path) -> Path:
    """A new work directory holding a copy of the synthetic data (its own absolute paths)."""
    workdir = Path(tmp) / "work"
    shutil.copytree(synthetic_data, workdir / "data")
    return workdir


def cli(workdir: Path, *args: str, env: dict | None = None):
    """``posepipe ARGS --workdir W --jobs 1`` in-process (click's CliRunner); stdout and stderr together."""
    from click.testing import CliRunner

    from posepipe.cli.app import main

    jobs = [] if "--jobs" in args or (args and args[0] == "status") else ["--jobs", "1"]
    return CliRunner().invoke(main, [*args, "--workdir", str(workdir), *jobs], env=environment(env))


def error_lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("posepipe: error:")]


def assert_one_error_line(result, path, *phrases: str, exit_code: int = 2) -> str:
    """Exit status 2, exactly one ``posepipe: error:`` line naming ``path`` (and ``phrases``), no traceback."""
    output = result.output
    assert result.exit_code == exit_code, output
    assert "Traceback" not in output, output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    lines = error_lines(output)
    assert len(lines) == 1, output
    assert str(path) in lines[0], lines[0]
    for phrase in phrases:
        assert phrase in lines[0], lines[0]
    return lines[0]
