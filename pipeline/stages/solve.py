"""solve (paper §3, eq. 3, Table 2): kinematics, per-scan poses and local marker positions.

Reads every scan's labelled markers (``scans/<scan>.markers.usda``, status ``labelled`` only:
doubtful dots never steer the skeleton), solves eq. 3 over all scans at once with the
skeleton template's joints, mirroring and locks, and writes ``rig/skeleton.usda``: a UsdSkel
Skeleton whose rest and bind transforms are the solved kinematics in the reference pose, one
SkelAnimation per scan, the local marker positions and the solve report.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

from pipeline.asset import Provenance, file_digest, layer_is_current, save_stage_atomically
from pipeline.builder import StageContext, StageReport
from pipeline.errors import InputError
from pipeline.specs.skeleton import SKELETON_TEMPLATE, load_skeleton
from pipeline.specs.templates import joint_path

if TYPE_CHECKING:
    from pipeline.core.posesolve import SolveOptions

NAME = "solve"
MARKER_MODELS = ("blended", "rigid")
SKIN_MODEL = "dual-quaternion:parent+children"
"""The blended markers' form (:mod:`pipeline.core.kinematics`), part of the stage's provenance."""


@dataclass(frozen=True)
class SolveConfig:
    """The solve stage's options (``posable solve --method --robust --markers --hold``), as the command line names
    them; :meth:`options` is the solve they mean."""

    method: str = "lm"
    # Cauchy at the least-squares fit's RMS: skin that lags its bone in a scan's extreme pose weighs less, which
    # moves the joint centres toward the true ones (docs/solve-accuracy.md).
    robust: str | None = "cauchy"
    # "blended": the skeleton from rigid markers, then each marker's skin weights on its joint's parent and children
    # and the template's skin_follows (dual-quaternion blending) with the skeleton held, so IK follows the skin
    # (docs/design.md); "rigid": the paper's markers only.
    markers: str = "blended"
    # Millimetres (None: off): while the skeleton is solved, each scan's rotations that its markers do not need are
    # held at the reference pose, where holding one adds less than this RMS over the markers it carries (about a
    # degree at 15 cm), so a still joint's turn does not stand in for the skin's lag (docs/solve-accuracy.md).
    hold_mm: float | None = 3.0

    def options(self) -> SolveOptions:
        """The :class:`~pipeline.core.posesolve.SolveOptions` of this config. ``underdetermined="allow"``: a joint
        with too few markers in a scan is still solved (damped toward its rigid fit), since locking it at zero breaks
        scans where it is bent but nearly hidden (a bent elbow, the hand)."""
        from pipeline.core.posesolve import SolveOptions

        if self.markers not in MARKER_MODELS:
            raise InputError("solve.markers", f"unknown marker model '{self.markers}' "
                                              f"(known: {', '.join(MARKER_MODELS)})")
        return SolveOptions(method=self.method, robust=self.robust, underdetermined="allow",
                            blended=self.markers == "blended",
                            hold_tolerance=None if self.hold_mm is None else self.hold_mm / 1000)

    def as_dict(self) -> dict:
        # "skin" names the blended model's form, so a rig of another form is not taken for current.
        skin = {"skin": SKIN_MODEL} if self.markers == "blended" else {}
        return {**asdict(self), **skin}


def loss_of(name: str | None) -> str | None:
    """The solve's robust loss for its name on the command line or in the rig's report: ``"none"`` (or None) is
    plain least squares."""
    return None if name in (None, "none") else name


def observations(context: StageContext):
    """The session's labelled markers as a :class:`~pipeline.core.posesolve.MarkerObservations`.

    Markers labelled in no scan are left out (returned separately): nothing can be solved for them.
    """
    return read_observations(context.session, context.layout)


def read_observations(session, layout):
    """:func:`observations` of a ``session`` and an asset ``layout`` (what ``evaluate`` reads too)."""
    from pipeline.core.posesolve import MarkerObservations
    from pipeline.usd.markers import read_markers

    labels = session.markerset.labels
    positions = np.full((len(session.scans), len(labels), 3), np.nan)
    index = {label: m for m, label in enumerate(labels)}
    for s, scan in enumerate(session.scans):
        path = layout.markers_layer(scan.name)
        if not path.is_file():
            raise InputError(path, "missing: run the markers stage first")
        for record in read_markers(path):
            if record.status == "labelled":
                positions[s, index[record.label]] = record.position
    seen = np.isfinite(positions).all(axis=2).any(axis=0)
    keep = np.flatnonzero(seen)
    unused = tuple(labels[m] for m in np.flatnonzero(~seen))
    reference = [s.name for s in session.scans].index(session.reference_scan)
    kept = {labels[m]: i for i, m in enumerate(keep)}
    obs = MarkerObservations(
        scans=tuple(s.name for s in session.scans), datasets=tuple(s.dataset for s in session.scans),
        labels=tuple(labels[m] for m in keep), joints=tuple(session.markerset.markers[m].joint for m in keep),
        positions=positions[:, keep], reference=reference,
        mirror_pairs=tuple((kept[a], kept[b]) for a, b in session.markerset.mirror_pairs if a in kept and b in kept))
    return obs, unused


def _blend_by_joint(local, spec) -> dict[str, dict[str, list[float]]]:
    """Per joint, per joint its markers' skin follows (its parent, its children, its skin_follows), the median and
    the largest skin blend weight of its markers (empty for rigid markers)."""
    from pipeline.core.posesolve import skin_joints

    if local.blend is None:
        return {}
    joints = np.array(local.joints)
    names = np.array(skin_joints(spec, local.joints))
    out: dict[str, dict[str, list[float]]] = {}
    for j in dict.fromkeys(local.joints):
        rows = joints == j
        out[j] = {str(names[rows][0, c]): [float(np.median(local.blend[rows, c])), float(local.blend[rows, c].max())]
                  for c in range(names.shape[1]) if names[rows][0, c] != j}
    return out


def _asymmetry_mm(local: np.ndarray, pairs: tuple[tuple[int, int], ...]) -> float:
    """RMS distance (mm) between each paired marker's local position ``(M, 3)`` and its mirror's mirror image: how
    far from symmetric the solve left the pairs (0.0 without pairs)."""
    from pipeline.core.solveproblem import mirror_gaps

    if not pairs:
        return 0.0
    return float(np.sqrt(np.mean(np.sum(mirror_gaps(local, pairs) ** 2, axis=1))) * 1000)


def _per_dataset(datasets: tuple[str, ...], residuals: np.ndarray) -> dict[str, float]:
    """RMS residual (mm) over the seen markers of each data set's scans."""
    rows = np.array(datasets)
    return {d: float(np.sqrt(np.nanmean(residuals[rows == d] ** 2)) * 1000) for d in dict.fromkeys(datasets)}


def _provenance(context: StageContext, config: SolveConfig) -> Provenance:
    inputs = {"skeleton.toml": file_digest(SKELETON_TEMPLATE), "markerset": file_digest(context.session.markerset.path)}
    for scan in context.session.scans:
        inputs[f"markers/{scan.name}"] = file_digest(context.layout.markers_layer(scan.name))
    return Provenance(NAME, config.as_dict(), inputs)


def run(context: StageContext, config: SolveConfig | None = None) -> StageReport:
    from pipeline.core.posesolve import skin_joints, solve, with_mirrored_twins
    from pipeline.usd.skeleton import Rig, ScanPose, SolveReport, skeleton_stage

    config = config or SolveConfig()
    layout = context.layout
    for scan in context.session.scans:
        if not layout.markers_layer(scan.name).is_file():
            raise InputError(layout.markers_layer(scan.name), "missing: run the markers stage first")
    prov = _provenance(context, config)
    if layer_is_current(layout.skeleton_layer, prov):
        return StageReport(NAME, "skipped", "rig/skeleton.usda up to date")

    obs, unused = observations(context)
    spec = load_skeleton(SKELETON_TEMPLATE, dict(zip(obs.labels, obs.joints, strict=True)))
    result = solve(spec, obs, config.options())

    names = list(spec.names)  # the solver's joint order: the template's, parents first
    report = {
        "method": result.method, "robust": result.robust or "none", "markers": config.markers,
        "robust_scale_mm": float(result.robust_scale * 1000) if result.robust_scale is not None else 0.0,
        "rms_mm": float(result.rms * 1000),
        "iterations": int(result.iterations), "seconds": float(result.seconds), "converged": bool(result.converged),
        "residual_scan_mm": {s: float(r * 1000) for s, r in zip(result.scans, result.residual_scan, strict=True)},
        "residual_dataset_mm": _per_dataset(obs.datasets, result.residuals),
        "residual_marker_mm": {m: float(r * 1000) for m, r in zip(obs.labels, result.residual_marker, strict=True)
                               if np.isfinite(r)},
        "outliers": [f"{o.scan}:{o.label}:{o.distance * 1000:.1f}mm" for o in result.outliers],
        "underdetermined": [f"{s}:{j}" for s, j in result.underdetermined],
        "hold_mm": float(config.hold_mm or 0.0),
        "held": [f"{s}:{j}" for s, j in result.held],
        "unused_markers": list(unused),
        "mirror_pairs": len(obs.mirror_pairs),
        "mirror_asymmetry_mm": _asymmetry_mm(result.local_markers.positions, obs.mirror_pairs),
        "blend_by_joint": _blend_by_joint(result.local_markers, spec),
    }
    # The rig carries the unscanned side's markers too, mirrored, for motion capture (docs/design.md).
    local = with_mirrored_twins(result.local_markers, spec)
    report["mirrored_twins"] = len(local.labels) - len(result.local_markers.labels)
    poses = {scan: ScanPose(result.frames[s], result.poses.base_translation[s], result.poses.rotations[s],
                            result.poses.angles[s]) for s, scan in enumerate(result.scans)}
    # The layer leaves out the report's wall time (SolveReport.from_mapping): it stays in this stage's report.
    rig = Rig(tuple(joint_path(spec.joints, n) for n in names), result.kinematics.bone_translations,
              result.kinematics.axes, local.labels, local.joints, local.positions,
              SolveReport.from_mapping(report, strict=True), poses, result.scans[obs.reference], local.blend,
              None if local.blend is None else skin_joints(spec, local.joints))
    stage = skeleton_stage(rig)
    save_stage_atomically(stage, layout.skeleton_layer, prov)
    return StageReport(NAME, "ran", f"{len(result.scans)} scans, {len(obs.labels)} markers: residual RMS "
                                    f"{result.rms * 1000:.2f} mm, {result.iterations} iterations, "
                                    f"{result.seconds:.1f} s ({result.method})", details=report)
