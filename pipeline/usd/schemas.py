"""The one place that knows posable's USD schema plugin (``schemas/``) is registered.

usd-core builds its schema registry when the first stage is created; a plugin registered
later is known as a type but has no prim definitions (docs/design.md, "USD facts posable relies on"). Importing
``pipeline`` puts the plugin on ``PXR_PLUGINPATH_NAME`` before ``pxr`` is imported, which covers
every stage of the process and of its workers. :func:`register_schemas` checks that it worked
and registers explicitly when ``pxr`` was imported first; if even that is too late (a stage
already existed), it raises rather than let marker prims silently lose their schema.
"""

from __future__ import annotations

import functools

from pipeline import _SCHEMAS as SCHEMA_RESOURCES

MARKER_TYPE = "PosableMarker"
PROVENANCE_API = "PosableProvenanceAPI"


@functools.cache
def register_schemas() -> None:
    """Make sure posable's schemas are in the registry (idempotent)."""
    from pxr import Plug, Usd

    if Usd.SchemaRegistry().FindConcretePrimDefinition(MARKER_TYPE) is not None:
        return
    Plug.Registry().RegisterPlugins(str(SCHEMA_RESOURCES))
    if Usd.SchemaRegistry().FindConcretePrimDefinition(MARKER_TYPE) is None:
        raise RuntimeError(
            "posable's USD schemas could not be registered: a USD stage was created before "
            "pipeline was imported; import pipeline first (or set PXR_PLUGINPATH_NAME to "
            f"{SCHEMA_RESOURCES})")
