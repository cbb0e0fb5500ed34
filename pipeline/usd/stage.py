"""Creating USD stages the way every posable layer is authored: metres, Y up, a default prim.

The schema plugin must be registered before the first stage exists (usd-core registers
codeless schemas only then), so every stage is made through :func:`new_stage`.
"""

from __future__ import annotations

from typing import Any


def new_stage(default_prim: str, prim_type: str = "Xform") -> tuple[Any, Any]:
    """An in-memory stage (metersPerUnit 1, upAxis Y) and its default prim ``/<default_prim>``."""
    from pipeline.usd.schemas import register_schemas

    register_schemas()
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.meters)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    prim = stage.DefinePrim(f"/{default_prim}", prim_type)
    stage.SetDefaultPrim(prim)
    return stage, prim
