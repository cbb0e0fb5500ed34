"""displace (paper §4.1-§4.3, Fig. 4): one displacement atlas per scan, and ``examples.usda`` listing them.

Every scan of the session is an example, the reference included. For each, the cage of ``template/cage.usda``
is posed with the scan's solved frames (``rig/skeleton.usda``, dual-quaternion skinning), its limit surface is
evaluated at the level-``L`` vertices, and rays are cast along the limit normals to the scan's mesh
(:func:`pipeline.core.displacement.cast_displacements`, rejecting hits farther than
:func:`~pipeline.core.displacement.default_max_distance`). Holes are filled with the thin-plate fill of eq. 4
(:class:`pipeline.core.thinplate.ThinPlate`, built once per cage topology and level, reused for every scan of
a worker). The result is written to ``displacement/<scan>.exr`` (:func:`pipeline.formats.exr.write_atlas`;
displacement = the filled field, coverage = 1 where measured, 0 where filled), and ``examples.usda`` gets one
prim per example under ``/Examples`` with custom attributes ``posable:example:scan`` (token), ``:dataset``
(token), ``:texture`` (asset, ``./displacement/<scan>.exr``), ``:coverage`` (float, the share of samples
measured) and ``:level`` (int), stamped with the stage's provenance (no timestamps).

A scan whose coverage falls below :attr:`DisplaceConfig.min_coverage` stops the stage with an InputError naming
the scan and its coverage: the template does not match it (a bad solve or a wrong scan).

Level: the atlas level the cage's ``st`` was authored for (``posable:cage:atlasLevel``, 5 as in the paper's
66k-vertex surface), so textures and texture coordinates cannot disagree.

The template these displacements are taken from has been refitted (§4.3) by the template stage
(:mod:`pipeline.stages.template`, ``TemplateConfig.refit``), so the displace stage casts once from the refitted
cage. The default maximum distance stays at half a control edge: on the virtual sessions, where no ray passes
through a gap to a far surface, tightening it only turns measured samples into holes (docs/design.md, "Refit").

:func:`example_samples` reads an example back (its atlas mapped onto the level-``L`` samples of the posed
template), for the evaluation and the pictures.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.asset import AssetLayout, Provenance, file_digest, layer_identity, layer_is_current, save_stage_atomically
from pipeline.builder import StageContext, StageReport
from pipeline.errors import InputError
from pipeline.executor import failures

if TYPE_CHECKING:
    from pipeline.usd.skeleton import Rig

NAME = "displace"
EXAMPLES_PRIM = "/Examples"


@dataclass(frozen=True)
class DisplaceConfig:
    """The displace stage's options.

    ``level``: subdivision level ``L`` of the samples; ``None`` (the default) takes the level of the atlas
    the cage's ``st`` addresses (``posable:cage:atlasLevel``, 5 as in the paper), and any other value
    must equal it, so the textures and the cage's texture coordinates always agree;
    ``max_distance_fraction``: the farthest accepted hit, in mean control-edge lengths
    (:func:`~pipeline.core.displacement.default_max_distance`); ``min_facing_cosine``: the scan must face the
    template at least this much (:func:`~pipeline.core.displacement.cast_displacements`); ``ramp_rings``: the
    thin-plate fill's ramp; ``min_coverage``: the least share of measured samples a scan may have.
    """

    level: int | None = None
    max_distance_fraction: float = 0.5
    min_facing_cosine: float = 0.0
    ramp_rings: int = 3
    min_coverage: float = 0.3

    def as_dict(self) -> dict[str, Any]:
        """The provenance stamp's config: every field."""
        return asdict(self)


@dataclass(frozen=True)
class DisplaceJob:
    """One scan's work: the bind-pose cage and its skinning, the scan's frames, and where to read and write."""

    scan: str
    dataset: str
    scan_layer: Path
    texture: Path
    points: np.ndarray
    faces: np.ndarray
    joint_indices: np.ndarray
    joint_weights: np.ndarray
    bind: np.ndarray
    frames: np.ndarray
    pose: dict[str, list[float]]
    gutter: int
    config: DisplaceConfig


_SUBDIVISIONS: dict[tuple[Any, ...], Any] = {}
"""Per process: (faces, n points) -> Subdivision (it caches its operators per level)."""
_TOPOLOGY: dict[tuple[Any, ...], tuple[Any, Any]] = {}
"""Per worker process: (faces, n points, level, ramp) -> (Subdivision, ThinPlate), built once and reused."""


def cage_subdivision(faces: np.ndarray, n_points: int) -> Any:
    """The :class:`~pipeline.core.subdivision.Subdivision` of an all-quad cage, built once per process."""
    from pipeline.core.subdivision import Subdivision

    key = (faces.shape, faces.tobytes(), n_points)
    if key not in _SUBDIVISIONS:
        _SUBDIVISIONS[key] = Subdivision(np.full(len(faces), 4), faces.ravel(), n_points)
    return _SUBDIVISIONS[key]


def topology(faces: np.ndarray, n_points: int, level: int, ramp_rings: int) -> tuple[Any, Any]:
    """The cage's ``(Subdivision, ThinPlate)`` for one level and ramp, built once per worker process and reused."""
    from pipeline.core.thinplate import ThinPlate

    key = (faces.shape, faces.tobytes(), n_points, level, ramp_rings)
    if key not in _TOPOLOGY:
        subdivision = cage_subdivision(faces, n_points)
        faces_L = subdivision.faces(level)
        _TOPOLOGY[key] = (subdivision, ThinPlate(faces_L, subdivision.vertex_count(level), ramp_rings))
    return _TOPOLOGY[key]


def displace_scan(job: DisplaceJob) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(filled (N_L,), measured (N_L,) bool, limit positions (N_L, 3), limit normals (N_L, 3))`` of one scan.

    ``filled`` is finite everywhere (metres along the unit normal); ``measured`` marks the samples whose ray hit.
    """
    from pipeline.core.cage import posed_cage
    from pipeline.core.displacement import cast_displacements, default_max_distance
    from pipeline.usd.scans import read_scan_layer

    cfg = job.config
    subdivision, thinplate = topology(job.faces, len(job.points), cfg.level, cfg.ramp_rings)
    posed = posed_cage(job.points, job.joint_indices, job.joint_weights, job.bind, job.frames)
    positions, normals, _ = subdivision.limit(posed, cfg.level)
    vertices, triangles, _, _ = read_scan_layer(job.scan_layer)
    limit = default_max_distance(subdivision, posed, cfg.level, cfg.max_distance_fraction)
    d, _ = cast_displacements(positions, normals, vertices, triangles, limit, min_facing_cosine=cfg.min_facing_cosine,
                              order=subdivision.tile_order(cfg.level))
    measured = np.isfinite(d)
    if not measured.any():
        return np.zeros_like(d), measured, positions, normals
    filled, _ = thinplate.fill(np.where(measured, d, np.nan))
    bad = ~np.isfinite(filled)
    if bad.any():  # only where the limit surface itself is degenerate; never reaches the texture
        filled[bad] = 0.0
    return filled, measured, positions, normals


def _displace_one(job: DisplaceJob) -> dict[str, Any]:
    from pipeline.formats.exr import AtlasMeta, write_atlas

    started = time.perf_counter()
    filled, measured, _, _ = displace_scan(job)
    coverage = float(measured.mean())
    if coverage < job.config.min_coverage:
        raise InputError(job.scan_layer, f"scan '{job.scan}': only {100 * coverage:.1f} % of the template's samples "
                                         f"hit the scan (coverage {coverage:.3f} < {job.config.min_coverage}); "
                                         "check the solve and the template")
    subdivision, _ = topology(job.faces, len(job.points), job.config.level, job.config.ramp_rings)
    grids = subdivision.face_grids(job.config.level)
    meta = AtlasMeta(job.scan, job.config.level, job.pose, job.gutter)
    write_atlas(job.texture, filled[grids], measured[grids].astype(np.float32), meta)
    d_mm = np.abs(filled[measured]) * 1000.0
    return {"scan": job.scan, "dataset": job.dataset, "coverage": coverage,
            "meanAbsDisplacementMm": float(d_mm.mean()) if len(d_mm) else 0.0,
            "seconds": time.perf_counter() - started}


def _provenance(context: StageContext, config: DisplaceConfig) -> Provenance:
    layout = context.layout
    inputs = {"template/cage.usda": layer_identity(layout.cage_layer),
              "rig/skeleton.usda": layer_identity(layout.skeleton_layer)}
    for scan in context.session.scans:
        inputs[f"scans/{scan.name}.usdc"] = file_digest(layout.scan_layer(scan.name))
    return Provenance(NAME, config.as_dict(), inputs)


TEXTURES_KEY = "posable:textures"
"""``customLayerData`` key of ``examples.usda``: the SHA-256 of each texture it lists, as written with it."""


def textures_match(examples: Path, textures: list[Path]) -> bool:
    """True when every texture exists with the digest ``examples.usda`` recorded for it.

    The stamp alone is not enough: a run with other inputs that rewrote some textures and then failed (bad input
    in one scan) or was killed leaves the older examples.usda, whose stamp a later run with the first inputs
    matches, beside textures it was not made with.
    """
    from pxr import Sdf

    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(examples), metadataOnly=True)
    except Exception:  # unreadable: not current
        return False
    recorded = dict(dict(layer.customLayerData).get(TEXTURES_KEY, {})) if layer else {}
    return all(t.is_file() and recorded.get(t.name) == file_digest(t) for t in textures)


def _examples_stage(results: list[dict[str, Any]], level: int, digests: dict[str, str]) -> Any:
    from pxr import Sdf, Tf, Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    stage.GetRootLayer().customLayerData = {TEXTURES_KEY: dict(sorted(digests.items()))}
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Scope.Define(stage, EXAMPLES_PRIM).GetPrim()
    stage.SetDefaultPrim(root)
    for r in results:
        prim = UsdGeom.Scope.Define(stage, root.GetPath().AppendChild(Tf.MakeValidIdentifier(r["scan"]))).GetPrim()
        values = (("scan", Sdf.ValueTypeNames.Token, r["scan"]),
                  ("dataset", Sdf.ValueTypeNames.Token, r["dataset"]),
                  ("texture", Sdf.ValueTypeNames.Asset, Sdf.AssetPath(f"./displacement/{r['scan']}.exr")),
                  ("coverage", Sdf.ValueTypeNames.Float, round(r["coverage"], 6)),
                  ("level", Sdf.ValueTypeNames.Int, int(level)))
        for name, kind, value in values:
            prim.CreateAttribute(f"posable:example:{name}", kind, custom=True).Set(value)
    return stage


def run(context: StageContext, config: DisplaceConfig | None = None) -> StageReport:
    from pipeline.usd.cage import read_cage
    from pipeline.usd.skeleton import read_skeleton

    config = config or DisplaceConfig()
    layout = context.layout
    if not layout.cage_layer.is_file():
        raise InputError(layout.cage_layer, "missing: run the template stage first")
    if not layout.skeleton_layer.is_file():
        raise InputError(layout.skeleton_layer, "missing: run the solve stage first")
    for scan in context.session.scans:
        if not layout.scan_layer(scan.name).is_file():
            raise InputError(layout.scan_layer(scan.name), "missing: run the ingest stage first")
    cage = read_cage(layout.cage_layer)
    if config.level is not None and config.level != cage.atlas_level:
        raise InputError(layout.cage_layer, f"the cage's st addresses a level-{cage.atlas_level} atlas; "
                                            f"displacements at level {config.level} would not line up")
    config = replace(config, level=cage.atlas_level)
    prov = _provenance(context, config)
    textures = [layout.displacement_texture(scan.name) for scan in context.session.scans]
    if layer_is_current(layout.examples_layer, prov) and textures_match(layout.examples_layer, textures):
        return StageReport(NAME, "skipped", "examples.usda and displacement/ up to date")

    rig = read_skeleton(layout.skeleton_layer)
    jobs = []
    for scan, texture in zip(context.session.scans, textures, strict=True):
        if scan.name not in rig.poses:
            raise InputError(layout.skeleton_layer, f"no solved pose for scan '{scan.name}': rerun the solve stage")
        solved = rig.poses[scan.name]
        pose = {path: [round(float(x), 9) for x in q] for path, q in zip(rig.joint_paths, solved.rotations,
                                                                         strict=True)}
        jobs.append(DisplaceJob(scan.name, scan.dataset, layout.scan_layer(scan.name), texture, cage.points,
                                cage.faces, cage.joint_indices, cage.joint_weights, cage.bind, solved.frames,
                                pose, cage.atlas_gutter, config))
    outcomes = context.executor.map(_displace_one, jobs, label=f"displace {len(jobs)} scans")
    if errors := failures(outcomes):
        more = f" ({len(errors) - 1} more scans failed)" if len(errors) > 1 else ""
        raise InputError(errors[0].where, errors[0].what + more)
    results = [o.value for o in outcomes]
    digests = {t.name: file_digest(t) for t in textures}
    save_stage_atomically(_examples_stage(results, config.level, digests), layout.examples_layer, prov)
    details = {r["scan"]: {"coverage": round(r["coverage"], 4), "seconds": round(r["seconds"], 2),
                           "meanAbsDisplacementMm": round(r["meanAbsDisplacementMm"], 3)} for r in results}
    lowest = min(results, key=lambda r: r["coverage"])
    return StageReport(NAME, "ran", f"{len(results)} displacement atlases at level {config.level}; lowest coverage "
                                    f"{100 * lowest['coverage']:.1f} % ({lowest['scan']})", details=details)


def read_examples(layout: AssetLayout) -> list[dict[str, Any]]:
    """The examples listed in ``examples.usda``: scan, dataset, texture (as authored), coverage, level."""
    from pxr import Usd

    if not layout.examples_layer.is_file():
        raise InputError(layout.examples_layer, "missing: run the displace stage first")
    stage = Usd.Stage.Open(str(layout.examples_layer))
    out = []
    for prim in stage.GetPrimAtPath(EXAMPLES_PRIM).GetChildren():
        def get(name: str, prim: Any = prim) -> Any:
            return prim.GetAttribute(f"posable:example:{name}").Get()
        out.append({"scan": str(get("scan")), "dataset": str(get("dataset")), "texture": get("texture").path,
                    "coverage": float(get("coverage")), "level": int(get("level"))})
    return out


def atlas_samples(grids: np.ndarray, displacement: np.ndarray, coverage: np.ndarray, n_samples: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """An atlas's ``(F, S, S)`` grids mapped back onto the level-``L`` samples: ``(d (N_L,) float64 metres,
    measured (N_L,) bool)``.

    ``grids``: :meth:`~pipeline.core.subdivision.Subdivision.face_grids` of the atlas level. Tiles share the samples
    of their common edges, which hold the same value in each (the writer takes them from one field).
    """
    if displacement.shape != grids.shape or coverage.shape != grids.shape:
        raise ValueError(f"atlas grids {displacement.shape} / {coverage.shape} do not match the cage's {grids.shape}")
    d = np.zeros(n_samples)
    measured = np.zeros(n_samples, dtype=bool)
    d[grids.ravel()] = displacement.ravel()
    measured[grids.ravel()] = coverage.ravel() > 0.5
    return d, measured


def example_samples(layout: AssetLayout, scan: str, cage: Any = None, rig: Rig | None = None
                    ) -> dict[str, Any]:
    """One example read back onto its posed template at the atlas level.

    Returns ``positions``, ``normals`` (N_L, 3) of the limit surface of the cage posed with ``scan``'s solved
    frames, ``faces`` (F_L, 4), ``displacement`` (N_L,) metres and ``measured`` (N_L,) bool from
    ``displacement/<scan>.exr``, and ``level``. ``cage`` (:func:`pipeline.usd.cage.read_cage`) and ``rig``
    (:func:`pipeline.usd.skeleton.read_skeleton`) are read from the asset when not given. InputError for a
    missing layer or atlas, a scan without a solved pose, or an atlas that does not fit the cage.
    """
    from pipeline.core.cage import posed_cage
    from pipeline.formats.exr import read_atlas
    from pipeline.usd.cage import read_cage
    from pipeline.usd.skeleton import read_skeleton

    texture = layout.displacement_texture(scan)
    for path, stage in ((layout.cage_layer, "template"), (layout.skeleton_layer, "solve"), (texture, "displace")):
        if not path.is_file():
            raise InputError(path, f"missing: run the {stage} stage first")
    cage = cage if cage is not None else read_cage(layout.cage_layer)
    rig = rig if rig is not None else read_skeleton(layout.skeleton_layer)
    if scan not in rig.poses:
        raise InputError(layout.skeleton_layer, f"no solved pose for scan '{scan}'")
    d_grids, c_grids, meta = read_atlas(texture)
    subdivision = cage_subdivision(cage.faces, len(cage.points))
    grids = subdivision.face_grids(meta.level)
    try:
        d, measured = atlas_samples(grids, d_grids, c_grids, subdivision.vertex_count(meta.level))
    except ValueError as err:
        raise InputError(texture, f"{err} (level {meta.level})") from None
    points = posed_cage(cage.points, cage.joint_indices, cage.joint_weights, cage.bind, rig.poses[scan].frames)
    positions, normals, faces = subdivision.limit(points, meta.level)
    return {"positions": positions, "normals": normals, "faces": faces, "displacement": d, "measured": measured,
            "level": meta.level}
