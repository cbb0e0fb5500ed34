"""Named poses (Table-1 degrees) on the solved skeleton: directions, mirroring, axis signs."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.kinematics import Kinematics, frames
from pipeline.core.namedpose import skeleton_poses
from pipeline.errors import InputError
from pipeline.specs.skeleton import load_skeleton
from pipeline.synth.posing import mirrored_pose

SPEC = load_skeleton()
NAMES = list(SPEC.names)
PARENTS = [-1 if j.parent is None else NAMES.index(j.parent) for j in SPEC.joints]
KIN = Kinematics(np.array([j.translation for j in SPEC.joints]),
                 np.array([j.axis if j.axis else (0.0, 0.0, 0.0) for j in SPEC.joints]))
BASE = np.array([0.0, 1.0, 0.0])


def _frames(pose: dict[str, float], kinematics: Kinematics = KIN) -> np.ndarray:
    return frames(np.array(PARENTS), kinematics, skeleton_poses([pose], NAMES, PARENTS, kinematics, BASE))[0]


def _at(f: np.ndarray, joint: str) -> np.ndarray:
    return f[NAMES.index(joint), :3, 3]


def _direction(f: np.ndarray, a: str, b: str) -> np.ndarray:
    v = _at(f, b) - _at(f, a)
    return v / np.linalg.norm(v)


def test_zero_pose_is_the_reference_with_world_aligned_frames() -> None:
    f = _frames({})
    np.testing.assert_allclose(f[:, :3, :3], np.broadcast_to(np.eye(3), f[:, :3, :3].shape), atol=1e-15)
    np.testing.assert_allclose(_at(f, "base"), BASE)


@pytest.mark.parametrize(("pose", "joint_a", "joint_b", "expected"), [
    ({"l_shoulder_flexion": 90}, "l_shoulder", "l_elbow", (0, 0, 1)),       # the arm swings forward
    ({"l_shoulder_abduction": 90}, "l_shoulder", "l_elbow", (0, 1, 0)),     # the arm rises
    ({"l_shoulder_abduction": -90}, "l_shoulder", "l_elbow", (0, -1, 0)),   # the arm drops to the side
    ({"l_elbow_bend": 90}, "l_elbow", "l_wrist", (0, 0, 1)),                # the forearm folds forward
    ({"r_shoulder_flexion": 90}, "r_shoulder", "r_elbow", (0, 0, 1)),       # mirrored: forward too
    ({"r_elbow_bend": 90}, "r_elbow", "r_wrist", (0, 0, 1)),
    ({"l_wrist_flexion": 90}, "l_wrist", "l_hand", (0, -1, 0)),             # toward the palm (down)
])
def test_angles_turn_the_way_the_vocabulary_says(pose: dict[str, float], joint_a: str, joint_b: str,
                                                  expected: tuple[float, float, float]) -> None:
    # The template's arm bones lie along +-X, so the directions are exact.
    np.testing.assert_allclose(_direction(_frames(pose), joint_a, joint_b), expected, atol=1e-12)


def test_torso_flexion_leans_the_chest_forward_over_both_torso_joints() -> None:
    f = _frames({"torso_flexion": 60})
    chest = _direction(f, "waist", "l_clavicle") - _direction(_frames({}), "waist", "l_clavicle")
    assert chest[2] > 0.5
    waist, abdomen = (np.degrees(np.arccos((np.trace(f[NAMES.index(n), :3, :3]) - 1) / 2)) for n in ("waist",
                                                                                                    "abdomen"))
    np.testing.assert_allclose((waist, abdomen), (30.0, 60.0), atol=1e-9)  # world angles: half, then all


def test_mirrored_pose_gives_the_mirror_image() -> None:
    pose = {"l_shoulder_flexion": 40, "l_shoulder_abduction": -20, "l_shoulder_rotation": 30, "l_elbow_bend": 70,
            "l_elbow_twist": 25, "l_wrist_flexion": -30, "l_clavicle_elevation": 12, "torso_twist": 15,
            "torso_lateral_flexion": 10, "torso_flexion": 20}
    f, g = _frames(pose), _frames(mirrored_pose(pose))
    flip = np.diag([-1.0, 1.0, 1.0])
    for j, name in enumerate(NAMES):
        other = NAMES.index({"l": "r", "r": "l"}.get(name[0], name[0]) + name[1:]) if name[:2] in ("l_", "r_") else j
        np.testing.assert_allclose(g[other, :3, 3] - BASE, flip @ (f[j, :3, 3] - BASE), atol=1e-12)


def test_a_solved_axis_pointing_the_other_way_gives_the_same_pose() -> None:
    axes = KIN.axes.copy()
    for joint in ("l_elbow", "l_forearm", "l_wrist", "r_elbow", "r_forearm", "r_wrist"):
        axes[NAMES.index(joint)] *= -1.0
    pose = {"l_elbow_bend": 80, "l_elbow_twist": 30, "l_wrist_flexion": 20, "r_elbow_bend": 45}
    np.testing.assert_allclose(_frames(pose, Kinematics(KIN.bone_translations, axes)), _frames(pose), atol=1e-12)


def test_unknown_parameter_is_an_input_error() -> None:
    with pytest.raises(InputError, match="l_knee_bend"):
        skeleton_poses([{"l_knee_bend": 10}], NAMES, PARENTS, KIN, BASE)
