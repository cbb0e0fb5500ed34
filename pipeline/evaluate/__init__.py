"""``posable evaluate``: the measured figures of an asset against a virtual session's truth.

Only this package reads ``truth/`` (:mod:`pipeline.evaluate.truth`). Each section is a module with

* ``NAME``: the key of its dict in the result;
* ``needs(layout, session) -> Path``: the layer whose presence means its stage has run;
* ``section(layout, session, truth_dir) -> dict``: plain numbers with stable keys (``docs/metrics.md``);
* ``rows(result) -> list[(label, value)]``: its headline figures for the table.

``posable evaluate --json FILE`` writes them all.
"""

from __future__ import annotations

from importlib import import_module
from pathlib import Path
from types import ModuleType
from typing import Any

from rich.table import Table

from pipeline.asset import AssetLayout
from pipeline.session import Session

SECTION_MODULES = ("markers", "solve", "displacement", "interpolation", "bake")
"""In the order of the stages they measure."""


def sections() -> list[ModuleType]:
    """The section modules, in :data:`SECTION_MODULES` order."""
    return [import_module(f"pipeline.evaluate.{name}") for name in SECTION_MODULES]


def evaluate(layout: AssetLayout, session: Session, truth_dir: Path) -> dict[str, Any]:
    """Every section whose stage has run; sections of stages not yet run are left out."""
    out: dict[str, Any] = {"session": session.name, "truth": str(truth_dir)}
    for module in sections():
        if module.needs(layout, session).is_file():
            out[module.NAME] = module.section(layout, session, truth_dir)
    return out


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
