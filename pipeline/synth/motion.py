"""The virtual session's motion take: a few seconds of upper-body motion as BVH and as TRC markers.

``posable synth`` adds one take to every session (docs/virtual-session.md)::

    motion/<take>.bvh        the take on a generic mocap hierarchy (cm, A-pose rest, ZXY/ZYX/XYZ channels)
    motion/<take>.trc        the subject's skin markers per frame (mm), with dropouts
    truth/motion/<take>.npz  the true Table-1 pose of every frame, true markers and joint centres,
                             true surfaces at every 30th frame

The motion (:data:`KEYS`) is written in the vocabulary of :mod:`pipeline.specs.poses`: a reach forward,
the arm raised into a wave (shoulder rotation and wrist swinging twice), then a torso twist one way
and the other while the arm comes down, keyframes joined by monotone cubic (PCHIP) curves, so it
is smooth (C1) and never leaves the range between its keys, which stay inside the ranges the
scans sample (Table 1; the right arm, never scanned, stays neutral). Every frame's pose drives
the same ground truth as the scans (:func:`pipeline.synth.posing.posed_points`); the markers are
the session's marker placement on that surface, as in a scan.

The BVH is the same poses on the solved skeleton's template, written through the inverse of
``assets_templates/upper_body/retarget_mocap.toml`` (:func:`pipeline.motion.retarget.to_source`), so
retargeting it with that map onto a skeleton with the template's kinematics reproduces
:func:`pipeline.core.namedpose.skeleton_poses` of the true poses exactly (to the file's 6
decimals); on a solved skeleton it gives the same joint-angle changes on that skeleton's axes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import PchipInterpolator

from pipeline.core.namedpose import skeleton_poses
from pipeline.formats.arrays import write_npz
from pipeline.formats.bvh import BvhJoint, write_bvh
from pipeline.formats.trc import trajectories, write_trc
from pipeline.motion.retarget import MOCAP_RETARGET, load_retarget, template_skeleton, to_source
from pipeline.specs.poses import POSE_PARAMETERS, validated_pose
from pipeline.synth import posing
from pipeline.synth.markerplan import MarkerPlacement
from pipeline.synth.subject import Subject

TAKE = "reach_wave_twist"
FRAME_RATE = 30.0
FRAME_COUNT = 120
"""4 seconds at 30 frames per second, frames numbered 1 to 120."""
FIRST_FRAME = 1
SURFACE_EVERY = 30
"""True surfaces are stored at frames 1, 31, 61, 91."""
BVH_DECIMALS = 6
TRC_DECIMALS = 5
"""Millimetres to 10 nm: what a mocap export writes, far below the skin's sliding."""
DROPOUT_GAPS = 0.4
"""Mean number of gaps per marker over the take (each 3 to 20 frames): occlusions, as a mocap system has."""

KEYS: tuple[tuple[float, dict[str, float]], ...] = (
    (0.0, {}),
    (0.2, {}),  # a still start: the curves leave the neutral pose with zero speed
    (0.9, {"l_shoulder_flexion": 55, "l_shoulder_abduction": 5, "l_elbow_bend": 25, "l_clavicle_protraction": 15,
           "l_wrist_flexion": 10, "torso_flexion": 8, "torso_twist": 10}),  # reach forward
    (1.6, {"l_shoulder_flexion": 15, "l_shoulder_abduction": 40, "l_shoulder_rotation": -30, "l_elbow_bend": 95,
           "l_elbow_twist": 60, "l_clavicle_elevation": 12, "l_clavicle_protraction": 5, "l_wrist_flexion": 0,
           "torso_flexion": 3, "torso_twist": 5}),  # arm up for the wave
    (1.95, {"l_shoulder_rotation": -40, "l_wrist_flexion": -20, "l_elbow_twist": 70}),  # wave
    (2.3, {"l_shoulder_rotation": -15, "l_wrist_flexion": 15, "l_elbow_twist": 55}),
    (2.65, {"l_shoulder_rotation": -40, "l_wrist_flexion": -20, "l_elbow_twist": 70}),
    (3.0, {"l_shoulder_rotation": -15, "l_wrist_flexion": 10, "l_elbow_twist": 55, "torso_twist": 0}),
    (3.5, {"l_shoulder_flexion": 10, "l_shoulder_abduction": 15, "l_shoulder_rotation": 0, "l_elbow_bend": 60,
           "l_elbow_twist": 30, "l_clavicle_elevation": 5, "l_wrist_flexion": 0, "torso_twist": 25,
           "torso_lateral_flexion": -10, "torso_flexion": 0}),  # torso twist to the left, arm coming down
    (4.0, {"l_shoulder_flexion": 0, "l_shoulder_abduction": -20, "l_elbow_bend": 25, "l_elbow_twist": 0,
           "l_clavicle_elevation": 0, "l_clavicle_protraction": 0, "torso_twist": -15,
           "torso_lateral_flexion": 10, "torso_flexion": 5}),  # and to the right
)
"""Keyframes (seconds, the parameters that change; the others keep their previous value)."""


def _cm(direction: tuple[float, float, float], length: float) -> tuple[float, float, float]:
    v = np.asarray(direction, dtype=np.float64)
    v = v / np.linalg.norm(v) * length
    return (round(float(v[0]), 4) + 0.0, round(float(v[1]), 4) + 0.0, round(float(v[2]), 4) + 0.0)


def mocap_hierarchy() -> tuple[BvhJoint, ...]:
    """The take's BVH hierarchy: a generic mocap skeleton in centimetres, A-pose rest (arms 45 degrees
    down), Y up, facing +Z, with neck and head the retarget map leaves out."""
    torso = ("Zrotation", "Xrotation", "Yrotation")
    arm = ("Zrotation", "Yrotation", "Xrotation")
    hand = ("Xrotation", "Yrotation", "Zrotation")
    joints = [
        BvhJoint("Hips", -1, (0.0, 0.0, 0.0), ("Xposition", "Yposition", "Zposition", *torso)),
        BvhJoint("Spine", 0, (0.0, 8.0, -1.0), torso),
        BvhJoint("Spine1", 1, (0.0, 20.0, 0.5), torso),
        BvhJoint("Neck", 2, (0.0, 24.0, 0.5), torso),
        BvhJoint("Head", 3, (0.0, 9.0, 1.5), torso, end_site=(0.0, 18.0, 0.0)),
    ]
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        down = (sign, -1.0, 0.0)  # the A-pose arm direction
        first = len(joints)
        joints += [
            BvhJoint(f"{side}Shoulder", 2, (sign * 3.0, 21.0, 1.5), arm),
            BvhJoint(f"{side}Arm", first, (sign * 14.0, 0.0, 0.0), arm),
            BvhJoint(f"{side}ForeArm", first + 1, _cm(down, 28.0), arm),
            BvhJoint(f"{side}Hand", first + 2, _cm(down, 25.0), hand, end_site=_cm(down, 18.0)),
        ]
    return tuple(joints)


def take_poses(frame_count: int = FRAME_COUNT, frame_rate: float = FRAME_RATE) -> list[dict[str, float]]:
    """The take's pose (every Table-1 parameter, degrees) at each frame, from :data:`KEYS`."""
    times = np.array([t for t, _ in KEYS])
    table = np.zeros((len(KEYS), len(POSE_PARAMETERS)))
    current = dict.fromkeys(POSE_PARAMETERS, 0.0)
    for k, (_, change) in enumerate(KEYS):
        current.update({key: float(v) for key, v in validated_pose(change).items() if key in change})
        table[k] = [current[p] for p in POSE_PARAMETERS]
    curves = PchipInterpolator(times, table, axis=0)
    samples = curves(np.arange(frame_count) / frame_rate)
    return [validated_pose(dict(zip(POSE_PARAMETERS, (float(v) for v in row), strict=True))) for row in samples]


def _dropouts(frame_count: int, marker_count: int, rng: np.random.Generator) -> np.ndarray:
    """``(F, M)`` bool: samples a mocap system would miss (gaps of 3 to 20 frames)."""
    missing = np.zeros((frame_count, marker_count), dtype=bool)
    for m in range(marker_count):
        for _ in range(rng.poisson(DROPOUT_GAPS)):
            length = int(rng.integers(3, 21))
            start = int(rng.integers(0, max(1, frame_count - length)))
            missing[start:start + length, m] = True
    return missing


def write_take(root: str | Path, subject: Subject, placement: MarkerPlacement, seed: int,
               joint_names: list[str] | None = None, take: str = TAKE) -> dict[str, Any]:
    """Write the take's BVH, TRC and truth into the session folder ``root``; returns a summary.

    ``joint_names``: the order of the truth's joint centres (``truth.json``'s ``joint_names``).
    The dropouts are drawn from their own generator (seeded by ``seed``), so the take changes no
    other byte of the session.
    """
    root = Path(root)
    poses = take_poses()
    frames = np.arange(FIRST_FRAME, FIRST_FRAME + len(poses), dtype=np.int64)

    # BVH: the poses on the skeleton template, through the inverse of the retarget map.
    target = template_skeleton()
    natural = skeleton_poses(poses, target.names, target.parents.tolist(), target.kinematics,
                             target.base_translation)
    bvh = to_source(load_retarget(MOCAP_RETARGET), mocap_hierarchy(), target, natural, 1.0 / FRAME_RATE,
                    f"{take}.bvh")
    write_bvh(root / "motion" / f"{take}.bvh", bvh, precision=BVH_DECIMALS)

    # TRC: the skin markers on the true surface, with occlusion gaps.
    joint_names = joint_names or sorted(posing.JOINT_CENTRES)
    markers = np.empty((len(poses), len(placement.labels), 3))
    centres = np.empty((len(poses), len(joint_names), 3))
    surface_frames = np.arange(0, len(poses), SURFACE_EVERY)
    surfaces = []
    for f, pose in enumerate(poses):
        points = posing.posed_points(subject, pose)
        markers[f] = placement.positions(points, subject.triangles)
        joints = posing.joint_centres(subject, pose)
        centres[f] = [joints[n] for n in joint_names]
        if f in surface_frames:
            surfaces.append(points.astype(np.float32))
    rng = np.random.default_rng([seed, 0x6D6F74])  # "mot": independent of the session's own generator
    missing = _dropouts(len(poses), len(placement.labels), rng)
    observed = np.where(missing[..., None], np.nan, markers)
    write_trc(root / "motion" / f"{take}.trc", trajectories(placement.labels, observed, FRAME_RATE, FIRST_FRAME),
              units="mm", decimals=TRC_DECIMALS)

    write_npz(root / "truth" / "motion" / f"{take}.npz", {
        "frames": frames,
        "frame_rate": np.float64(FRAME_RATE),
        "pose_parameters": np.array(POSE_PARAMETERS),
        "poses": np.array([[p[k] for k in POSE_PARAMETERS] for p in poses]),
        "markers": markers,
        "marker_missing": missing,
        "joint_centres": centres,
        "surface_frames": frames[surface_frames],
        "surfaces": np.array(surfaces),
    })
    return {"take": take, "frames": len(poses), "frame_rate": FRAME_RATE,
            "dropouts": float(missing.mean()), "surface_frames": [int(f) for f in frames[surface_frames]]}
