"""USD layers of range scans: ``scans/<scan>.usdc`` (ingest; docs/design.md, "Stages and the asset folder").

Prim tree::

    /<scan>            Xform, default prim; customData "posable:scan" = scan metadata
        /surface       Mesh, subdivisionScheme "none", primvars:displayColor (vertex)

Points are metres. The marker stage adds its prims under ``/<scan>/markers``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.usd.stage import new_stage


def scan_stage(name: str, points: np.ndarray, faces: np.ndarray, colours: np.ndarray,
               metadata: Mapping[str, Any]) -> Any:
    """An in-memory stage holding one scan.

    ``points (N, 3) float64`` metres, ``faces (F, 3) int64``, ``colours (N, 3) uint8``;
    ``metadata`` (scanner, pitch, data set, source file digest ...) goes to the prim's customData.
    """
    from pxr import Sdf, UsdGeom, Vt

    stage, root = new_stage(name)
    for key, value in metadata.items():
        if isinstance(value, list | tuple) and all(isinstance(v, float) for v in value):
            value = Vt.DoubleArray(value)  # a matrix's 16 numbers (``scannerToPosable``)
        root.SetCustomDataByKey(f"posable:scan:{key}", value)
    mesh = UsdGeom.Mesh.Define(stage, root.GetPath().AppendChild("surface"))
    vt_points = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, dtype=np.float32))
    mesh.CreatePointsAttr(vt_points)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.ravel(), dtype=np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(vt_points))
    colour = mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
    colour.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(colours, dtype=np.float32) / np.float32(255.0)))
    mesh.GetPrim().CreateAttribute("posable:colourRGB8", Sdf.ValueTypeNames.UCharArray, custom=True).Set(
        Vt.UCharArray.FromNumpy(np.ascontiguousarray(colours.ravel(), dtype=np.uint8)))
    return stage


def read_scan_layer(path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """``(points (N,3) float64 metres, faces (F,3) int64, colours (N,3) uint8, metadata)`` of a scan layer."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    root = stage.GetDefaultPrim()
    mesh = UsdGeom.Mesh(root.GetChild("surface"))
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64).reshape(-1, 3)
    colours = np.asarray(mesh.GetPrim().GetAttribute("posable:colourRGB8").Get(), dtype=np.uint8).reshape(-1, 3)
    metadata = dict(root.GetCustomData().get("posable", {}).get("scan", {}))
    return points, faces, colours, metadata


def read_scan_metadata(path) -> dict[str, Any]:
    """The ``posable:scan`` customData of a scan layer (ingest's record: source, units, ``scannerToPosable``
    ``(16,)`` row-major, ``sizeInUnits``); empty when the layer is missing or unreadable. Reads no points."""
    from pxr import Sdf

    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))  # not the registry's copy: the layer may just have been rewritten
    except Exception:  # a missing or damaged layer: its writer rewrites it
        return {}
    if layer is None or not layer.defaultPrim:
        return {}
    prim = layer.GetPrimAtPath(f"/{layer.defaultPrim}")
    return dict(prim.customData.get("posable", {}).get("scan", {})) if prim else {}
