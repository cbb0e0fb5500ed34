"""The interpolation section: the posable body at held-out poses against the true surface (paper §5, Fig. 7).

For each held-out pose of the truth, its pose is solved from its true markers by IK with the asset's kinematics
held fixed (as :mod:`pipeline.metrics.solve` does), the body is evaluated with every method of
:data:`pipeline.body.METHODS`, and each level-``L`` sample of the body is measured against the true surface
(closest point on the true mesh), over everything the cage covers. Leave-one-out: each example scan is predicted
from the others at its own solved pose and measured against its true surface. Limits: the same examples
evaluated with themselves included (what the template, the displacement and the solved pose reach at all), and
at poses solved by IK from their true markers (how much the IK's pose error costs). Keys: docs/metrics.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.asset import AssetLayout
from pipeline.core.closest import MeshProximity
from pipeline.errors import InputError
from pipeline.metrics.truth import heldout_truth, mocap_marker_labels, scan_truth, subject_truth, truth_index
from pipeline.session import Session

NAME = "interpolation"
LEVEL = 4
"""Samples measured: level 4 (about 25k points on the shipped cage), fine enough for the figures at a quarter of
level 5's cost."""
CREASE_RADIUS = 0.06
"""Metres (bind pose): samples this close to an elbow joint centre or an armpit point are the ``creases``."""
ARMPITS = {"l": ("chest.flc", "chest.blc"), "r": ("chest.frc", "chest.brc")}
"""Control points whose mean is each armpit point: the lower corners of the arm hole (cage.toml)."""
REGIONS = ("arm", "shoulder", "torso", "creases")
LOO_METHODS = ("nearest", "knn", "rbf")


class TrueSurface(MeshProximity):
    """A true mesh with its k-d tree built once, for many distance queries."""

    def distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:  # type: ignore[override]
        """``(N,)`` metres from each point ``(N, 3)`` to the mesh (exact among the nearest candidates)."""
        return super().distance(points)[0]

    def normals(self, triangles: NDArray[np.int64]) -> NDArray[np.float64]:
        """Unit normals ``(N, 3)`` of the given triangles."""
        c = self.corners[triangles]
        n = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


FIT_JOINTS = ("base", "waist", "abdomen", "l_clavicle", "l_shoulder", "l_elbow", "l_forearm", "l_wrist")
"""The joints :func:`fit_pose_to_surface` moves (the right side stays where the pose has it)."""


def fit_pose_to_surface(body: Any, pose: Any, surface: TrueSurface, method: str = "knn", level: int = 3,
                        rounds: int = 4, max_distance: float = 0.03) -> Any:
    """The pose of the skeleton that brings ``body``'s surface closest to a true surface: an oracle of pose
    estimation, to tell the interpolation's error from the pose's. Point-to-plane ICP from ``pose``: each round
    matches the level-``level`` samples to their closest true points (farther than ``max_distance`` metres:
    left out), then a robust least-squares step over the base translation and the rotations of
    :data:`FIT_JOINTS` (rotation vectors on the starting rotations, angle offsets for axis joints).
    Returns the fitted pose (a ``Poses`` of length 1)."""
    import scipy.optimize

    from pipeline.core.kinematics import Poses
    from pipeline.core.rotations import quat_from_axis_angle, quat_multiply

    names = list(body.joint_names)
    axes = body.kinematics.axes
    balls = [names.index(j) for j in FIT_JOINTS if not np.linalg.norm(axes[names.index(j)]) > 0]
    hinges = [names.index(j) for j in FIT_JOINTS if np.linalg.norm(axes[names.index(j)]) > 0]

    def posed(x: NDArray[np.float64]) -> Any:
        rot = pose.rotations.copy()
        ang = pose.angles.copy()
        for k, j in enumerate(balls):
            w = x[3 + 3 * k:6 + 3 * k]
            angle = float(np.linalg.norm(w))
            rot[0, j] = quat_multiply(pose.rotations[0, j], quat_from_axis_angle(w if angle > 0 else [1.0, 0, 0],
                                                                                angle))
        for k, j in enumerate(hinges):
            ang[0, j] = pose.angles[0, j] + x[3 + 3 * len(balls) + k]
            rot[0, j] = quat_from_axis_angle(axes[j], ang[0, j])
        return Poses(pose.base_translation + x[:3], rot, ang)

    x = np.zeros(3 + 3 * len(balls) + len(hinges))
    for _ in range(rounds):
        points = body.evaluate(posed(x), level, method=method)
        target, tri = surface.closest(points)
        keep = np.linalg.norm(points - target, axis=1) < max_distance
        target, normal = target[keep], surface.normals(tri[keep])

        def residual(y: NDArray[np.float64], keep=keep, target=target, normal=normal) -> NDArray[np.float64]:
            p = body.evaluate(posed(y), level, method=method)[keep]
            return np.einsum("ij,ij->i", p - target, normal)

        x = scipy.optimize.least_squares(residual, x, loss="soft_l1", f_scale=0.003, max_nfev=8,
                                         diff_step=1e-4).x
    return posed(x)


def distance_stats(distances: NDArray[np.float64]) -> dict[str, float]:
    """``mean_mm``, ``p95_mm``, ``max_mm`` of distances in metres (NaN when there are none)."""
    mm = np.asarray(distances) * 1000.0
    if mm.size == 0:
        return {"mean_mm": float("nan"), "p95_mm": float("nan"), "max_mm": float("nan")}
    return {"mean_mm": float(mm.mean()), "p95_mm": float(np.percentile(mm, 95)), "max_mm": float(mm.max())}


def sample_regions(body: Any, level: int) -> dict[str, NDArray[np.bool_]]:
    """Per region of :data:`REGIONS`, which level-``level`` samples of ``body`` belong to it.

    ``arm``: samples of faces tagged arm (the arm+shoulder band included); ``shoulder``: of faces tagged shoulder
    but not arm; ``torso``: of faces tagged torso only; a sample on the border of two regions counts in both.
    ``creases``: samples within :data:`CREASE_RADIUS` (bind pose) of either elbow joint's centre or either
    armpit point (:data:`ARMPITS`), whatever their region.
    """
    from pipeline.body.model import region_of_faces

    sd = body.subdivision
    grids = sd.face_grids(level)
    tags = np.array(region_of_faces(body.data.face_datasets))
    out = {}
    for region in ("arm", "shoulder", "torso"):
        mask = np.zeros(sd.vertex_count(level), dtype=bool)
        mask[grids[tags == region].ravel()] = True
        out[region] = mask
    positions, _, _ = sd.limit(body.data.cage_points, level)
    names = list(body.joint_names)
    centres = [body.data.bind[names.index(j), :3, 3] for j in ("l_elbow", "r_elbow") if j in names]
    points = list(body.data.point_names)
    for pair in ARMPITS.values():
        if all(p in points for p in pair):
            centres.append(np.mean([body.data.cage_points[points.index(p)] for p in pair], axis=0))
    crease = np.zeros(len(positions), dtype=bool)
    for c in centres:
        crease |= np.linalg.norm(positions - c, axis=1) < CREASE_RADIUS
    out["creases"] = crease
    return out


def needs(layout: AssetLayout, session: Session) -> Path:
    return layout.examples_layer


def _measure(body: Any, poses: Any, surfaces: list[TrueSurface], methods: tuple[str, ...], level: int,
             exclude: list[str | None] | None = None) -> dict[str, list[NDArray[np.float64]]]:
    """Per method, per pose, the distances ``(N,)`` from the body's samples to that pose's true surface."""
    out: dict[str, list[NDArray[np.float64]]] = {m: [] for m in methods}
    for i, surface in enumerate(surfaces):
        pose = poses.scan(i)
        for m in methods:
            ex = None if exclude is None or m in ("template", "static") else exclude[i]
            out[m].append(surface.distance(body.evaluate(pose, level, method=m, exclude=ex)))
    return out


def _table(distances: dict[str, list[NDArray[np.float64]]], regions: dict[str, NDArray[np.bool_]]
           ) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, dict[str, float]]]]:
    totals = {m: distance_stats(np.concatenate(d)) for m, d in distances.items()}
    by_region = {r: {m: distance_stats(np.concatenate([x[mask] for x in d])) for m, d in distances.items()}
                 for r, mask in regions.items()}
    return totals, by_region


def section(layout: AssetLayout, session: Session, truth_dir: Path, level: int = LEVEL,
            oracle: bool = False) -> dict[str, Any]:
    """The posable body at the held-out poses and leave-one-out over the examples (docs/metrics.md).

    ``methods.<method>``: ``mean_mm``, ``p95_mm``, ``max_mm`` over all held-out poses' samples; ``regions.<region>
    .<method>``: the same per region (:func:`sample_regions`); ``per_pose.<pose>.<method>``: mean mm;
    ``poses``: how many; ``ik_rms_mm``: the IK's marker residual; ``true_pose.<method>``: the held-out poses
    evaluated at their true Table-1 angles carried onto the solved skeleton
    (:func:`pipeline.core.namedpose.skeleton_poses`) instead of IK; ``loo``: leave-one-out per method (and
    ``by_dataset``), ``self`` (each example with itself included) and ``ik_pose`` (itself included, at the pose IK
    finds from its true markers); ``examples``, ``dropped`` (examples left out for underdetermined joints),
    ``level``, ``samples``, ``blend``, ``k``. With ``oracle``: ``oracle_pose.<method>`` for template, static and
    knn at the pose :func:`fit_pose_to_surface` fits to each true surface for that method (slow: one fit per surface).
    """
    from pipeline.body import METHODS
    from pipeline.body.model import PosableBody
    from pipeline.core.namedpose import skeleton_poses

    if not layout.examples_layer.is_file():
        raise InputError(layout.examples_layer, "missing: run the displace stage first")
    body = PosableBody.load(layout.root, level=level)
    index = truth_index(truth_dir)
    triangles = np.asarray(subject_truth(truth_dir)["triangles"], dtype=np.int64)
    regions = sample_regions(body, level)
    names = sorted(index["heldout"])
    truths = [heldout_truth(truth_dir, n) for n in names]
    fit = body.solve_poses(np.array([t["markers"] for t in truths]), mocap_marker_labels(index))
    surfaces = [TrueSurface(np.asarray(t["surface"], dtype=np.float64), triangles) for t in truths]
    held = _measure(body, fit.poses, surfaces, METHODS, level)
    totals, by_region = _table(held, regions)
    per_pose = {n: {m: float(held[m][i].mean() * 1000.0) for m in METHODS} for i, n in enumerate(names)}
    true = skeleton_poses([index["heldout"][n]["pose"] for n in names], body.joint_names, list(body.data.parents),
                          body.kinematics, body.rest_pose().base_translation[0])
    at_true = _measure(body, true, surfaces, METHODS, level)
    extra: dict[str, Any] = {"true_pose": {m: distance_stats(np.concatenate(d)) for m, d in at_true.items()}}
    if oracle:
        fitted: dict[str, list[NDArray[np.float64]]] = {}
        for m in ("template", "static", "knn"):
            fitted[m] = [s.distance(body.evaluate(fit_pose_to_surface(body, fit.poses.scan(i), s, m), level,
                                                  method=m)) for i, s in enumerate(surfaces)]
        extra["oracle_pose"] = {m: distance_stats(np.concatenate(d)) for m, d in fitted.items()}
        extra["oracle_per_pose"] = {n: {m: float(fitted[m][i].mean() * 1000.0) for m in fitted}
                                    for i, n in enumerate(names)}

    # Leave one out: each example from the others, at its own solved pose.
    scans = [s for s in body.examples if s != body.reference and (Path(truth_dir) / "scans" / f"{s}.npz").is_file()]
    scan_truths = [scan_truth(truth_dir, s) for s in scans]
    from pipeline.core.kinematics import Poses

    poses = Poses(*(np.concatenate([getattr(body.example_pose(s), a) for s in scans])
                    for a in ("base_translation", "rotations", "angles")))
    scan_surfaces = [TrueSurface(np.asarray(t["surface"], dtype=np.float64), triangles) for t in scan_truths]
    loo = _measure(body, poses, scan_surfaces, ("template", "static", *LOO_METHODS), level, exclude=list(scans))
    own = _measure(body, poses, scan_surfaces, ("knn",), level)
    ik = body.solve_poses(np.array([t["markers"] for t in scan_truths]), list(index["marker_labels"]))
    at_ik = _measure(body, ik.poses, scan_surfaces, ("knn",), level)
    datasets = {s: next(e.dataset for e in body.data.examples if e.scan == s) for s in scans}
    by_dataset = {ds: {m: distance_stats(np.concatenate([d[i] for i, s in enumerate(scans) if datasets[s] == ds]))
                       for m, d in loo.items()} for ds in sorted(set(datasets.values()))}
    return {
        "methods": totals,
        "regions": by_region,
        "per_pose": per_pose,
        "poses": len(names),
        "ik_rms_mm": float(np.sqrt(np.mean(fit.residual**2)) * 1000.0),
        "loo": {"methods": {m: distance_stats(np.concatenate(d)) for m, d in loo.items()}, "by_dataset": by_dataset,
                "self": distance_stats(np.concatenate(own["knn"])),
                "ik_pose": distance_stats(np.concatenate(at_ik["knn"])),
                "per_scan": {s: {m: float(loo[m][i].mean() * 1000.0) for m in loo} for i, s in enumerate(scans)},
                "scans": len(scans)},
        **extra,
        "examples": len(body.examples),
        "dropped": {s: list(j) for s, j in body.dropped.items()},
        "level": level,
        "samples": int(body.sample_count(level)),
        "blend": body.blend,
        "k": body.k,
    }


def rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    out = []
    for m in ("template", "static", "nearest", "knn", "rbf"):
        if m in s["methods"]:
            r = s["methods"][m]
            out.append((f"held-out {m} mean / p95 / max (mm)",
                        f"{r['mean_mm']:.2f} / {r['p95_mm']:.2f} / {r['max_mm']:.1f}"))
    loo = s["loo"]["methods"]
    out.append(("leave-one-out knn / static mean (mm)",
                f"{loo['knn']['mean_mm']:.2f} / {loo['static']['mean_mm']:.2f}"))
    out.append(("held-out poses, IK marker RMS (mm)", f"{s['poses']}, {s['ik_rms_mm']:.2f}"))
    return out
