"""posable: range scans of a person in many poses -> a posable, animatable digital double.

Implements Allen, Curless and Popovic, "Articulated Body Deformation from Range Scan Data"
(SIGGRAPH 2002) as a USD pipeline. See ``docs/`` for the user guide.
"""

import os as _os
import sys as _sys
from pathlib import Path as _Path

__version__ = "0.1.0"

# usd-core reads PXR_PLUGINPATH_NAME once, when pxr is first imported, and builds its schema
# registry with the first stage; a plugin registered after that has no prim definitions
# (notes/usd-26.11.md section 6). So posable's schema plugin is put on the path here, before
# anything imports pxr; pipeline.usd.schemas.register_schemas() is the fallback when pxr came first.
_SCHEMAS = _Path(__file__).resolve().parent.parent / "schemas" / "resources"
if "pxr" not in _sys.modules and _SCHEMAS.is_dir():
    _paths = [p for p in _os.environ.get("PXR_PLUGINPATH_NAME", "").split(_os.pathsep) if p]
    if str(_SCHEMAS) not in _paths:
        _os.environ["PXR_PLUGINPATH_NAME"] = _os.pathsep.join([*_paths, str(_SCHEMAS)])
