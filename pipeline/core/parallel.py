"""The parallel runner: one helper that maps a function over work items with joblib.

Backends: ``loky`` (processes, the default), ``threading``, and ``dask`` (joblib's dask
backend on a ``dask.distributed`` cluster given by ``scheduler``, e.g. ``tcp://host:8786``).
Results always come back in item order, so a stage that writes them as they come produces
the same bytes for ``jobs=1``, ``jobs=2`` and dask. Results are yielded lazily (bounded
memory): a stage can write each result before the next ones are computed.
"""

from __future__ import annotations

import contextlib
import pickle
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

from posepipe.core.errors import InputError
from posepipe.core.progress import progress

BACKENDS = ("loky", "threading", "dask")

# loky replaces a worker whose memory grew by more than 300 MB over its tasks (its leak check,
# with psutil), as a training that preloads its images does; the work goes on in a fresh worker
# and every result comes back, so its warning about it is noise to a user
warnings.filterwarnings("ignore", message="A worker stopped while some jobs were given to the executor",
                        category=UserWarning)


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

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any], desc: str = "", total: int | None = None,
            unit: str = "item", batch_size: int | str = "auto") -> Iterator[Any]:
        """Yield ``fn(item)`` for every item, in order, with a progress bar."""
        items = list(items)
        total = len(items) if total is None else total
        sequential = self.jobs == 1 and self.backend != "dask"
        if not sequential and self.backend != "threading":
            check_picklable(fn, items)
        bar = progress(total=total, desc=desc, unit=unit, disable=not self.show_progress)
        with bar:
            if sequential:
                for item in items:
                    result = fn(item)
                    bar.update(1)
                    yield result
                return
            import joblib

            with self._backend_context() as n_jobs:
                parallel = joblib.Parallel(n_jobs=n_jobs, return_as="generator", batch_size=batch_size,
                                           pre_dispatch="2*n_jobs")
                for result in parallel(joblib.delayed(fn)(item) for item in items):
                    bar.update(1)
                    yield result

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


def check_picklable(fn: Callable, items: list) -> None:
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
