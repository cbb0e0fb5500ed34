"""The one place that registers posable's USD schema plugin (``schemas/``).

usd-core builds its schema registry when the first stage is created; a plugin registered
later is known as a type but has no prim definitions (notes/usd-26.11.md §6). So every
module that makes a stage calls :func:`register_schemas` first (through
:func:`pipeline.usd.stage.new_stage`), and it registers at most once per process.
"""

from __future__ import annotations

import functools
from pathlib import Path

SCHEMA_RESOURCES = Path(__file__).resolve().parent.parent.parent / "schemas" / "resources"


@functools.cache
def register_schemas() -> tuple[str, ...]:
    """Register the plugin if it exists; returns the names of the plugins registered."""
    from pxr import Plug

    if not (SCHEMA_RESOURCES / "plugInfo.json").is_file():
        return ()
    return tuple(p.name for p in Plug.Registry().RegisterPlugins(str(SCHEMA_RESOURCES)))
