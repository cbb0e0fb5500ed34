"""USD layers of the markers found on a scan: ``scans/<scan>.markers.usda``.

The layer sublayers the scan's own layer (``./<scan>.usdc``, written by ingest), so opening it
shows the scan with its markers; each stage still writes only its own file. Prim tree::

    /<scan>
        /markers              Xform, PosableProvenanceAPI
            /<LABEL>          PosableMarker, status "labelled" (prim named by its label)
            /dot_<k>          PosableMarker, status "doubtful" or "unlabelled" (k = dot index)
        /markerDots           Points: every dot, coloured as recognised, width = dot diameter
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.usd.schemas import MARKER_TYPE, PROVENANCE_API
from pipeline.usd.stage import new_stage


@dataclass(frozen=True)
class MarkerRecord:
    """One dot as the markers stage writes it. ``position`` metres; ``rgb`` 0-255."""

    label: str
    colour: str
    rgb: tuple[float, float, float]
    joint: str
    position: tuple[float, float, float]
    confidence: float
    status: str
    source: str
    samples: int


def markers_stage(scan: str, scan_layer_name: str, records: Sequence[MarkerRecord], dot_radius: float,
                  palette: dict[str, tuple[int, int, int]], provenance: dict[str, str]) -> Any:
    """An anonymous ``Sdf.Layer`` with the markers of one scan, sublayering ``scan_layer_name``."""
    from pxr import Gf, Sdf, UsdGeom, Vt

    stage, root = new_stage(scan)
    group = UsdGeom.Xform.Define(stage, root.GetPath().AppendChild("markers")).GetPrim()
    group.ApplyAPI(PROVENANCE_API)
    group.GetAttribute("posable:provenance:stage").Set(provenance["stage"])
    group.GetAttribute("posable:provenance:version").Set(provenance["version"])
    group.GetAttribute("posable:provenance:digest").Set(provenance["digest"])
    for k, rec in enumerate(records):
        name = rec.label if rec.status == "labelled" else f"dot_{k:03d}"
        prim = stage.DefinePrim(group.GetPath().AppendChild(name), MARKER_TYPE)
        prim.GetAttribute("posable:label").Set(rec.label)
        prim.GetAttribute("posable:colour").Set(rec.colour)
        prim.GetAttribute("posable:colourRGB").Set(Gf.Vec3f(*(c / 255.0 for c in rec.rgb)))
        prim.GetAttribute("posable:joint").Set(rec.joint)
        prim.GetAttribute("posable:position").Set(Gf.Vec3d(*rec.position))
        prim.GetAttribute("posable:confidence").Set(float(rec.confidence))
        prim.GetAttribute("posable:status").Set(rec.status)
        prim.GetAttribute("posable:labelSource").Set(rec.source)
        prim.GetAttribute("posable:samples").Set(int(rec.samples))
    if records:
        dots = UsdGeom.Points.Define(stage, root.GetPath().AppendChild("markerDots"))
        positions = Vt.Vec3fArray([Gf.Vec3f(*r.position) for r in records])
        dots.CreatePointsAttr(positions)
        dots.CreateWidthsAttr(Vt.FloatArray([2.0 * dot_radius] * len(records)))
        dots.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        dots.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(positions))
        colour = dots.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
        colour.Set(Vt.Vec3fArray([Gf.Vec3f(*(c / 255.0 for c in palette[r.colour])) for r in records]))
    # The sublayer is added to a detached copy: the in-memory stage could not resolve the relative path.
    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.TransferContent(stage.GetRootLayer())
    layer.subLayerPaths.append(f"./{scan_layer_name}")
    layer.GetPrimAtPath(root.GetPath()).specifier = Sdf.SpecifierOver  # the scan layer defines it
    layer.documentation = f"Markers of scan {scan} (posable markers stage)"
    return layer


def read_markers(path: str | Path) -> list[MarkerRecord]:
    """The marker records of a ``<scan>.markers.usda`` layer, in dot order."""
    from pxr import Sdf

    layer = Sdf.Layer.OpenAsAnonymous(str(path))  # not the registry's cached copy: the file may be new
    if layer is None:
        raise FileNotFoundError(path)
    root = layer.GetPrimAtPath(layer.defaultPrim and f"/{layer.defaultPrim}")
    group = root.nameChildren.get("markers") if root else None
    out = []
    for spec in (group.nameChildren if group else []):
        a = {name: prop.default for name, prop in spec.attributes.items()}
        rgb = a.get("posable:colourRGB", (0, 0, 0))
        out.append(MarkerRecord(
            label=str(a.get("posable:label", "")), colour=str(a.get("posable:colour", "")),
            rgb=tuple(float(c) * 255.0 for c in rgb), joint=str(a.get("posable:joint", "")),
            position=tuple(float(c) for c in a.get("posable:position", (0, 0, 0))),
            confidence=float(a.get("posable:confidence", 0.0)), status=str(a.get("posable:status", "unlabelled")),
            source=str(a.get("posable:labelSource", "none")), samples=int(a.get("posable:samples", 0)),
        ))
    return out


def marker_positions(records: Sequence[MarkerRecord]) -> np.ndarray:
    """``(D, 3)`` positions of records."""
    return np.array([r.position for r in records], dtype=np.float64).reshape(-1, 3)
