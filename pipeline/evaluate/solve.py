"""The solve section: the kinematic solve against the true joint centres and held-out marker frames."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.asset import AssetLayout
from pipeline.errors import InputError
from pipeline.evaluate.truth import heldout_truth, scan_truth, truth_index
from pipeline.session import Session

NAME = "solve"

BONES = {
    # name: (solved joint, solved joint, true joint, true joint); true joints are MakeHuman bone heads.
    "upper_arm": ("l_shoulder", "l_elbow", "upperarm01.L", "lowerarm01.L"),
    "forearm": ("l_elbow", "l_wrist", "lowerarm01.L", "wrist.L"),
    "shoulder_width": ("l_shoulder", "r_shoulder", "upperarm01.L", "upperarm01.R"),
}
"""The joint correspondence for bone lengths (docs/metrics.md)."""


def needs(layout: AssetLayout, session: Session) -> Path:
    return layout.skeleton_layer


def section(layout: AssetLayout, session: Session, truth_dir: Path) -> dict[str, Any]:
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
    index = truth_index(truth_dir)
    names = [p.rsplit("/", 1)[-1] for p in rig["joint_paths"]]
    solved = {n: rig["bind"][j][:3, 3] for j, n in enumerate(names)}
    truth = scan_truth(truth_dir, session.reference_scan)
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
    frames = np.array([heldout_truth(truth_dir, name)["markers"][column]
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


def rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    return [("solve residual RMS (mm)", f"{s['residual_rms_mm']:.2f}"),
            ("bone length error mean / max (mm)",
             f"{s['bone_length_error_mm']['mean']:.2f} / {s['bone_length_error_mm']['max']:.2f}"),
            ("bone length error max (%)", f"{s['bone_length_error_pct']['max']:.2f}"),
            ("held-out IK marker RMS (mm)", f"{s['heldout_ik_rms_mm']:.2f}"),
            ("solve seconds", f"{s['seconds']:.1f} ({s['method']})")]
