"""``posable evaluate``: the measured figures of an asset against a virtual session's truth.

Only this package reads ``truth/`` (:mod:`pipeline.metrics.truth`). Each section is a module with

* ``NAME``: the key of its dict in the result;
* ``needs(layout, session) -> Path``: the layer whose presence means its stage has run;
* ``section(layout, session, truth_dir) -> dict``: plain numbers with stable keys (``docs/metrics.md``);
* ``rows(result) -> list[(label, value)]``: its headline figures for the table.

``posable evaluate --json FILE`` writes them all.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from importlib import import_module
from pathlib import Path
from types import ModuleType
from typing import Any

from rich.table import Table

from pipeline.asset import AssetLayout, open_asset
from pipeline.errors import InputError
from pipeline.session import Session, load_session

SECTION_MODULES = ("markers", "solve", "displacement", "interpolation", "bake")
"""In the order of the stages they measure."""


def sections() -> list[ModuleType]:
    """The section modules, in :data:`SECTION_MODULES` order."""
    return [import_module(f"pipeline.metrics.{name}") for name in SECTION_MODULES]


def measure(layout: AssetLayout, session: Session, truth_dir: Path,
            only: Sequence[str] | None = None) -> dict[str, Any]:
    """Every section whose stage has run (or those of them named in ``only``); sections of stages not yet run are
    left out."""
    unknown = sorted(set(only or ()) - set(SECTION_MODULES))
    if unknown:
        raise InputError("only", f"unknown section(s) {', '.join(unknown)} (known: {', '.join(SECTION_MODULES)})")
    out: dict[str, Any] = {"session": session.name, "truth": str(truth_dir)}
    for module in sections():
        if (only is None or module.NAME in only) and module.needs(layout, session).is_file():
            out[module.NAME] = module.section(layout, session, truth_dir)
    return out


def evaluate(asset: str | os.PathLike[str], truth: str | os.PathLike[str] | None = None,
             only: Sequence[str] | None = None) -> dict[str, Any]:
    """The figures of ``posable evaluate`` for the built asset folder ``asset``: one dict per section
    (``docs/metrics.md``). ``truth``: the virtual session's truth folder (default the session's ``truth/``);
    ``only``: these sections of :data:`SECTION_MODULES` (default every one whose stage has run)."""
    layout, session_dir = open_asset(asset)
    session = load_session(session_dir)
    return measure(layout, session, Path(truth) if truth is not None else session.truth_dir, only)


def is_metrics_file(path: str | os.PathLike[str]) -> bool:
    """True for a file ``posable evaluate --json`` wrote: a JSON object naming its session and truth."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(data, dict) and isinstance(data.get("session"), str) and isinstance(data.get("truth"), str)


def metrics_table(result: dict[str, Any]) -> Table:
    """The headline figures of ``posable evaluate`` as a table."""
    table = Table(title="evaluation against the virtual session's truth")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for module in sections():
        if module.NAME in result:
            for label, value in module.rows(result[module.NAME]):
                table.add_row(label, value)
    return table
