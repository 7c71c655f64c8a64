"""What a stage is: a plain ``run(manifest, inputs) -> outputs`` function and its description.

A stage module in ``posepipe.stages`` defines one module-level ``STAGE = Stage(...)``, and a row
of :mod:`posepipe.stages.registry` names it (with its command and its summary). No Click in
here: :mod:`posepipe.cli.app` turns the declared :class:`Option` and :class:`Argument` entries
into command-line flags, and the tests call
:func:`posepipe.core.executor.execute_stage` (or ``STAGE.run`` directly) with the same registry.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Option:
    """A command-line flag that sets one manifest key.

    ``flags``: e.g. ``("--k",)`` or ``("--flip/--no-flip",)`` for a boolean pair.
    ``key``: dotted manifest key it sets. ``parse``: turns the flag's string into the manifest
    value (e.g. a grid ``-4..4:2`` into a list); it may raise :class:`~posepipe.core.errors.InputError`.
    ``is_flag``: a boolean switch (``--strict``) that sets True when given.
    ``action``: makes the flag a separate action instead of a manifest key (e.g. ``jitter
    --preview OBJECT``): when given, the CLI calls ``action(value, manifest, workdir, log)``
    (the stage's effective manifest, without this flag) instead of running the stage, and prints
    the path it returns as the last line. ``key`` is then only a name.
    """

    flags: tuple[str, ...]
    key: str
    help: str
    parse: Callable[[str], Any] | None = None
    is_flag: bool = False
    metavar: str | None = None
    choices: tuple[str, ...] | None = None
    multiple: bool = False
    action: Callable[..., Any] | None = None


@dataclass(frozen=True)
class Argument:
    """A positional command-line argument that sets one manifest key."""

    name: str
    key: str
    help: str
    required: bool = True
    parse: Callable[[str], Any] | None = None
    multiple: bool = False  # takes any number of values (``report RUN ...``): the key gets a list


@dataclass(frozen=True)
class Check:
    """Extra validation of one manifest key beyond the type of its default value.

    ``types``: accepted Python types (default: the default value's type; int is accepted
    for float). ``choices``: allowed values. ``min`` / ``max``: inclusive bounds for numbers
    (applied to every element of a list).
    """

    types: tuple[type, ...] | None = None
    choices: tuple[Any, ...] | None = None
    min: float | None = None
    max: float | None = None


@dataclass(frozen=True)
class Producer:
    """An input that a stage has another stage make, when it is missing or stale: ``stage`` (a
    registry name) run with ``values`` (dotted manifest keys, as flags set them) through the cache,
    before the stage that reads it is planned (:func:`posepipe.core.executor.make_inputs`).
    ``what`` names it in messages, e.g. ``"the pose dictionary (K = 16, axis-angle)"``.
    """

    stage: str
    values: dict
    what: str


@dataclass
class StageInputs:
    """Everything a stage's ``run`` gets besides its manifest.

    ``paths``: named, resolved input paths (dataset folders or files, upstream outputs).
    ``output``: where to write; a temporary path in the output's folder, renamed into place by
    the executor only after ``run`` returns. ``final_output``: where it will end up.
    ``scratch``: a folder that survives an interrupted run of the same cache key (for
    checkpoints and resume); removed after success. ``runner``: the parallel map helper.
    ``log``: prints one line for the user. ``key``: the cache key of this run.
    """

    paths: dict[str, Path]
    output: Path
    final_output: Path
    workdir: Path
    scratch: Path
    runner: Any
    log: Callable[[str], None]
    key: str = ""
    verbose: bool = False


@dataclass(frozen=True)
class Stage:
    """A stage of the pipeline.

    ``name``: registry name, e.g. ``"prepare-pascal3d"`` (its summary is in the registry's row).
    ``version``: bump to invalidate caches when the stage's computation changes. ``output``: the
    output path relative to the work directory (a string, or a function of the effective
    manifest). ``output_kind``: ``"h5"`` (one HDF5 file; the cache stamp goes into its attributes)
    or ``"dir"`` (a folder; the stamp is ``posepipe-stage.json`` inside it). ``inputs``:
    ``(manifest, workdir) -> {name: path}``, every file or folder the result depends on (upstream
    outputs and dataset files). ``upstream``: stage names whose outputs are inputs (the chain order
    of ``posepipe run`` and ``status`` is derived from them).
    ``defaults``: optional ``(cli_values) -> dict`` returning the default manifest; the default
    is ``manifests/<module>.toml``. ``checks``: extra validation per dotted key.
    ``instances``, ``producers``: see the fields' comments. ``run``: ``(manifest, StageInputs) -> dict``; the dict may
    hold ``"summary"`` (text printed before the last line) and ``"attrs"`` (extra HDF5 root
    attributes / stamp entries).
    """

    name: str
    version: int
    run: Callable[[dict, StageInputs], dict]
    output: str | Callable[[dict], str]
    inputs: Callable[[dict, Path], dict[str, Path]]
    output_kind: str = "h5"
    upstream: tuple[str, ...] = ()
    options: tuple[Option | Argument, ...] = ()
    checks: dict[str, Check] = field(default_factory=dict)
    defaults: Callable[[dict], dict] | None = None
    examples: str = ""
    manifest_name: str | None = None
    # For stages with arguments (train MODEL, evaluate RUN): the CLI values of each existing
    # output in a work directory, so `posepipe status` can list them.
    instances: Callable[[Path], list[dict]] | None = None
    # The dataset folder whose files the stage reads, ``(manifest, workdir) -> Path | None``
    # (shown by `posepipe status`).
    dataset_root: Callable[[dict, Path], Path | None] | None = None
    # Manifest keys added to the stage after outputs were made, each (dotted key -> value) with the
    # value that computes what the stage computed before the key existed: while a key holds it, it
    # is left out of the cache key (posepipe.core.manifest.key_manifest), so those outputs stay up to
    # date; any other value is part of the key like every other key.
    neutral: dict[str, Any] = field(default_factory=dict)
    # Inputs made by another stage first, ``(manifest) -> {input name: Producer}`` (e.g. the pose
    # dictionary a train run needs): the executor runs each producer through the cache before it
    # plans this stage, and ``posepipe status`` shows their outputs; the input's path in ``inputs``
    # is the producer's output (:func:`posepipe.core.executor.produced_output`).
    producers: Callable[[dict], dict[str, Producer]] | None = None
    # For a stage whose interrupted runs keep their finished work in the scratch folder: a note on
    # that work for `posepipe status` (how much is done), ``(scratch folder) -> str | None``.
    progress: Callable[[Path], str | None] | None = None

    def output_path(self, manifest: dict) -> str:
        return self.output(manifest) if callable(self.output) else self.output
