"""The registry of stages: the table the CLI, ``posepipe run``/``status`` and the tests read.

A :class:`Registry` is a table of :class:`Entry` rows, one per stage: its name, the module that
defines its ``STAGE``, its command path and its one-line summary. Stage modules are imported
lazily (the CLI lists every command and summary without importing the stages' libraries), so
the rows carry what ``posepipe --help`` shows. The chain order that ``posepipe run`` follows is
not written down: :meth:`Registry.chain` derives it from the ``upstream`` names each stage
declares, ties broken by the order of the rows.

This module holds no stage: the application's table is ``REGISTRY`` in the module named by
:data:`DEFAULT_MODULE` (``posepipe.stages.registry``), imported on first use. The product reads
the registry in force through :func:`current` (or the module-level :func:`entry`, :func:`load`,
:func:`chain`, :func:`entries`); a test swaps it with ``with use_registry(default().with_entries(...)):``
instead of patching globals.
"""

from __future__ import annotations

import contextlib
import graphlib
import heapq
import importlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field

from posepipe.core.stage import Stage

# The application's stage table: the one name of the layer above that this module knows, imported
# when a registry is first needed, so that any process (a worker, a test, a user of the Python API)
# finds the stages without the CLI having run.
DEFAULT_MODULE = "posepipe.stages.registry"


@dataclass(frozen=True)
class Entry:
    """One stage of a registry: what the CLI shows of it without importing its module."""

    name: str  # registry name, e.g. "prepare-pascal3d"
    module: str  # dotted module whose ``STAGE`` is the stage, e.g. "posepipe.stages.prepare_pascal3d"
    command: tuple[str, ...]  # CLI path, e.g. ("prepare", "pascal3d")
    summary: str  # one line: `posepipe --help` and the first line of the command's help
    stage: Stage | None = field(default=None, compare=False, repr=False)  # an in-memory stage (tests): no import
    # False: a stage of another data set's chain (e.g. ObjectNet3D's synth and prepare), run by its
    # own command; `posepipe run` and the chain order leave it out.
    in_chain: bool = True


def chain_order(upstream: Mapping[str, Iterable[str]]) -> list[str]:
    """The stages of ``upstream`` (name -> names of the stages it reads from) in an order that puts
    every stage after its upstream ones; among the stages ready at once, the one first in
    ``upstream``'s own order comes first, so the order is stable.

    A name that is not a key of ``upstream`` or a cycle raises :class:`ValueError` naming it.
    """
    rank = {name: i for i, name in enumerate(upstream)}
    graph = {name: tuple(ups) for name, ups in upstream.items()}
    for name, ups in graph.items():
        for up in ups:
            if up not in rank:
                raise ValueError(f"stage {name!r} names an unknown upstream stage {up!r}")
    sorter = graphlib.TopologicalSorter(graph)
    try:
        sorter.prepare()
    except graphlib.CycleError as exc:
        raise ValueError(f"the stages' upstream names form a cycle: {' -> '.join(exc.args[1])}") from None
    ready: list[tuple[int, str]] = []
    order: list[str] = []
    while sorter.is_active():
        for name in sorter.get_ready():
            heapq.heappush(ready, (rank[name], name))
        _, name = heapq.heappop(ready)
        order.append(name)
        sorter.done(name)
    return order


class Registry:
    """An immutable table of stages: look-up by name, lazy loading, the chain order."""

    def __init__(self, entries: Iterable[Entry]):
        self.entries: tuple[Entry, ...] = tuple(entries)
        self.by_name: dict[str, Entry] = {}
        for e in self.entries:
            if e.name in self.by_name:
                raise ValueError(f"stage {e.name!r} registered twice")
            self.by_name[e.name] = e

    def __iter__(self) -> Iterator[Entry]:
        return iter(self.entries)

    def __contains__(self, name: str) -> bool:
        return name in self.by_name

    def entry(self, name: str) -> Entry:
        from posepipe.core.errors import InputError, did_you_mean

        try:
            return self.by_name[name]
        except KeyError:
            raise InputError(f"unknown stage {name!r}",
                             hint=did_you_mean(name, self.by_name, "see `posepipe --help`")) from None

    def load(self, name: str) -> Stage:
        """The entry's in-memory stage, else import the entry's module and return its ``STAGE``."""
        e = self.entry(name)
        if e.stage is not None:
            return e.stage
        stage = importlib.import_module(e.module).STAGE
        if stage.name != e.name:
            raise RuntimeError(f"{e.module} defines stage {stage.name!r}, registry says {e.name!r}")
        return stage

    def upstream(self) -> dict[str, tuple[str, ...]]:
        """Each stage's declared upstream names, in the order of the rows (imports every stage)."""
        return {e.name: self.load(e.name).upstream for e in self.entries}

    def chain(self, until: str | None = None) -> list[str]:
        """Stage names in chain order (:func:`chain_order` of the declared upstream names of the
        entries ``in_chain``), up to and including ``until``."""
        if until is not None and not self.entry(until).in_chain:
            from posepipe.core.errors import InputError

            raise InputError(f"stage {until!r} is not in the chain of `posepipe run`",
                             hint=f"run it by its command, `posepipe {' '.join(self.entry(until).command)}`")
        names = chain_order({e.name: self.load(e.name).upstream for e in self.entries if e.in_chain})
        return names if until is None else names[: names.index(until) + 1]

    def with_entries(self, *entries: Entry) -> Registry:
        """A new registry: this one's entries followed by ``entries``."""
        return Registry(self.entries + tuple(entries))


_default: Registry | None = None
_current: Registry | None = None


def default() -> Registry:
    """The application's registry: ``REGISTRY`` of :data:`DEFAULT_MODULE`."""
    global _default
    if _default is None:
        table: Registry = importlib.import_module(DEFAULT_MODULE).REGISTRY
        _default = table
        return table
    return _default


def current() -> Registry:
    """The registry in force (:func:`default` unless :func:`use_registry` or :func:`set_registry` changed it)."""
    return default() if _current is None else _current


def set_registry(registry: Registry | None) -> Registry | None:
    """Make ``registry`` the one in force for this process (``None``: the default); return the previous one."""
    global _current
    previous, _current = _current, registry
    return previous


@contextlib.contextmanager
def use_registry(registry: Registry) -> Iterator[Registry]:
    """Within the block, ``registry`` is in force; the previous one is restored afterwards."""
    previous = set_registry(registry)
    try:
        yield registry
    finally:
        set_registry(previous)


def entries() -> tuple[Entry, ...]:
    return current().entries


def entry(name: str) -> Entry:
    return current().entry(name)


def load(name: str) -> Stage:
    return current().load(name)


def chain(until: str | None = None) -> list[str]:
    return current().chain(until)
