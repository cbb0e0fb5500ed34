"""template (paper §4.1, §4.3, Fig. 3b): the skinned Catmull-Clark control cage, fitted to the reference scan.

Reads the solved rig (``rig/skeleton.usda``: bind frames = the reference pose) and the reference scan, places the
rings of ``assets_templates/upper_body/cage.toml`` on the skeleton, sizes each ring by casting rays from its centre
to the scan, fits the whole cage so that its limit surface lies on the scan (symmetric left/right), then refits it
to every scan of the session (§4.3, :func:`refit_template`), and writes ``template/cage.usda``: the cage in the bind
pose, skinned to the referenced skeleton with dual quaternions (one joint, or two at 0.5 for a blended frame), with
its atlas ``st``, mirror maps, data-set tags and the pre-refit points (``posable:cage:fitPoints``, Fig. 3(b); the
points are Fig. 3(c)).

**The refit** (§4.3). The paper moves the control points so that the limit surface passes exactly through the
hole-filled displaced surface at the control vertices in one selected "average" pose, by solving ``M A = V``
(``M`` the limit stencils of the control vertices). Here every scan is an example, and the targets ``V`` combine
them all, robustly, in the bind pose (the reference pose, in which the cage is authored):

1. for each scan (``context.executor.map``), pose the fitted cage with the scan's solved frames, cast
   displacements at the cheap level ``refit_level`` (3: 81 samples per face), thin-plate fill them, and read the
   result at each control vertex's limit point (level-0 vertex ``i`` is vertex ``i`` of every level);
2. bring each example's offset there, ``d_i n_i`` (hole-filled displacement times limit normal), into the bind
   pose with the control vertex's skinning rotation: ``o_i = R_i^T d_i n_i``, ``R_i`` the rotation of
   :func:`pipeline.core.cage.point_transforms` (the rigid motion dual-quaternion skinning gives the vertex).
   The target is the bind-pose limit point plus the offset. Where the vertex's limit stencil moves rigidly with
   it, this is exactly the displaced point brought back by the inverse skinning transform; at a joint, where
   the posed limit point is not the rigid image of the bind one, it is the offset that a change of the bind
   cage moves the posed surface by (to first order), so skinning's own error is not baked into the template;
3. combine the examples per vertex by the coordinate-wise **median over the examples that measured it**
   (:func:`pipeline.core.displacement.combine_offsets`), pooled with the mirrored measurements of the mirror
   vertex, so the cage stays exactly left/right symmetric (the pose-space stage mirrors displacements from one
   side to the other) and a side that few scans saw borrows from the other. The median is what generalises the
   paper's single average pose: a pose-dependent bulge, a bad solve or a ray through a gap in a few scans
   does not move the template, while a misfit seen in most of them does. The median stands for the examples
   only where they measured the vertex: one that fewer than ``refit_min_measured`` (half) of the pooled
   examples measured keeps its fitted limit point. A thin-plate value there would be an extrapolation, which
   moves an open boundary such as the hip's by centimetres (docs/design.md, "Refit"), and
   the few scans that do see it (the hands, the wrists) are those whose pose is least sure;
4. solve ``M A = V`` (:func:`pipeline.core.cage.refit_cage`) in the bind pose.

The report gives the shift of the limit surface at the control vertices and the mean ``|d|`` and coverage at
``refit_level`` before and after the refit (the second pass re-casts every scan from the refitted cage).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.asset import (
    AssetLayout,
    Provenance,
    file_digest,
    layer_identity,
    layer_is_current,
    save_stage_atomically,
)
from pipeline.builder import StageContext, StageReport
from pipeline.core.displacement import DEFAULT_MAX_DISTANCE_FRACTION
from pipeline.errors import InputError
from pipeline.executor import failures
from pipeline.formats.exr import DEFAULT_GUTTER
from pipeline.specs.cage import CAGE_TEMPLATE, CageSpec, bind_rings, boundary_edges, load_cage

if TYPE_CHECKING:
    from pipeline.usd.skeleton import Rig

NAME = "template"


@dataclass(frozen=True)
class TemplateConfig:
    """The template stage's options.

    ``fit_level``: level of the limit samples matched to the scan; ``iterations``: ICP steps; ``max_distance_m``:
    farthest scan match; ``membrane``: weight of the cage's shape term where the scan has holes (see
    :func:`pipeline.core.cage.fit_cage`); ``atlas_level``/``atlas_gutter``: the displacement atlas the ``st``
    coordinates address (``pipeline.formats.exr.AtlasLayout``; level 5 is the paper's); ``refit``: refit the cage
    to every scan (§4.3, module docstring); ``refit_level``: the level of the displacements the refit casts;
    ``refit_max_distance_fraction``: their farthest accepted hit in mean control-edge lengths
    (:func:`pipeline.core.displacement.default_max_distance`; the cage is not refitted yet, so as generous as the
    displace stage's default); ``refit_ramp_rings``: the thin-plate fill's ramp at that level;
    ``refit_min_measured``: the least share of the (mirror-pooled) examples that must have measured a control
    vertex for it to move.
    """

    fit_level: int = 3
    iterations: int = 8
    max_distance_m: float = 0.03
    membrane: float = 0.3
    atlas_level: int = 5
    atlas_gutter: int = DEFAULT_GUTTER
    refit: bool = True
    refit_level: int = 3
    refit_max_distance_fraction: float = DEFAULT_MAX_DISTANCE_FRACTION
    refit_ramp_rings: int = 3
    refit_min_measured: float = 0.5

    def as_dict(self) -> dict[str, Any]:
        """The provenance stamp's config: every field."""
        return asdict(self)


def fit_template(spec: CageSpec, joint_paths: Sequence[str], bind: np.ndarray, scan_vertices: np.ndarray,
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


@dataclass(frozen=True)
class RefitJob:
    """One scan's refit cast: the bind-pose cage and its skinning, the scan's frames, and the casting options."""

    scan: str
    scan_layer: Path
    points: np.ndarray
    faces: np.ndarray
    joint_indices: np.ndarray
    joint_weights: np.ndarray
    bind: np.ndarray
    frames: np.ndarray
    level: int
    max_distance_fraction: float
    ramp_rings: int


def refit_cast(job: RefitJob) -> dict[str, Any]:
    """One example's offsets at the control vertices, in the bind pose (module docstring, steps 1-2).

    Returns ``scan``, ``offsets (N, 3)`` metres (``R_i^T d_i n_i``), ``measured (N,)`` bool (the vertex's own ray
    hit the scan), and the ``coverage`` and mean ``|d|`` (metres) of the measured samples at ``job.level``.
    """
    from pipeline.core.cage import point_transforms
    from pipeline.stages.displace import DisplaceConfig, DisplaceJob, displace_scan

    config = DisplaceConfig(level=job.level, max_distance_fraction=job.max_distance_fraction,
                            ramp_rings=job.ramp_rings)
    cast = DisplaceJob(job.scan, "", job.scan_layer, Path(), job.points, job.faces, job.joint_indices,
                       job.joint_weights, job.bind, job.frames, {}, DEFAULT_GUTTER, config)
    filled, measured, _, normals = displace_scan(cast)
    n = len(job.points)
    rotation = point_transforms(job.joint_indices, job.joint_weights, job.bind, job.frames)[:, :3, :3]
    # Level-0 vertex i is vertex i of every level (Subdivision: vertex children come first, in order).
    offsets = np.einsum("nba,nb->na", rotation, filled[:n, None] * np.nan_to_num(normals[:n]))
    seen = np.abs(filled[measured])
    return {"scan": job.scan, "offsets": offsets, "measured": measured[:n].copy(), "coverage": float(measured.mean()),
            "meanAbsDisplacement": float(seen.mean()) if len(seen) else 0.0}


def refit_template(subdivision: Any, points: np.ndarray, casts: list[dict[str, Any]], point_mirror: np.ndarray | None,
                   min_measured: float = 0.5) -> tuple[np.ndarray, dict[str, Any]]:
    """The refitted bind-pose control points from every example's :func:`refit_cast` (module docstring, 3-4).

    ``min_measured``: the least share of the pooled examples (twice their number with a mirror) that must have
    measured a vertex for it to move. Returns the points ``(N, 3)`` (exactly mirror-symmetric with
    ``point_mirror``) and a report: the shift of the limit surface at the control vertices (mm), and how many
    vertices kept their place for want of measurements.
    """
    from pipeline.core.cage import MIRROR, refit_cage
    from pipeline.core.displacement import combine_offsets

    if not casts:
        raise ValueError("the refit needs at least one example")
    if not 0.0 < min_measured <= 1.0:
        raise ValueError(f"min_measured: expected a share in (0, 1], got {min_measured!r}")
    offsets = np.stack([c["offsets"] for c in casts])
    measured = np.stack([c["measured"] for c in casts])
    pooled = len(casts) * (2 if point_mirror is not None else 1)
    min_count = max(1, math.ceil(min_measured * pooled - 1e-9))
    combined, counts = combine_offsets(offsets, measured, np.zeros(offsets.shape[1:]), point_mirror, min_count)
    limit0 = subdivision.limit_matrix(0)
    before = limit0 @ points
    refitted = refit_cage(subdivision, points, before + combined)
    if point_mirror is not None:  # the targets are symmetric; make the solve's rounding so too
        refitted = 0.5 * (refitted + refitted[point_mirror] * MIRROR)
    shift = np.linalg.norm(limit0 @ refitted - before, axis=1) * 1000.0
    return refitted, {"refitExamples": len(casts), "refitShiftMeanMm": round(float(shift.mean()), 3),
                      "refitShiftMaxMm": round(float(shift.max()), 3),
                      "refitKeptPoints": int((counts < min_count).sum())}


def _refit_jobs(context: StageContext, points: np.ndarray, faces: np.ndarray, joint_indices: np.ndarray,
                joint_weights: np.ndarray, rig: Rig, config: TemplateConfig) -> list[RefitJob]:
    layout = context.layout
    jobs = []
    for scan in context.session.scans:
        if scan.name not in rig.poses:
            raise InputError(layout.skeleton_layer, f"no solved pose for scan '{scan.name}': rerun the solve stage")
        jobs.append(RefitJob(scan.name, layout.scan_layer(scan.name), points, faces, joint_indices, joint_weights,
                             rig.bind, rig.poses[scan.name].frames, config.refit_level,
                             config.refit_max_distance_fraction, config.refit_ramp_rings))
    return jobs


def _cast_all(context: StageContext, jobs: list[RefitJob], label: str) -> list[dict[str, Any]]:
    outcomes = context.executor.map(refit_cast, jobs, label=label)
    if errors := failures(outcomes):
        more = f" ({len(errors) - 1} more scans failed)" if len(errors) > 1 else ""
        raise InputError(errors[0].where, errors[0].what + more)
    return [o.value for o in outcomes]


def _summary(casts: list[dict[str, Any]]) -> tuple[float, float]:
    """(mean |d| in mm, mean coverage) over the examples' refit casts."""
    return (round(1000.0 * float(np.mean([c["meanAbsDisplacement"] for c in casts])), 3),
            round(float(np.mean([c["coverage"] for c in casts])), 4))


def _provenance(context: StageContext, config: TemplateConfig) -> Provenance:
    layout = context.layout
    reference = context.session.reference_scan
    inputs = {"cage.toml": file_digest(CAGE_TEMPLATE), "rig/skeleton.usda": layer_identity(layout.skeleton_layer),
              f"scans/{reference}.usdc": file_digest(layout.scan_layer(reference))}
    if config.refit:  # the refit reads every scan
        for scan in context.session.scans:
            inputs[f"scans/{scan.name}.usdc"] = file_digest(layout.scan_layer(scan.name))
    return Provenance(NAME, config.as_dict(), inputs)


def run(context: StageContext, config: TemplateConfig | None = None) -> StageReport:
    from pipeline.core.subdivision import Subdivision
    from pipeline.formats.exr import AtlasLayout, face_corner_st
    from pipeline.usd.cage import cage_stage
    from pipeline.usd.scans import read_scan_layer
    from pipeline.usd.skeleton import read_skeleton

    config = config or TemplateConfig()
    layout = context.layout
    reference = context.session.reference_scan
    if not layout.skeleton_layer.is_file():
        raise InputError(layout.skeleton_layer, "missing: run the solve stage first")
    needed = [s.name for s in context.session.scans] if config.refit else [reference]
    for name in needed:
        if not layout.scan_layer(name).is_file():
            raise InputError(layout.scan_layer(name), "missing: run the ingest stage first")
    prov = _provenance(context, config)
    if layer_is_current(layout.cage_layer, prov):
        return StageReport(NAME, "skipped", "template/cage.usda up to date")

    spec = load_cage()
    rig = read_skeleton(layout.skeleton_layer)
    vertices, triangles, _, _ = read_scan_layer(layout.scan_layer(reference))
    fitted, report = fit_template(spec, rig.joint_paths, rig.bind, vertices, triangles, config)
    joint_indices, joint_weights = spec.influences(rig.joint_paths)
    points = fitted
    report["refit"] = bool(config.refit)
    if config.refit:
        subdivision = Subdivision(np.full(len(spec.faces), 4), spec.faces.ravel(), spec.n_points)
        jobs = _refit_jobs(context, fitted, spec.faces, joint_indices, joint_weights, rig, config)
        casts = _cast_all(context, jobs, f"refit: cast {len(jobs)} scans")
        points, refit_report = refit_template(subdivision, fitted, casts, spec.point_mirror,
                                              config.refit_min_measured)
        after = _cast_all(context, [replace(j, points=points) for j in jobs], f"refit: re-cast {len(jobs)} scans")
        (d_before, c_before), (d_after, c_after) = _summary(casts), _summary(after)
        report.update(refit_report)
        report.update({"refitLevel": int(config.refit_level), "refitMeanAbsDisplacementBeforeMm": d_before,
                       "refitMeanAbsDisplacementAfterMm": d_after, "refitCoverageBefore": c_before,
                       "refitCoverageAfter": c_after})
    st = face_corner_st(AtlasLayout(len(spec.faces), config.atlas_level, config.atlas_gutter))
    layer = cage_stage(points, spec.faces, joint_indices, joint_weights, st, spec.point_mirror, spec.face_mirror,
                       spec.face_datasets, spec.point_names, config.atlas_level, config.atlas_gutter, report,
                       fit_points=fitted)
    save_stage_atomically(layer, layout.cage_layer, prov)
    return StageReport(NAME, "ran", summary_line(report), details=report)


def summary_line(report: dict[str, Any]) -> str:
    """One line for ``posable build`` / ``posable template``."""
    line = (f"{report['points']} points, {report['faces']} faces, open at {report['boundaries']}: "
            f"reference scan to limit surface median {report['scanToSurfaceMedianMm']:.1f} mm, "
            f"90% {report['scanToSurfaceP90Mm']:.1f} mm")
    if report.get("refit"):
        line += (f"; refit to {report['refitExamples']} scans moved it {report['refitShiftMeanMm']:.1f} mm "
                 f"(max {report['refitShiftMaxMm']:.1f}), mean |d| {report['refitMeanAbsDisplacementBeforeMm']:.2f}"
                 f" -> {report['refitMeanAbsDisplacementAfterMm']:.2f} mm")
    return line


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
    ] + ([
        ("refit: examples (control points kept for want of data)", f"{r['refitExamples']} ({r['refitKeptPoints']})"),
        ("refit: limit surface shift at the control points, mean / max (mm)",
         f"{r['refitShiftMeanMm']:.2f} / {r['refitShiftMaxMm']:.2f}"),
        (f"refit: mean |displacement| at level {r['refitLevel']}, before -> after (mm)",
         f"{r['refitMeanAbsDisplacementBeforeMm']:.2f} -> {r['refitMeanAbsDisplacementAfterMm']:.2f}"),
        ("refit: coverage before -> after", f"{r['refitCoverageBefore']:.3f} -> {r['refitCoverageAfter']:.3f}"),
    ] if r.get("refit") else [("refit", "off")])
