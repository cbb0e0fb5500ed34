"""The per-item executor: order, per-item input errors, serial == processes."""

from __future__ import annotations

import pytest

from pipeline.errors import InputError
from pipeline.executor import ProcessExecutor, SerialExecutor, failures, make_executor


def _square_or_reject(x: int) -> int:
    if x == 3:
        raise InputError(f"item{x}", "bad item")
    return x * x


def _crash(x: int) -> int:
    raise RuntimeError("internal")


@pytest.mark.parametrize("executor", [SerialExecutor(), ProcessExecutor(2)])
def test_map_keeps_order_and_isolates_bad_items(executor):
    outcomes = executor.map(_square_or_reject, list(range(6)), label="t")
    assert [o.item for o in outcomes] == list(range(6))
    assert [o.value for o in outcomes if o.ok] == [0, 1, 4, 16, 25]
    assert [str(e) for e in failures(outcomes)] == ["item3: bad item"]


@pytest.mark.parametrize("executor", [SerialExecutor(), ProcessExecutor(2)])
def test_internal_errors_propagate(executor):
    with pytest.raises(RuntimeError, match="internal"):
        executor.map(_crash, [1, 2], label="t")


def test_make_executor():
    assert isinstance(make_executor("none"), SerialExecutor)
    assert make_executor("2").workers == 2
    with pytest.raises(InputError, match="--workers"):
        make_executor("many")
