"""One interface for per-item work (per scan, per chunk): serial or local processes.

Stages call ``executor.map(fn, items, label=...)``; ``fn`` must be a module-level function
(so it can be sent to another process) taking one item. Results come back in item order as
:class:`Outcome` values: an item whose input is bad (:class:`~pipeline.errors.InputError`)
fails alone and the others still finish; any other exception is an internal error and is
re-raised. A progress bar shows items done when the output is a terminal.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from pipeline.errors import InputError

T = TypeVar("T")
R = TypeVar("R")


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

    def map(self, fn: Callable[[T], R], items: Sequence[T], *, label: str) -> list[Outcome[T, R]]: ...


def progress_bar(label: str, total: int) -> Progress:
    progress = Progress(
        TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        transient=False, disable=not os.isatty(2), refresh_per_second=4,
    )
    progress.add_task(label, total=total)
    return progress


def _guarded(fn: Callable[[T], R], item: T) -> Outcome[T, R]:
    try:
        return Outcome(item, value=fn(item))
    except InputError as exc:
        return Outcome(item, error=exc)


class SerialExecutor:
    """Runs items one after another in this process (the default; easiest to debug)."""

    workers = 1

    def map(self, fn: Callable[[T], R], items: Sequence[T], *, label: str) -> list[Outcome[T, R]]:
        out = []
        with progress_bar(label, len(items)) as progress:
            for item in items:
                out.append(_guarded(fn, item))
                progress.advance(progress.task_ids[0])
        return out


# forkserver, not fork: workers must not inherit the parent's threads (USD, OpenImageIO, rich).
_CONTEXT = multiprocessing.get_context("forkserver")


class ProcessExecutor:
    """Runs items in a pool of local worker processes (``workers`` of them)."""

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers

    def map(self, fn: Callable[[T], R], items: Sequence[T], *, label: str) -> list[Outcome[T, R]]:
        results: dict[int, Outcome[T, R]] = {}
        pool_args = {"max_workers": self.workers, "mp_context": _CONTEXT}
        with progress_bar(label, len(items)) as progress, cf.ProcessPoolExecutor(**pool_args) as pool:
            futures = {pool.submit(_guarded, fn, item): i for i, item in enumerate(items)}
            for future in cf.as_completed(futures):
                results[futures[future]] = future.result()  # internal errors propagate here
                progress.advance(progress.task_ids[0])
        return [results[i] for i in range(len(items))]


def make_executor(workers: int | str | None) -> Executor:
    """``None``/``1``/``"none"`` -> serial; ``N`` -> N local processes; ``"auto"`` -> one per core."""
    if workers in (None, 1, "1", "none"):
        return SerialExecutor()
    if workers == "auto":
        return ProcessExecutor(max(1, os.cpu_count() or 1))
    try:
        n = int(workers)
    except (TypeError, ValueError):
        raise InputError("--workers", f"expected a number, 'auto' or 'none', got {workers!r}") from None
    if n < 1:
        raise InputError("--workers", f"expected at least 1 worker, got {n}")
    return SerialExecutor() if n == 1 else ProcessExecutor(n)


def failures(outcomes: Iterable[Outcome[Any, Any]]) -> list[InputError]:
    """The input errors among ``outcomes``, in item order."""
    return [o.error for o in outcomes if o.error is not None]
