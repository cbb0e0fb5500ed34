"""template (paper §4.1, §4.3, Fig. 3b): the skinned Catmull-Clark control cage, fitted to the reference scan.

Reads the solved rig (``rig/skeleton.usda``: bind frames = the reference pose) and the reference scan, places the
rings of ``assets_templates/upper_body/cage.toml`` on the skeleton, sizes each ring by casting rays from its centre
to the scan, fits the whole cage so that its limit surface lies on the scan (symmetric left/right), and writes
``template/cage.usda``: the cage in the bind pose, skinned to the referenced skeleton with dual quaternions (one
joint, or two at 0.5 for a blended frame), with its atlas ``st``, mirror maps and data-set tags.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.asset import (
    AssetLayout,
    Provenance,
    file_digest,
    layer_identity,
    layer_is_current,
    save_stage_atomically,
)
from pipeline.build import StageContext, StageReport
from pipeline.cage import CAGE_TEMPLATE, CageSpec, bind_rings, boundary_edges, load_cage
from pipeline.errors import InputError
from pipeline.formats.exr import DEFAULT_GUTTER

NAME = "template"


@dataclass(frozen=True)
class TemplateConfig:
    """The template stage's options.

    ``fit_level``: level of the limit samples matched to the scan; ``iterations``: ICP steps; ``max_distance_m``:
    farthest scan match; ``membrane``: weight of the cage's shape term where the scan has holes (see
    :func:`pipeline.core.cage.fit_cage`); ``atlas_level``/``atlas_gutter``: the displacement atlas the ``st``
    coordinates address (``pipeline.formats.exr.AtlasLayout``; level 5 is the paper's).
    """

    fit_level: int = 3
    iterations: int = 8
    max_distance_m: float = 0.03
    membrane: float = 0.3
    atlas_level: int = 5
    atlas_gutter: int = DEFAULT_GUTTER

    def as_dict(self) -> dict[str, Any]:
        return {"fit_level": self.fit_level, "iterations": self.iterations, "max_distance_m": self.max_distance_m,
                "membrane": self.membrane, "atlas_level": self.atlas_level, "atlas_gutter": self.atlas_gutter}


def fit_template(spec: CageSpec, joint_paths: list[str], bind: np.ndarray, scan_vertices: np.ndarray,
                 scan_triangles: np.ndarray, config: TemplateConfig) -> tuple[np.ndarray, dict[str, Any]]:
    """Bind-pose control points ``(N, 3)`` fitted to the reference scan, and a report (distances in mm).

    ``bind (J, 4, 4)``: the skeleton's world frames in the reference pose, the pose of the scan.
    """
    from pipeline.core.cage import fit_cage, fit_ring_sizes, surface_distances
    from pipeline.core.subdivision import Subdivision

    rings = bind_rings(spec, joint_paths, bind)
    start, _, hit = fit_ring_sizes(rings.centres, rings.axes, spec.point_ring, rings.directions, rings.radius,
                                   scan_vertices, scan_triangles, rings.recentre)
    subdivision = Subdivision(np.full(len(spec.faces), 4), spec.faces.ravel(), spec.n_points)
    points, fit = fit_cage(subdivision, start, scan_vertices, scan_triangles, spec.point_mirror,
                           level=config.fit_level, iterations=config.iterations,
                           max_distance=config.max_distance_m, membrane=config.membrane)
    distance, covered = surface_distances(subdivision, points, scan_vertices, level=config.fit_level)
    d = distance[covered] * 1000.0
    report = {
        "points": int(spec.n_points), "faces": len(spec.faces),
        # Lists are joined into strings: USD customData cannot hold an empty untyped list.
        "boundaries": ", ".join(spec.boundaries), "boundaryEdges": len(boundary_edges(spec.faces)),
        "ringRaysMissed": ", ".join(spec.point_names[i] for i in np.flatnonzero(~hit)),
        "fitIterations": fit.iterations, "fitMatchedFraction": round(fit.matched[-1], 4),
        "scanToSurfaceMedianMm": round(float(np.median(d)), 3),
        "scanToSurfaceMeanMm": round(float(d.mean()), 3),
        "scanToSurfaceP90Mm": round(float(np.percentile(d, 90)), 3),
        "scanToSurfaceP99Mm": round(float(np.percentile(d, 99)), 3),
        "scanPointsCovered": round(float(covered.mean()), 4),
    }
    return points, report


def _provenance(context: StageContext, config: TemplateConfig) -> Provenance:
    layout = context.layout
    reference = context.session.reference_scan
    inputs = {"cage.toml": file_digest(CAGE_TEMPLATE), "rig/skeleton.usda": layer_identity(layout.skeleton_layer),
              f"scans/{reference}.usdc": file_digest(layout.scan_layer(reference))}
    return Provenance(NAME, config.as_dict(), inputs)


def run(context: StageContext, config: TemplateConfig | None = None) -> StageReport:
    from pipeline.formats.exr import AtlasLayout, face_corner_st
    from pipeline.usd.cage import cage_stage
    from pipeline.usd.scans import read_scan_layer
    from pipeline.usd.skeleton import read_skeleton

    config = config or TemplateConfig()
    layout = context.layout
    reference = context.session.reference_scan
    if not layout.skeleton_layer.is_file():
        raise InputError(layout.skeleton_layer, "missing: run the solve stage first")
    if not layout.scan_layer(reference).is_file():
        raise InputError(layout.scan_layer(reference), "missing: run the ingest stage first")
    prov = _provenance(context, config)
    if layer_is_current(layout.cage_layer, prov):
        return StageReport(NAME, "skipped", "template/cage.usda up to date")

    spec = load_cage()
    rig = read_skeleton(layout.skeleton_layer)
    vertices, triangles, _, _ = read_scan_layer(layout.scan_layer(reference))
    points, report = fit_template(spec, rig["joint_paths"], rig["bind"], vertices, triangles, config)
    joint_indices, joint_weights = spec.influences(rig["joint_paths"])
    st = face_corner_st(AtlasLayout(len(spec.faces), config.atlas_level, config.atlas_gutter))
    layer = cage_stage(points, spec.faces, joint_indices, joint_weights, st, spec.point_mirror, spec.face_mirror,
                       spec.face_datasets, spec.point_names, config.atlas_level, config.atlas_gutter, report)
    save_stage_atomically(layer, layout.cage_layer, prov)
    return StageReport(NAME, "ran", summary_line(report), details=report)


def summary_line(report: dict[str, Any]) -> str:
    """One line for ``posable build`` / ``posable template``."""
    return (f"{report['points']} points, {report['faces']} faces, open at {report['boundaries']}: "
            f"reference scan to limit surface median {report['scanToSurfaceMedianMm']:.1f} mm, "
            f"90% {report['scanToSurfaceP90Mm']:.1f} mm")


def summary_rows(layout: AssetLayout) -> list[tuple[str, str]]:
    """The template's figures as (label, value) rows for a CLI table, read from ``template/cage.usda``."""
    from pipeline.usd.cage import read_cage

    if not layout.cage_layer.is_file():
        raise InputError(layout.cage_layer, "missing: run the template stage first")
    r = read_cage(layout.cage_layer).report
    return [
        ("control points", str(r["points"])),
        ("control faces", str(r["faces"])),
        ("open boundaries", f"{r['boundaries']} ({r['boundaryEdges']} edges)"),
        ("scan points on the cage", f"{100 * r['scanPointsCovered']:.1f} %"),
        ("scan to limit surface, median (mm)", f"{r['scanToSurfaceMedianMm']:.2f}"),
        ("scan to limit surface, mean (mm)", f"{r['scanToSurfaceMeanMm']:.2f}"),
        ("scan to limit surface, 90% (mm)", f"{r['scanToSurfaceP90Mm']:.2f}"),
        ("scan to limit surface, 99% (mm)", f"{r['scanToSurfaceP99Mm']:.2f}"),
        ("ring rays that missed the scan", r["ringRaysMissed"] or "none"),
    ]
