"""posable: range scans of a person in many poses -> a posable, animatable digital double.

Implements Allen, Curless and Popovic, "Articulated Body Deformation from Range Scan Data"
(SIGGRAPH 2002) as a USD pipeline. ``docs/api.md`` shows a whole build, an evaluation and a posed body
from Python; ``docs/user-guide.md`` the command line.

The names below are imported lazily (PEP 562): ``import pipeline`` costs nothing, and posable's USD
schema plugin is on ``PXR_PLUGINPATH_NAME`` before anything imports ``pxr``.
"""

import os as _os
import sys as _sys
from importlib import import_module as _import_module
from pathlib import Path as _Path

__version__ = "0.1.0"

# usd-core reads PXR_PLUGINPATH_NAME once, when pxr is first imported, and builds its schema registry with the
# first stage; a plugin registered after that has no prim definitions (docs/design.md, "USD facts posable relies
# on"). So the schema plugin is put on the path here, before anything imports pxr;
# pipeline.usd.schemas.register_schemas() is the fallback when pxr came first.
_SCHEMAS = _Path(__file__).resolve().parent.parent / "schemas" / "resources"
if "pxr" not in _sys.modules and _SCHEMAS.is_dir():
    _paths = [p for p in _os.environ.get("PXR_PLUGINPATH_NAME", "").split(_os.pathsep) if p]
    if str(_SCHEMAS) not in _paths:
        _os.environ["PXR_PLUGINPATH_NAME"] = _os.pathsep.join([*_paths, str(_SCHEMAS)])

_API = {
    # sessions and assets
    "load_session": "pipeline.session",
    "Session": "pipeline.session",
    "synthesize": "pipeline.synth.session",
    "open_asset": "pipeline.asset",
    "AssetLayout": "pipeline.asset",
    # building and measuring
    "build": "pipeline.builder",
    "StageReport": "pipeline.builder",
    "STAGE_MODULES": "pipeline.builder",
    "evaluate": "pipeline.metrics",
    "make_executor": "pipeline.executor",
    # the stages' options
    "SolveConfig": "pipeline.stages.solve",
    "TemplateConfig": "pipeline.stages.template",
    "DisplaceConfig": "pipeline.stages.displace",
    "ComposeConfig": "pipeline.stages.compose",
    "BakeOptions": "pipeline.stages.bake",
    "bake": "pipeline.stages.bake",
    # the posable body
    "PosableBody": "pipeline.body.model",
    "edit_rig": "pipeline.body.edits",
    "mirror_pose": "pipeline.body.poses",
    "interpolate_poses": "pipeline.body.poses",
    "Poses": "pipeline.core.kinematics",
    # errors
    "PosableError": "pipeline.errors",
    "InputError": "pipeline.errors",
    "BusyError": "pipeline.errors",
}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    """The public API's names, each imported from its module on first use."""
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'pipeline' has no attribute {name!r}")
    value = getattr(_import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
