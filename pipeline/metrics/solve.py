"""The solve section: the kinematic solve against the true joint centres and held-out marker frames."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.asset import AssetLayout, recorded_seconds
from pipeline.errors import InputError
from pipeline.metrics.truth import heldout_truth, mocap_marker_labels, scan_truth, truth_index
from pipeline.session import Session
from pipeline.stages.solve import loss_of

NAME = "solve"

BONES = {
    # name: (solved joint, solved joint, true joint, true joint); true joints are MakeHuman bone heads.
    "upper_arm": ("l_shoulder", "l_elbow", "upperarm01.L", "lowerarm01.L"),
    "forearm": ("l_elbow", "l_wrist", "lowerarm01.L", "wrist.L"),
    "shoulder_width": ("l_shoulder", "r_shoulder", "upperarm01.L", "upperarm01.R"),
}
"""The joint correspondence for bone lengths (docs/metrics.md). The virtual subject's posing
(:mod:`pipeline.synth.posing`) turns every paper joint about exactly these points (the clavicle
about ``clavicle``'s head, the shoulder's swing and both halves of its twist about
``upperarm01``'s head, elbow bend and twist about ``lowerarm01``'s head, the wrist about
``wrist``'s head), so they are the true centres of rotation (docs/solve-accuracy.md)."""

TRUE_CENTRES = {
    "l_clavicle": "clavicle.L", "l_shoulder": "upperarm01.L", "l_elbow": "lowerarm01.L",
    "l_forearm": "lowerarm01.L", "l_wrist": "wrist.L",
}
"""Solved joint -> true centre, for the joints whose true position the subject defines. The
torso's two joints have none: the subject's spine bends at four (``spine01``-``spine04``)."""


def needs(layout: AssetLayout, session: Session) -> Path:
    return layout.skeleton_layer


def section(layout: AssetLayout, session: Session, truth_dir: Path) -> dict[str, Any]:
    """The kinematic solve against the true joint centres and held-out marker frames.

    ``residual_rms_mm``: the solve's marker residual; ``bone_length_error_mm`` {``mean``, ``max``}
    and ``bone_length_error_pct`` {``max``} over :data:`BONES` in the reference pose;
    ``bones`` per bone (solved, true, error, mm); ``heldout_ik_rms_mm``: RMS distance between the
    true markers of each held-out pose and the markers of the pose IK finds for them (fixed
    kinematics); ``residual_dataset_mm`` per data set; ``floor`` (:func:`true_centre_floor`) and
    ``residual_vs_floor``, the residual over the floor's; ``seconds``: the solve's minimiser time as
    ``posable.json`` records it (NaN when it does not), ``method``.
    """
    from pipeline.core.posesolve import solve_pose
    from pipeline.specs.skeleton import SKELETON_TEMPLATE, load_skeleton
    from pipeline.usd.skeleton import read_skeleton

    if not layout.skeleton_layer.is_file():
        raise InputError(layout.skeleton_layer, "missing: run the solve stage first")
    rig = read_skeleton(layout.skeleton_layer)
    index = truth_index(truth_dir)
    names = rig.joint_names
    solved = {n: rig.bind[j][:3, 3] for j, n in enumerate(names)}
    truth = scan_truth(truth_dir, session.reference_scan)
    true_joint = dict(zip(index["joint_names"], truth["joint_centres"], strict=True))
    bones = bone_errors(solved, true_joint)
    errors = [b["error_mm"] for b in bones.values()]

    spec = load_skeleton(SKELETON_TEMPLATE, rig.marker_map)
    kinematics = rig.kinematics
    local = rig.markers
    frames = _heldout_frames(truth_dir, index, local.labels)
    fit = solve_pose(spec, kinematics, local, frames)
    report = rig.report
    floor = true_centre_floor(layout, session, truth_dir, true_joint,
                              dict(zip(names, kinematics.bone_translations, strict=True)),
                              dict(zip(names, kinematics.axes, strict=True)), loss_of(report.robust),
                              blended=report.markers == "blended")
    seconds = recorded_seconds(layout, "solve", "seconds")  # posable.json: the layer holds no wall time
    return {
        "residual_rms_mm": report.rms_mm,
        "residual_dataset_mm": dict(report.residual_dataset_mm),
        "bone_length_error_mm": {"mean": float(np.mean(errors)), "max": float(np.max(errors))},
        "bone_length_error_pct": {"max": float(max(b["error_pct"] for b in bones.values()))},
        "bones": bones,
        "heldout_ik_rms_mm": float(np.sqrt(np.mean(fit.residual**2)) * 1000),
        "heldout_poses": len(frames),
        "floor": floor,
        "residual_vs_floor": report.rms_mm / floor["residual_rms_mm"],
        "seconds": float(np.nan if seconds is None else seconds),
        "method": report.method,
    }


def bone_errors(solved: Mapping[str, np.ndarray], true_joint: Mapping[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Each bone of :data:`BONES` from joint centres ``(3,)`` in metres (solved joint -> centre, true joint ->
    centre, the same pose): ``solved_mm``, ``true_mm``, ``error_mm`` (absolute) and ``error_pct``."""
    bones = {}
    for bone, (a, b, ta, tb) in BONES.items():
        mine = float(np.linalg.norm(solved[a] - solved[b]))
        real = float(np.linalg.norm(true_joint[ta] - true_joint[tb]))
        bones[bone] = {"solved_mm": mine * 1000, "true_mm": real * 1000, "error_mm": abs(mine - real) * 1000,
                       "error_pct": abs(mine - real) / real * 100}
    return bones


def _heldout_frames(truth_dir: Path, index: dict[str, Any], labels: tuple[str, ...]) -> np.ndarray:
    """The held-out poses' true marker positions (F, M, 3) in ``labels`` order (NaN for a label the truth lacks:
    a rig's mirror twins in a truth that has none)."""
    from pipeline.core.posesolve import frames_in_order

    frames = np.array([heldout_truth(truth_dir, name)["markers"] for name in sorted(index["heldout"])])
    return frames_in_order(mocap_marker_labels(index), frames, labels)


def true_centre_floor(layout: AssetLayout, session: Session, truth_dir: Path, true_joint: dict[str, np.ndarray],
                      translations: dict[str, np.ndarray], axes: dict[str, np.ndarray], robust: str | None = None,
                      blended: bool = False) -> dict[str, Any]:
    """The best fit of the solve's own observations with the arm's true joint centres held fixed.

    The skeleton template with the bone translations between the joints of :data:`TRUE_CENTRES`
    set to the true centres (reference pose) and fixed; the torso's translations, the clavicle's
    place on the torso, the axes, every pose and every local marker position solved as the solve
    stage does, starting from the solved ``translations`` and ``axes`` (joint -> (3,), so the fit
    finds the minimum next to the solve's, not another one). What is left is what the model's segments
    cannot follow of the skin: no skeleton the solve could find does much better. ``robust`` and ``blended``: the
    solve's loss and marker model (the rig's report), so that both fits weigh and move the same markers alike.
    ``residual_rms_mm`` and ``residual_dataset_mm`` as the solve's; ``heldout_ik_rms_mm``: IK with
    this fit's kinematics and local markers.
    """
    import dataclasses

    from pipeline.core.posesolve import SolveOptions, solve, solve_pose, with_mirrored_twins
    from pipeline.specs.skeleton import SKELETON_TEMPLATE, load_skeleton
    from pipeline.stages.solve import read_observations

    obs, _ = read_observations(session, layout)
    spec = load_skeleton(SKELETON_TEMPLATE, dict(zip(obs.labels, obs.joints, strict=True)))
    by_name = {j.name: j for j in spec.joints}
    mirror = np.array([-1.0, 1.0, 1.0])
    joints = []
    for joint in spec.joints:
        if joint.parent is not None:
            joint = dataclasses.replace(joint, translation=tuple(float(x) for x in translations[joint.name]),
                                        axis=None if joint.axis is None else tuple(float(x) for x in axes[joint.name]))
        original = by_name[joint.mirror] if joint.mirror else joint
        parent = by_name[original.parent] if original.parent else None
        if original.name in TRUE_CENTRES and parent is not None and parent.name in TRUE_CENTRES:
            t = true_joint[TRUE_CENTRES[original.name]] - true_joint[TRUE_CENTRES[parent.name]]
            t = t * mirror if joint.mirror else t
            joint = dataclasses.replace(joint, translation=tuple(float(x) for x in t), translation_fixed=True)
        joints.append(joint)
    pinned = dataclasses.replace(spec, joints=tuple(joints))
    result = solve(pinned, obs, SolveOptions(robust=robust, underdetermined="allow", blended=blended))
    local = with_mirrored_twins(result.local_markers, pinned)
    frames = _heldout_frames(truth_dir, truth_index(truth_dir), local.labels)
    fit = solve_pose(pinned, result.kinematics, local, frames)
    per_dataset = {}
    for dataset in dict.fromkeys(obs.datasets):
        rows = np.array(obs.datasets) == dataset
        per_dataset[dataset] = float(np.sqrt(np.nanmean(result.residuals[rows] ** 2)) * 1000)
    return {"residual_rms_mm": float(result.rms * 1000), "residual_dataset_mm": per_dataset,
            "heldout_ik_rms_mm": float(np.sqrt(np.mean(fit.residual ** 2)) * 1000)}


def rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    return [("solve residual RMS (mm)", f"{s['residual_rms_mm']:.2f}"),
            ("solve residual, floor at the true centres (mm)", f"{s['floor']['residual_rms_mm']:.2f} "
                                                 f"(x{s['residual_vs_floor']:.2f})"),
            ("bone length error mean / max (mm)",
             f"{s['bone_length_error_mm']['mean']:.2f} / {s['bone_length_error_mm']['max']:.2f}"),
            ("bone length error max (%)", f"{s['bone_length_error_pct']['max']:.2f}"),
            ("held-out IK marker RMS (mm)", f"{s['heldout_ik_rms_mm']:.2f} "
                                            f"(floor {s['floor']['heldout_ik_rms_mm']:.2f})"),
            ("solve seconds", f"{s['seconds']:.1f} ({s['method']})")]
