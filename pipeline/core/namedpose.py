"""Poses people write (the joint angles of Table 1, degrees) as poses of the solved skeleton.

``session.toml``'s ``[poses.<name>]`` tables and the virtual subject use the vocabulary of :mod:`pipeline.specs.poses`:
each angle is a rotation about an axis fixed in the parent segment's neutral frame, through the joint
(docs/virtual-session.md). On the solved skeleton the neutral pose is the reference scan, whose rotations the
solve locks at zero, so every joint frame is world-aligned there and a rotation "about an axis of the parent's
neutral frame" is the joint's local rotation itself. With ``d`` the unit direction of the left upper arm
(shoulder to elbow) in the reference pose and ``up = +Y``:

- ``l_clavicle``: ``R(-Y, protraction) R(+Z, elevation)``;
- ``l_shoulder``: ``R(-Y, flexion) R(d x up, abduction) R(d, rotation)``;
- ``l_elbow``, ``l_forearm``, ``l_wrist`` (single-axis joints): ``elbow_bend``, ``elbow_twist`` and
  ``wrist_flexion`` about the solved axes, signed so that a positive angle turns about the vocabulary's
  direction (``-Y``, ``-d`` and ``d x palm`` ~ ``-Z``): a solved axis may come out either way round;
- ``waist`` and ``abdomen``: half of ``R(+Y, twist/2) R(-Z, lateral/2) R(+X, flexion/2)`` each: the paper's
  two torso joints share the bend the virtual subject spreads over four spine bones;
- the right side: ``M R M`` with ``M = diag(-1, 1, 1)`` for ball joints and the same angle for single-axis
  joints (the skeleton template mirrors their axes so that the same angle is the mirrored motion).

Pure numpy; joints are addressed by the names of ``assets_templates/upper_body/skeleton.toml``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from pipeline.core.kinematics import Kinematics, Poses, frames
from pipeline.core.rotations import matrix_to_quat, quat_from_axis_angle, quat_to_matrix
from pipeline.specs.poses import validated_pose

Array = NDArray[np.float64]

MIRROR = np.diag([-1.0, 1.0, 1.0])
UP = np.array([0.0, 1.0, 0.0])
AXIS_DIRECTION = {"l_elbow": "-up", "l_forearm": "-d", "l_wrist": "-z"}
"""The vocabulary's direction each single-axis joint's positive angle turns about (module docstring)."""
AXIS_PARAMETER = {"elbow": "elbow_bend", "forearm": "elbow_twist", "wrist": "wrist_flexion"}


def _rot(axis: Array, degrees: float) -> Array:
    return quat_to_matrix(quat_from_axis_angle(axis / np.linalg.norm(axis), np.radians(degrees)))


def _side(pose: Mapping[str, float], s: str, d: Array) -> dict[str, Array]:
    """Left-frame local rotations (3, 3) of one side's ball joints."""
    def a(name: str) -> float:
        return pose[f"{s}_{name}"]

    abduction_axis = np.cross(d, UP)
    return {
        "clavicle": _rot(-UP, a("clavicle_protraction")) @ _rot(np.array([0.0, 0.0, 1.0]), a("clavicle_elevation")),
        "shoulder": _rot(-UP, a("shoulder_flexion")) @ _rot(abduction_axis, a("shoulder_abduction"))
        @ _rot(d, a("shoulder_rotation")),
    }


def skeleton_poses(poses: Sequence[Mapping[str, float]], joint_names: Sequence[str], parents: Sequence[int],
                   kinematics: Kinematics, base_translation: Array) -> Poses:
    """The solved skeleton's poses ``(S,)`` for named poses in Table-1 degrees (module docstring).

    ``joint_names (J,)``, ``parents (J,)`` (-1 at the root): the skeleton; ``kinematics``: its solved bone
    translations and axes (parent frames, metres); ``base_translation (3,)``: where the base stands (the
    reference scan's, metres). Raises :class:`~pipeline.errors.InputError` for an unknown parameter.
    """
    names = list(joint_names)
    index = {n: j for j, n in enumerate(names)}
    parents_ = np.asarray(parents, dtype=np.int64)
    reference = frames(parents_, kinematics, Poses(np.asarray(base_translation, float)[None],
                                                   np.tile([1.0, 0.0, 0.0, 0.0], (1, len(names), 1)),
                                                   np.zeros((1, len(names)))))[0]
    d = reference[index["l_elbow"], :3, 3] - reference[index["l_shoulder"], :3, 3]
    d /= np.linalg.norm(d)
    direction = {"-up": -UP, "-d": -d, "-z": np.array([0.0, 0.0, -1.0])}
    count = len(poses)
    rotations = np.tile([1.0, 0.0, 0.0, 0.0], (count, len(names), 1))
    angles = np.zeros((count, len(names)))
    for i, raw in enumerate(poses):
        pose = validated_pose(raw)
        for s in ("l", "r"):
            for joint, r in _side(pose, s, d).items():
                rotations[i, index[f"{s}_{joint}"]] = matrix_to_quat(r if s == "l" else MIRROR @ r @ MIRROR)
            for joint, parameter in AXIS_PARAMETER.items():
                j = index[f"{s}_{joint}"]
                left_axis = kinematics.axes[index[f"l_{joint}"]]
                sign = 1.0 if left_axis @ direction[AXIS_DIRECTION[f"l_{joint}"]] >= 0 else -1.0
                angles[i, j] = sign * np.radians(pose[f"{s}_{parameter}"])
                rotations[i, j] = quat_from_axis_angle(kinematics.axes[j] / np.linalg.norm(kinematics.axes[j]),
                                                       angles[i, j])
        half = (_rot(UP, 0.5 * pose["torso_twist"]) @ _rot(np.array([0.0, 0.0, -1.0]),
                                                           0.5 * pose["torso_lateral_flexion"])
                @ _rot(np.array([1.0, 0.0, 0.0]), 0.5 * pose["torso_flexion"]))
        for joint in ("waist", "abdomen"):
            rotations[i, index[joint]] = matrix_to_quat(half)
    rotations[rotations[..., 0] < 0] *= -1.0  # canonical, w >= 0, as Poses promises
    return Poses(np.tile(np.asarray(base_translation, dtype=np.float64), (count, 1)), rotations, angles)
