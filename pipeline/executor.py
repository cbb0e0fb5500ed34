"""One interface for per-item work (per scan, per chunk): serial, local processes, or a Dask cluster.

Stages call ``executor.map(fn, items, label=...)``; ``fn`` must be a module-level function
(so it can be sent to another process) taking one item. Results come back in item order as
:class:`Outcome` values: an item whose input is bad (:class:`~pipeline.errors.InputError`)
fails alone and the others still finish; any other exception is an internal error and is
re-raised. A progress bar shows items done when the output is a terminal (``weights``: how
many units each item counts for, e.g. the frames of a bake chunk).

:class:`DaskExecutor` (docs/design.md, "Scale: executors and Dask") runs the items as tasks of a
``distributed`` cluster: a ``LocalCluster`` of worker processes that listens on 127.0.0.1 only and has no dashboard
(a Dask scheduler runs whatever its clients send), or an existing scheduler at
``tcp://host:port``. A worker lost mid-item is the scheduler's to handle: the item is run again
on another worker (up to ``distributed.scheduler.allowed-failures`` times), so ``fn`` must be
safe to rerun (posable's writes are atomic). The workers must see the same file system paths.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
import re
import shutil
import tempfile
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from pipeline.errors import InputError

T = TypeVar("T")
R = TypeVar("R")
_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class Outcome(Generic[T, R]):
    """The result of one item: ``value`` on success, ``error`` (an InputError) on bad input."""

    item: T
    value: R | None = None
    error: InputError | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


class Executor(Protocol):
    """Maps a function over items; see the module docstring for the contract."""

    workers: int

    def map(self, fn: Callable[[T], R], items: Sequence[T], *, label: str,
            weights: Sequence[int] | None = None) -> list[Outcome[T, R]]: ...


def _weights(items: Sequence[Any], weights: Sequence[int] | None) -> list[int]:
    if weights is None:
        return [1] * len(items)
    if len(weights) != len(items):
        raise ValueError(f"need one weight per item: {len(weights)} weights for {len(items)} items")
    return [int(w) for w in weights]


def progress_bar(label: str, total: int) -> Progress:
    progress = Progress(
        TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        transient=False, disable=not os.isatty(2), refresh_per_second=4,
    )
    progress.add_task(label, total=total)
    return progress


def _logged(label: str, done: int, total: int, outcome: Outcome[Any, Any]) -> None:
    """Log one finished item at INFO (``posable -v``): which of how many, and its error if it had one."""
    if outcome.ok:
        _LOG.info("%s: item %d of %d done", label, done, total)
    else:
        _LOG.info("%s: item %d of %d refused: %s", label, done, total, outcome.error)


def _guarded(fn: Callable[[T], R], item: T) -> Outcome[T, R]:
    try:
        return Outcome(item, value=fn(item))
    except InputError as exc:
        return Outcome(item, error=exc)


class SerialExecutor:
    """Runs items one after another in this process (the default; easiest to debug)."""

    workers = 1

    def map(self, fn: Callable[[T], R], items: Sequence[T], *, label: str,
            weights: Sequence[int] | None = None) -> list[Outcome[T, R]]:
        out = []
        units = _weights(items, weights)
        with progress_bar(label, sum(units)) as progress:
            for item, unit in zip(items, units, strict=True):
                out.append(_guarded(fn, item))
                _logged(label, len(out), len(items), out[-1])
                progress.advance(progress.task_ids[0], unit)
        return out


# forkserver, not fork: workers must not inherit the parent's threads (USD, OpenImageIO, rich).
_CONTEXT = multiprocessing.get_context("forkserver")


def _one_blas_thread() -> None:
    """Worker initialiser: one BLAS thread, as the stages run in-process (pipeline.builder.run_stage), so an item
    gives the same bits in a worker as serially."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


class ProcessExecutor:
    """Runs items in a pool of local worker processes (``workers`` of them)."""

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers

    def map(self, fn: Callable[[T], R], items: Sequence[T], *, label: str,
            weights: Sequence[int] | None = None) -> list[Outcome[T, R]]:
        results: dict[int, Outcome[T, R]] = {}
        units = _weights(items, weights)
        pool_args = {"max_workers": self.workers, "mp_context": _CONTEXT, "initializer": _one_blas_thread}
        with progress_bar(label, sum(units)) as progress, cf.ProcessPoolExecutor(**pool_args) as pool:
            futures = {pool.submit(_guarded, fn, item): i for i, item in enumerate(items)}
            for future in cf.as_completed(futures):
                results[futures[future]] = future.result()  # internal errors propagate here
                _logged(label, len(results), len(items), results[futures[future]])
                progress.advance(progress.task_ids[0], units[futures[future]])
        return [results[i] for i in range(len(items))]


_ADDRESS = re.compile(r"^(tcp|tls|inproc|ucx)://[^\s/]+$|^[^\s:/]+:\d+$")


class DaskExecutor:
    """Runs items as tasks on a Dask ``distributed`` cluster (module docstring).

    ``address``: an existing scheduler (``tcp://host:port``); None starts a ``LocalCluster`` of ``workers``
    processes (one thread each) on 127.0.0.1 without a dashboard when first needed. ``retries``: extra tries of
    an item whose function raised (a worker that died is retried by the scheduler regardless). ``scratch``: the
    folder (the asset's) in which a local cluster's workers keep their scratch space, in a private
    ``.dask.tmp-<pid>-<id>`` folder removed when the executor closes (or, after a crash, by the next run that
    holds the asset's lock); None: Dask's default, ``dask-scratch-space`` in the temporary directory, which Dask
    leaves behind. Use it as a context manager, or call :meth:`close`, to stop a local cluster.
    """

    def __init__(self, address: str | None = None, workers: int | None = None, retries: int = 1,
                 connect_timeout: float = 10.0, scratch: str | os.PathLike[str] | None = None) -> None:
        if address is not None and not _ADDRESS.match(address):
            raise InputError("--scheduler", f"expected 'none', 'local' or a scheduler address like "
                                            f"tcp://127.0.0.1:8786, got {address!r}")
        if workers is not None and workers < 1:
            raise InputError("--workers", f"expected at least 1 worker, got {workers}")
        self.address = address
        self._workers = workers
        self.retries = int(retries)
        self.connect_timeout = float(connect_timeout)
        self.scratch = scratch
        self.cluster: Any = None
        self.client: Any = None
        self._scratch: str | None = None

    @property
    def workers(self) -> int:
        if self.client is not None:
            return max(1, len(self.client.scheduler_info(n_workers=-1).get("workers", {})))
        return self._workers or max(1, os.cpu_count() or 1)

    def start(self) -> Any:
        """Connect (or start the local cluster) now; returns the ``distributed.Client``."""
        if self.client is not None:
            return self.client
        import logging

        from distributed import Client, LocalCluster

        quiet = logging.getLogger().getEffectiveLevel() > logging.INFO  # -v shows distributed's own log
        if quiet:
            logging.getLogger("distributed").setLevel(logging.ERROR)
        if self.address is None:
            import dask

            if self.scratch is not None:
                os.makedirs(self.scratch, exist_ok=True)
                self._scratch = tempfile.mkdtemp(prefix=f".dask.tmp-{os.getpid()}-", dir=self.scratch)
            # Loopback only, no dashboard; the scheduler's small HTTP server (health, metrics) on a free port.
            # Workers keep glibc's adaptive malloc: the nanny's default MALLOC_TRIM_THRESHOLD_ (65536) also fixes
            # the mmap threshold, so every large numpy temporary becomes fresh pages, which slows a bake
            # (docs/results.md).
            settings: dict[str, Any] = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}
            if self._scratch is not None:  # the scheduler's and nannies' scratch space too, not only the workers'
                settings["temporary-directory"] = self._scratch
            with dask.config.set(settings):
                self.cluster = LocalCluster(n_workers=self._workers or max(1, os.cpu_count() or 1),
                                            threads_per_worker=1, processes=True, host="127.0.0.1",
                                            dashboard_address=None, worker_dashboard_address=None,
                                            silence_logs=logging.ERROR if quiet else logging.INFO,
                                            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                            local_directory=self._scratch)
            self.client = Client(self.cluster, set_as_default=False)
        else:
            try:
                self.client = Client(self.address, timeout=self.connect_timeout, set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise InputError("--scheduler", f"cannot reach the Dask scheduler at {self.address}: {exc}") from None
        return self.client

    def close(self) -> None:
        """Disconnect; stop the local cluster if this executor started it."""
        client, cluster, scratch = self.client, self.cluster, self._scratch
        self.client = self.cluster = self._scratch = None
        try:
            if client is not None:
                client.close()
            if cluster is not None:
                cluster.close()
        finally:
            if scratch is not None:
                shutil.rmtree(scratch, ignore_errors=True)

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def map(self, fn: Callable[[T], R], items: Sequence[T], *, label: str,
            weights: Sequence[int] | None = None) -> list[Outcome[T, R]]:
        from distributed import as_completed

        units = _weights(items, weights)
        if not items:
            return []
        client = self.start()
        token = uuid.uuid4().hex[:8]
        futures = [client.submit(_guarded, fn, item, key=f"{label.split()[0]}-{token}-{i}", pure=False,
                                 retries=self.retries) for i, item in enumerate(items)]
        index = {f.key: i for i, f in enumerate(futures)}
        results: dict[int, Outcome[T, R]] = {}
        try:
            with progress_bar(label, sum(units)) as progress:
                for future in as_completed(futures, loop=client.loop):
                    i = index[future.key]
                    results[i] = future.result()  # internal errors (and KilledWorker) propagate here
                    _logged(label, len(results), len(items), results[i])
                    progress.advance(progress.task_ids[0], units[i])
        except BaseException:
            client.cancel(futures)
            raise
        return [results[i] for i in range(len(items))]


def make_executor(workers: int | str | Executor | None, scheduler: str | None = None,
                  scratch: str | os.PathLike[str] | None = None) -> Executor:
    """The executor for ``--workers`` and ``--scheduler``.

    ``scheduler`` None/``"none"``: ``workers`` None/``1``/``"none"`` -> serial; ``N`` -> N local processes;
    ``"auto"`` -> one per core. ``"local"``: a :class:`DaskExecutor` with a ``LocalCluster`` of ``workers``
    processes (one per core for None/``"auto"``). Anything else is a scheduler address (``tcp://host:port``).
    An executor passed as ``workers`` is returned as it is. ``scratch``: where a local cluster keeps its
    workers' scratch space (:class:`DaskExecutor`; posable's commands pass the asset folder).
    """
    if hasattr(workers, "map"):
        return workers  # type: ignore[return-value]
    if scheduler not in (None, "", "none"):
        n = None if workers in (None, "auto") else _count(workers)
        return DaskExecutor(None if scheduler == "local" else str(scheduler), n, scratch=scratch)
    if workers in (None, 1, "1", "none"):
        return SerialExecutor()
    if workers == "auto":
        return ProcessExecutor(max(1, os.cpu_count() or 1))
    n = _count(workers)
    return SerialExecutor() if n == 1 else ProcessExecutor(n)


def _count(workers: int | str | None) -> int:
    try:
        n = int(workers)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError("--workers", f"expected a number, 'auto' or 'none', got {workers!r}") from None
    if n < 1:
        raise InputError("--workers", f"expected at least 1 worker, got {n}")
    return n


def close_executor(executor: Executor) -> None:
    """Stop what ``executor`` started (a Dask cluster); nothing for the others."""
    close = getattr(executor, "close", None)
    if close is not None:
        close()


def failures(outcomes: Iterable[Outcome[Any, Any]]) -> list[InputError]:
    """The input errors among ``outcomes``, in item order."""
    return [o.error for o in outcomes if o.error is not None]
