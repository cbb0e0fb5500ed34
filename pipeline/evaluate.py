"""``posable evaluate``: the measured figures of an asset against a virtual session's truth.

Only this module reads ``truth/``. Every section is a plain dict of numbers with stable keys
(``docs/metrics.md``); ``posable evaluate --json FILE`` writes them all.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from rich.table import Table
from scipy.spatial import cKDTree

from pipeline.asset import AssetLayout
from pipeline.errors import InputError
from pipeline.formats.arrays import read_npz
from pipeline.session import Session

MATCH_RADII = 2.0
"""A found dot is the true marker within this many dot radii of it (the identity used for
recall, precision and label accuracy); the position error is measured separately."""


def _truth_index(truth_dir: Path) -> dict[str, Any]:
    path = truth_dir / "truth.json"
    if not path.is_file():
        raise InputError(truth_dir, "not a truth folder (no truth.json); only virtual sessions have truth")
    return json.loads(path.read_text())


def markers_section(layout: AssetLayout, session: Session, truth_dir: Path) -> dict[str, Any]:
    """Marker finding and labelling against the true marker positions of every scan.

    ``recall``: share of the markers visible in a scan (truth) that a found dot matches;
    ``precision``: share of found dots that match a painted marker; ``position_error_mm``:
    distance from a matched dot to its true marker (mean, p95); ``label_accuracy``: share of
    dots with status ``labelled`` whose label is their true marker; ``doubtful``: dots with
    status ``doubtful``; ``labelled``, ``unlabelled``, ``wrong_labels``: counts; ``per_scan``.
    """
    from pipeline.usd.markers import marker_positions, read_markers

    index = _truth_index(truth_dir)
    labels = index["marker_labels"]
    radius = session.markerset.dot_radius
    visible_total = found_visible = found_total = matched_total = 0
    errors: list[float] = []
    labelled = right = doubtful = unlabelled = 0
    per_scan = {}
    for scan in session.scans:
        path = layout.markers_layer(scan.name)
        if not path.is_file():
            raise InputError(path, "missing: run the markers stage first")
        records = read_markers(path)
        truth = read_npz(truth_dir / "scans" / f"{scan.name}.npz")
        painted = np.flatnonzero(truth["marker_painted"])
        true_pos = truth["markers"][painted]
        found = marker_positions(records)
        if len(found):
            distance, nearest = cKDTree(true_pos).query(found)
        else:
            distance, nearest = np.zeros(0), np.zeros(0, int)
        match = np.where(distance <= MATCH_RADII * radius, painted[nearest] if len(found) else -1, -1)
        visible = set(np.flatnonzero(truth["marker_visible"]).tolist())
        hits = set(match[match >= 0].tolist())
        visible_total += len(visible)
        found_visible += len(visible & hits)
        found_total += len(found)
        matched_total += int((match >= 0).sum())
        errors.extend(distance[match >= 0].tolist())
        scan_wrong = 0
        for rec, m in zip(records, match, strict=True):
            if rec.status == "labelled":
                labelled += 1
                ok = m >= 0 and labels[m] == rec.label
                right += ok
                scan_wrong += not ok
            elif rec.status == "doubtful":
                doubtful += 1
            else:
                unlabelled += 1
        per_scan[scan.name] = {"found": len(found), "visible": len(visible), "recall": len(visible & hits) /
                               max(len(visible), 1), "wrong_labels": scan_wrong}
    err_mm = np.array(errors) * 1000.0
    return {
        "recall": found_visible / max(visible_total, 1),
        "precision": matched_total / max(found_total, 1),
        "position_error_mm": {"mean": float(err_mm.mean()) if len(err_mm) else None,
                              "p95": float(np.percentile(err_mm, 95)) if len(err_mm) else None},
        "label_accuracy": right / max(labelled, 1),
        "doubtful": doubtful,
        "labelled": labelled,
        "unlabelled": unlabelled,
        "wrong_labels": labelled - right,
        "per_scan": per_scan,
    }


BONES = {
    # name: (solved joint, solved joint, true joint, true joint); true joints are MakeHuman bone heads.
    "upper_arm": ("l_shoulder", "l_elbow", "upperarm01.L", "lowerarm01.L"),
    "forearm": ("l_elbow", "l_wrist", "lowerarm01.L", "wrist.L"),
    "shoulder_width": ("l_shoulder", "r_shoulder", "upperarm01.L", "upperarm01.R"),
}
"""The joint correspondence for bone lengths (docs/metrics.md)."""


def solve_section(layout: AssetLayout, session: Session, truth_dir: Path) -> dict[str, Any]:
    """The kinematic solve against the true joint centres and held-out marker frames.

    ``residual_rms_mm``: the solve's marker residual; ``bone_length_error_mm`` {``mean``, ``max``}
    and ``bone_length_error_pct`` {``max``} over :data:`BONES` in the reference pose;
    ``bones`` per bone (solved, true, error, mm); ``heldout_ik_rms_mm``: RMS distance between the
    true markers of each held-out pose and the markers of the pose IK finds for them (fixed
    kinematics); ``seconds``, ``method``.
    """
    from pipeline.core.kinematics import Kinematics
    from pipeline.core.posesolve import LocalMarkers, solve_pose
    from pipeline.skeleton import SKELETON_TEMPLATE, load_skeleton
    from pipeline.usd.skeleton import read_skeleton

    if not layout.skeleton_layer.is_file():
        raise InputError(layout.skeleton_layer, "missing: run the solve stage first")
    rig = read_skeleton(layout.skeleton_layer)
    index = _truth_index(truth_dir)
    names = [p.rsplit("/", 1)[-1] for p in rig["joint_paths"]]
    solved = {n: rig["bind"][j][:3, 3] for j, n in enumerate(names)}
    truth = read_npz(truth_dir / "scans" / f"{session.reference_scan}.npz")
    true_joint = dict(zip(index["joint_names"], truth["joint_centres"], strict=True))
    bones = {}
    for bone, (a, b, ta, tb) in BONES.items():
        mine = float(np.linalg.norm(solved[a] - solved[b]))
        real = float(np.linalg.norm(true_joint[ta] - true_joint[tb]))
        bones[bone] = {"solved_mm": mine * 1000, "true_mm": real * 1000, "error_mm": abs(mine - real) * 1000,
                       "error_pct": abs(mine - real) / real * 100}
    errors = [b["error_mm"] for b in bones.values()]

    spec = load_skeleton(SKELETON_TEMPLATE, dict(zip(rig["marker_labels"], rig["marker_joints"], strict=True)))
    kinematics = Kinematics(rig["bone_translations"], rig["axes"])
    local = LocalMarkers(tuple(rig["marker_labels"]), tuple(rig["marker_joints"]), rig["local_markers"])
    column = [index["marker_labels"].index(label) for label in local.labels]
    frames = np.array([read_npz(truth_dir / "heldout" / f"{name}.npz")["markers"][column]
                       for name in sorted(index["heldout"])])
    fit = solve_pose(spec, kinematics, local, frames)
    report = rig["report"]
    return {
        "residual_rms_mm": float(report.get("rms_mm", np.nan)),
        "bone_length_error_mm": {"mean": float(np.mean(errors)), "max": float(np.max(errors))},
        "bone_length_error_pct": {"max": float(max(b["error_pct"] for b in bones.values()))},
        "bones": bones,
        "heldout_ik_rms_mm": float(np.sqrt(np.mean(fit.residual**2)) * 1000),
        "heldout_poses": len(frames),
        "seconds": float(report.get("seconds", np.nan)),
        "method": str(report.get("method", "")),
    }


SECTIONS = {"markers": markers_section, "solve": solve_section}


def evaluate(layout: AssetLayout, session: Session, truth_dir: Path) -> dict[str, Any]:
    """Every section whose stage has run; sections of stages not yet run are left out."""
    out: dict[str, Any] = {"session": session.name, "truth": str(truth_dir)}
    needs = {"markers": layout.markers_layer(session.reference_scan), "solve": layout.skeleton_layer}
    for name, section in SECTIONS.items():
        if needs[name].is_file():
            out[name] = section(layout, session, truth_dir)
    return out


def metrics_table(result: dict[str, Any]) -> Table:
    """The headline figures of ``posable evaluate`` as a table."""
    table = Table(title="evaluation against the virtual session's truth")
    table.add_column("figure")
    table.add_column("value", justify="right")
    rows = []
    if m := result.get("markers"):
        rows += [("markers recall", f"{m['recall']:.4f}"), ("markers precision", f"{m['precision']:.4f}"),
                 ("marker position error mean / p95 (mm)",
                  f"{m['position_error_mm']['mean']:.2f} / {m['position_error_mm']['p95']:.2f}"),
                 ("label accuracy", f"{m['label_accuracy']:.4f}"),
                 ("labelled / doubtful / unlabelled dots", f"{m['labelled']} / {m['doubtful']} / {m['unlabelled']}")]
    if s := result.get("solve"):
        rows += [("solve residual RMS (mm)", f"{s['residual_rms_mm']:.2f}"),
                 ("bone length error mean / max (mm)",
                  f"{s['bone_length_error_mm']['mean']:.2f} / {s['bone_length_error_mm']['max']:.2f}"),
                 ("bone length error max (%)", f"{s['bone_length_error_pct']['max']:.2f}"),
                 ("held-out IK marker RMS (mm)", f"{s['heldout_ik_rms_mm']:.2f}"),
                 ("solve seconds", f"{s['seconds']:.1f} ({s['method']})")]
    for name, value in rows:
        table.add_row(name, value)
    return table
