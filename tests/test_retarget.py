"""Motion in: retargeting a BVH onto the skeleton, and marker trajectories solved to poses by IK.

The fixture below (quick, seed 0, the 10 scans of :data:`SCANS` + reference, through
ingest/markers/solve) with the virtual take ``reach_wave_twist`` (120 frames, a few per cent of
marker dropouts): IK with fixed kinematics, warm-started frame by frame, keeps the marker residual
within millimetres (the virtual skin slides over the bones, docs/results.md), the upper arm and
forearm within a few degrees of the true joint centres' directions, and each joint's world rotation
near the true Table-1 pose on the solved skeleton; the forearm twist is the weak spot (the subject's
twist is spread over two bones and the skin, so forearm markers turn about half as much). The BVH
through ``retarget_mocap.toml`` reproduces the true poses to 1e-6 on the template's kinematics (the
file's 6 decimals) and moves like the markers' IK on the solved one, whose axes are not the template's.
The bounds below leave room for the marker plan and the solve to change.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.kinematics import frames
from pipeline.core.namedpose import skeleton_poses
from pipeline.core.rotations import great_arc_distance, matrix_to_quat, quat_from_axis_angle, quat_to_matrix
from pipeline.errors import InputError
from pipeline.formats.arrays import read_npz
from pipeline.formats.bvh import Bvh, euler_angles, read_bvh
from pipeline.motion.retarget import (
    MOCAP_RETARGET,
    chain_angles,
    load_retarget,
    retarget,
    template_skeleton,
    to_source,
    twist_angle,
)
from pipeline.specs.poses import POSE_PARAMETERS
from pipeline.synth.motion import FRAME_COUNT, TAKE, mocap_hierarchy, take_poses

SCANS = ("arm_02", "arm_03", "arm_04", "arm_05", "arm_06", "arm_07", "arm_08", "shoulder_02", "shoulder_08",
         "torso_04")
"""Enough to pin every axis (fewer arm scans leave the forearm or wrist axis to a local minimum of the
solve): bends, twists with a straight and a bent elbow, both wrist flexions; shoulder, girdle, torso."""
ARM = ("waist", "abdomen", "l_clavicle", "l_shoulder", "l_elbow", "l_forearm", "l_wrist")
TARGET = template_skeleton()


def _natural(poses, target=TARGET):
    return skeleton_poses(poses, target.names, target.parents.tolist(), target.kinematics, target.base_translation)


def _frames(poses, target=TARGET):
    return frames(target.parents, target.kinematics, poses)


def _rotation_error_degrees(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (degrees) between the rotations of world frames ``a`` and ``b`` (..., 4, 4)."""
    rel = np.swapaxes(a[..., :3, :3], -1, -2) @ b[..., :3, :3]
    return np.degrees(2.0 * great_arc_distance(matrix_to_quat(rel), np.array([1.0, 0.0, 0.0, 0.0])))


def _random_poses(count: int, seed: int) -> list[dict[str, float]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        pose = {p: float(rng.uniform(-45.0, 45.0)) for p in POSE_PARAMETERS}
        for s in "lr":
            pose[f"{s}_elbow_bend"] = float(rng.uniform(0.0, 150.0))
            pose[f"{s}_elbow_twist"] = float(rng.uniform(-90.0, 150.0))
        out.append(pose)
    return out


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("motion") / "session"
    synthesize(root, "quick", seed=0, only=SCANS)
    return root


@pytest.fixture(scope="module")
def rig(session):
    from pipeline.builder import build
    from pipeline.motion.takes import load_rig

    asset = session.parent / "asset"
    build(session, asset, stages=("ingest", "markers", "solve"))
    return load_rig(asset / "rig" / "skeleton.usda")


@pytest.fixture(scope="module")
def trc_motion(session, rig):
    from pipeline.motion.takes import load_motion

    return load_motion(session / "motion" / f"{TAKE}.trc", rig)


def _truth(session: Path) -> dict[str, np.ndarray]:
    return read_npz(session / "truth" / "motion" / f"{TAKE}.npz")


# ----------------------------------------------------------------------------------------------
# Pure retargeting.

def test_random_poses_survive_to_source_and_back_on_both_sides():
    mapping = load_retarget()
    natural = _natural(_random_poses(60, 3))
    bvh = to_source(mapping, mocap_hierarchy(), TARGET, natural, 1 / 30)
    back = retarget(bvh, mapping, TARGET)
    np.testing.assert_allclose(_frames(back), _frames(natural), atol=1e-12)
    np.testing.assert_allclose(back.angles, natural.angles, atol=1e-12)
    np.testing.assert_allclose(back.base_translation, natural.base_translation, atol=1e-12)
    assert np.all(back.rotations[..., 0] >= 0)
    axes = TARGET.kinematics.axes
    for j in np.flatnonzero(np.array(TARGET.kinds) == "axis"):  # quaternions are the angle about the axis
        np.testing.assert_allclose(back.rotations[:, j], quat_from_axis_angle(axes[j], back.angles[:, j]), atol=1e-12)


def test_source_world_axes_and_rest_offsets_are_honoured():
    """The same take in a Z-up source world (every offset, rotation and rest turned) retargets the same."""
    mapping = load_retarget()
    natural = _natural(_random_poses(20, 4))
    bvh = to_source(mapping, mocap_hierarchy(), TARGET, natural, 1 / 30)
    c = quat_to_matrix(quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), -np.pi / 2))  # Z up -> Y up
    ct = c.T
    joints = tuple(dataclasses.replace(j, offset=tuple(ct @ np.array(j.offset)),
                                       end_site=None if j.end_site is None else tuple(ct @ np.array(j.end_site)))
                   for j in bvh.joints)
    motion = bvh.motion.copy()
    local = bvh.local_rotations()
    for j, joint in enumerate(joints):
        cols = list(bvh.columns(j))
        if joint.channels[0] == "Xposition":
            motion[:, cols[:3]] = bvh.motion[:, cols[:3]] @ c  # the root's offset is zero
        order = joint.rotation_order
        angles = euler_angles(order, ct @ local[:, j] @ c)
        for k, channel in enumerate(joint.channels):
            if channel.endswith("rotation"):
                motion[:, cols[k]] = angles[:, order.index(channel[0])]
    turned = Bvh(joints, bvh.frame_time, motion)
    zup = dataclasses.replace(mapping, world=c, neutral_position=ct @ mapping.neutral_position,
                              entries=tuple(dataclasses.replace(e, rest=ct @ e.rest @ c) for e in mapping.entries))
    back = retarget(turned, zup, TARGET)
    np.testing.assert_allclose(_frames(back), _frames(natural), atol=1e-9)
    assert not np.allclose(turned.world_frames(), bvh.world_frames())  # the source really is another world


def test_chain_angles_find_the_chain_rotation_for_skewed_axes():
    rng = np.random.default_rng(5)
    a1 = np.array([0.0, -1.0, 0.0])
    a2 = np.array([-np.sin(np.radians(70)), -np.cos(np.radians(70)), 0.0])  # 70 degrees apart, not 90
    theta = rng.uniform(-2.5, 2.5, (300, 2))
    rotation = (quat_to_matrix(quat_from_axis_angle(a1, theta[:, 0]))
                @ quat_to_matrix(quat_from_axis_angle(a2, theta[:, 1])))
    got = chain_angles(rotation, np.array([a1, a2]))
    np.testing.assert_allclose(np.remainder(got - theta + np.pi, 2 * np.pi) - np.pi, 0.0, atol=1e-12)
    # One axis: the twist, the nearest rotation about it.
    r = quat_to_matrix(quat_from_axis_angle(np.array([0.3, 0.4, 0.5]), 1.1))
    axis = np.array([0.0, 0.0, 1.0])
    best = twist_angle(r, axis)
    near = [great_arc_distance(matrix_to_quat(r), quat_from_axis_angle(axis, best + d)) for d in (-1e-3, 0, 1e-3)]
    assert near[1] < near[0] and near[1] < near[2]


def test_map_errors_name_the_map_line(tmp_path):
    text = MOCAP_RETARGET.read_text()
    bvh = Bvh(mocap_hierarchy(), 1 / 30, np.zeros((1, sum(len(j.channels) for j in mocap_hierarchy()))), "take.bvh")
    cases = [
        (text.replace('source = "LeftArm"', 'source = "LeftArmX"'), 'source = "LeftArmX"', "unknown source joint"),
        (text.replace('targets = ["l_shoulder"]', 'targets = ["l_shoulderX"]'), 'targets = ["l_shoulderX"]',
         "unknown target joint"),
        (text.replace('targets = ["l_elbow", "l_forearm"]', 'targets = ["l_forearm", "l_elbow"]'),
         'targets = ["l_forearm", "l_elbow"]', "parent-to-child chain"),
        (text.replace('targets = ["l_wrist"]', 'targets = ["l_wrist", "l_hand"]'), 'targets = ["l_wrist", "l_hand"]',
         "end joint"),
        (text.replace('targets = ["l_clavicle"]', 'targets = ["TMP"]')
         .replace('targets = ["l_shoulder"]', 'targets = ["l_clavicle"]')
         .replace('targets = ["TMP"]', 'targets = ["l_shoulder"]'),
         'source = "LeftShoulder"', "hangs from"),
    ]
    for k, (edited, marker, message) in enumerate(cases):
        path = tmp_path / f"map{k}.toml"
        path.write_text(edited)
        header = edited[:edited.index(marker)].count("[[joints]]")
        line = [i + 1 for i, row in enumerate(edited.splitlines()) if row.strip() == "[[joints]]"][header - 1]
        with pytest.raises(InputError) as err:
            retarget(bvh, load_retarget(path), TARGET)
        assert err.value.where == f"{path}:{line}", (k, str(err.value))
        assert message in err.value.what, (k, str(err.value))


def test_an_unknown_root_joint_names_the_root_table(tmp_path):
    text = MOCAP_RETARGET.read_text().replace('source = "Hips"', 'source = "Pelvis"', 1)
    path = tmp_path / "map.toml"
    path.write_text(text)
    line = text.splitlines().index("[root]") + 1
    bvh = Bvh(mocap_hierarchy(), 1 / 30, np.zeros((1, sum(len(j.channels) for j in mocap_hierarchy()))), "take.bvh")
    with pytest.raises(InputError) as err:
        retarget(bvh, load_retarget(path), TARGET)
    assert err.value.where == f"{path}:{line}" and "'Pelvis'" in err.value.what


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.replace("format = 1", "format = 2"), "expected format = 1"),
    (lambda t: t.replace("translation_scale = 0.01", "translation_scale = -1"), "positive number"),
    (lambda t: t.replace("source = \"Spine\"\n", "source = \"Spine\"\nsauce = 1\n"), "unknown key 'sauce'"),
    (lambda t: t.replace("degrees = 45 }", "degrees = \"45\" }", 1), "finite number"),
    (lambda t: t.replace('targets = ["waist"]', 'targets = ["base"]'), "driven twice"),
    (lambda t: t.replace('source = "Spine1"', 'source = "Spine"'), "mapped twice"),
    (lambda t: t.replace('targets = ["abdomen"]', 'targets = ["abdomen"]\nchannels = ["Wrotation"]'), "channels"),
    (lambda t: t.replace("[[joints]]", "[[joints]\n", 1), "not valid TOML"),
])
def test_map_file_errors(tmp_path, edit, message):
    path = tmp_path / "map.toml"
    path.write_text(edit(MOCAP_RETARGET.read_text()))
    with pytest.raises(InputError) as err:
        load_retarget(path)
    assert err.value.where.startswith(str(path)) and message in err.value.what, str(err.value)


def test_a_bvh_needs_a_map_and_unknown_suffixes_are_refused(tmp_path):
    from pipeline.motion.takes import load_motion

    (tmp_path / "take.bvh").write_text("HIERARCHY\n")
    with pytest.raises(InputError, match="needs a retarget map"):
        load_motion(tmp_path / "take.bvh", TARGET)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="unknown motion format"):
        load_motion(tmp_path / "take.fbx", TARGET)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------
# The virtual session's take.

def test_the_take_is_smooth_inside_the_sampled_ranges():
    from pipeline.synth.poseplan import parameter_ranges

    poses = np.array([[p[k] for k in POSE_PARAMETERS] for p in take_poses()])
    assert poses.shape == (FRAME_COUNT, len(POSE_PARAMETERS))
    assert np.abs(np.diff(poses, axis=0)).max() < 6.0  # degrees per frame at 30 fps
    ranges = {k: v for table in parameter_ranges("quick").values() for k, v in table.items()}
    for k, name in enumerate(POSE_PARAMETERS):
        lo, hi = ranges.get(name, (0.0, 0.0))
        assert lo - 1e-9 <= poses[:, k].min() and poses[:, k].max() <= hi + 1e-9, name


def test_session_writes_the_take(session):
    truth = _truth(session)
    assert (session / "motion" / f"{TAKE}.bvh").is_file() and (session / "motion" / f"{TAKE}.trc").is_file()
    assert truth["poses"].shape == (FRAME_COUNT, len(POSE_PARAMETERS))
    np.testing.assert_array_equal(truth["surface_frames"], [1, 31, 61, 91])
    assert truth["surfaces"].shape[0] == 4 and truth["surfaces"].dtype == np.float32
    index = json.loads((session / "truth" / "truth.json").read_text())
    assert truth["markers"].shape == (FRAME_COUNT, len(index["mocap_marker_labels"]), 3)
    assert 0.01 < truth["marker_missing"].mean() < 0.1


def test_synth_bvh_retargets_to_the_true_poses(session):
    truth = _truth(session)
    bvh = read_bvh(session / "motion" / f"{TAKE}.bvh")
    assert bvh.frame_count == FRAME_COUNT and bvh.frame_rate == pytest.approx(30.0, abs=1e-9)
    poses = retarget(bvh, load_retarget(), TARGET)
    expected = _natural([dict(zip(POSE_PARAMETERS, row, strict=True)) for row in truth["poses"]])
    np.testing.assert_allclose(_frames(poses), _frames(expected), atol=1e-6)
    np.testing.assert_allclose(poses.angles, expected.angles, atol=1e-6)


def test_trc_solved_by_ik_recovers_the_true_poses(session, rig, trc_motion):
    truth = _truth(session)
    motion = trc_motion
    assert motion.kind == "trc" and len(motion) == FRAME_COUNT and motion.frame_rate == 30.0
    np.testing.assert_array_equal(motion.frames, np.arange(1, FRAME_COUNT + 1))
    assert np.nanmean(motion.residual) < 0.009 and np.nanmax(motion.residual) < 0.012

    got = frames(rig.parents, rig.kinematics, motion.poses)
    true_poses = [dict(zip(POSE_PARAMETERS, row, strict=True)) for row in truth["poses"]]
    expected = frames(rig.parents, rig.kinematics, _natural(true_poses, rig))
    error = {j: _rotation_error_degrees(got[:, rig.index(j)], expected[:, rig.index(j)]) for j in ARM}
    for joint, (mean, worst) in {"waist": (2.5, 5.0), "abdomen": (3.0, 5.0), "l_shoulder": (3.5, 6.0),
                                 "l_elbow": (3.5, 6.0), "l_clavicle": (12.0, 17.0)}.items():
        assert error[joint].mean() < mean and error[joint].max() < worst, (joint, error[joint].mean(),
                                                                           error[joint].max())
    true_angles = _natural(true_poses, rig).angles
    angle = {j: np.degrees(np.abs(motion.poses.angles[:, rig.index(j)] - true_angles[:, rig.index(j)]))
             for j in ("l_elbow", "l_forearm", "l_wrist")}
    assert angle["l_elbow"].mean() < 3.0 and angle["l_elbow"].max() < 6.0, angle["l_elbow"]
    assert angle["l_wrist"].mean() < 15.0 and angle["l_forearm"].mean() < 25.0  # the skin's weak spots

    # Model-free: the segments point where the true joint centres say.
    names = json.loads((session / "truth" / "truth.json").read_text())["joint_names"]
    centre = {n: truth["joint_centres"][:, i] for i, n in enumerate(names)}
    for a, b, ta, tb in (("l_shoulder", "l_elbow", "upperarm01.L", "lowerarm01.L"),
                         ("l_elbow", "l_wrist", "lowerarm01.L", "wrist.L")):
        mine = got[:, rig.index(b), :3, 3] - got[:, rig.index(a), :3, 3]
        real = centre[tb] - centre[ta]
        cos = np.sum(mine * real, axis=1) / np.linalg.norm(mine, axis=1) / np.linalg.norm(real, axis=1)
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 5.0, (a, b)

    # Warm-started: no frame jumps (the true motion moves at most ~6 degrees per frame).
    step = _rotation_error_degrees(got[1:], got[:-1])
    assert step[:, [rig.index(j) for j in ARM]].max() < 12.0


def test_bvh_on_the_solved_rig_moves_like_the_markers(session, rig, trc_motion):
    from pipeline.motion.takes import load_motion

    bvh = load_motion(session / "motion" / f"{TAKE}.bvh", rig, MOCAP_RETARGET)
    trc = trc_motion
    assert bvh.kind == "bvh" and np.array_equal(bvh.frames, trc.frames) and bvh.frame_rate == pytest.approx(30.0)
    a = frames(rig.parents, rig.kinematics, bvh.poses)
    b = frames(rig.parents, rig.kinematics, trc.poses)
    for joint in ("waist", "abdomen", "l_shoulder", "l_elbow"):
        assert _rotation_error_degrees(a[:, rig.index(joint)], b[:, rig.index(joint)]).mean() < 8.0, joint
