"""The kinematic model: analytic Jacobian against finite differences, natural form, mirrors."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.core import kinematics as kin
from pipeline.core.rotations import matrix_to_quat, quat_from_axis_angle, quat_to_matrix
from pipeline.specs.skeleton import load_skeleton

H = 1e-6  # central differences: truncation ~h^2, rounding ~1e-16/h, both far below 1e-6 relative


@pytest.fixture(scope="module")
def spec():
    return load_skeleton()


def _random_params(model: kin.KinematicModel, rng: np.random.Generator, scans: int, markers: int) -> kin.Params:
    """Parameters far from the identity: random charts, rotation vectors up to ~2 rad, any axes."""
    chart = kin.so3_exp(rng.normal(size=(scans, model.joint_count, 3)))
    pose = rng.normal(size=(scans, model.pose_size))
    glob = rng.uniform(-0.3, 0.3, size=model.global_size)
    for j in np.flatnonzero(model.axis_offset >= 0):
        glob[model.axis_offset[j]:model.axis_offset[j] + 2] = rng.uniform(-1.2, 1.2, size=2)
    return kin.Params(pose, glob, rng.normal(scale=0.1, size=(markers, 3)), chart)


def _relative_error(numeric: np.ndarray, analytic: np.ndarray) -> float:
    return float(np.abs(numeric - analytic).max() / max(np.abs(numeric).max(), 1e-2))


def test_jacobian_matches_finite_differences_for_every_dof_kind(spec):
    model = kin.kinematic_model(spec)
    rng = np.random.default_rng(7)
    scans, markers = 2, 2 * model.joint_count
    marker_joint = np.tile(np.arange(model.joint_count), 2)  # every joint carries markers, both sides
    params = _random_params(model, rng, scans, markers)
    jac = kin.marker_jacobian(model, params, marker_joint)
    np.testing.assert_allclose(jac.positions, kin.marker_positions(model, params, marker_joint), atol=1e-15)

    def positions(pose=params.pose, glob=params.glob, local=params.local):
        return kin.marker_positions(model, kin.Params(pose, glob, local, params.chart), marker_joint)

    worst: dict[str, float] = {}
    for k, label in enumerate(model.pose_labels):
        step = np.zeros_like(params.pose)
        step[:, k] = H
        numeric = (positions(pose=params.pose + step) - positions(pose=params.pose - step)) / (2 * H)
        kind = "base translation" if k < 3 else label.split(".", 1)[1].split(".")[0]
        kind = {"rotation": "base rotation" if label.startswith("base.") else "quaternion"}.get(kind, kind)
        worst[kind] = max(worst.get(kind, 0.0), _relative_error(numeric, jac.d_pose[..., k]))
    for k, label in enumerate(model.global_labels):
        step = np.zeros_like(params.glob)
        step[k] = H
        numeric = (positions(glob=params.glob + step) - positions(glob=params.glob - step)) / (2 * H)
        kind = "bone translation" if ".translation." in label else "axis direction"
        worst[kind] = max(worst.get(kind, 0.0), _relative_error(numeric, jac.d_global[..., k]))
    for m in range(markers):
        for c in range(3):
            step = np.zeros_like(params.local)
            step[m, c] = H
            numeric = (positions(local=params.local + step) - positions(local=params.local - step)) / (2 * H)
            analytic = np.zeros_like(numeric)
            analytic[:, m] = jac.d_local[:, m, :, c]
            worst["local marker"] = max(worst.get("local marker", 0.0), _relative_error(numeric, analytic))
    assert set(worst) == {"base translation", "base rotation", "quaternion", "angle", "bone translation",
                          "axis direction", "local marker"}
    assert max(worst.values()) < 1e-6, worst
    # Block sparsity: a scan's markers do not depend on another scan's pose.
    step = np.zeros_like(params.pose)
    step[1] = 0.1
    np.testing.assert_array_equal(positions(pose=params.pose + step)[0], positions()[0])


def test_blended_marker_jacobian_matches_finite_differences(spec):
    """Skin-blended markers (dual-quaternion weights on the joint's parent and children): every block, the
    weights' own derivatives too; all weights 0 is the rigid marker, and weight 1 on one influence rides rigidly on
    that joint at the marker's rest point."""
    model = kin.kinematic_model(spec)
    rng = np.random.default_rng(11)
    scans, markers = 2, 2 * model.joint_count
    marker_joint = np.tile(np.arange(model.joint_count), 2)
    influence = kin.skin_influences(model, marker_joint)
    assert influence.shape == (markers, 3)  # the abdomen: the waist and both clavicles
    rigid = _random_params(model, rng, scans, markers)
    blend = rng.dirichlet(np.ones(influence.shape[1] + 1), size=markers)[:, 1:]
    params = replace(rigid, blend=blend)
    jac = kin.marker_jacobian(model, params, marker_joint)
    np.testing.assert_allclose(jac.positions, kin.marker_positions(model, params, marker_joint), atol=1e-15)

    def positions(**change):
        return kin.marker_positions(model, replace(params, **change), marker_joint)

    worst = 0.0
    for k in range(model.pose_size):
        step = np.zeros_like(params.pose)
        step[:, k] = H
        numeric = (positions(pose=params.pose + step) - positions(pose=params.pose - step)) / (2 * H)
        worst = max(worst, _relative_error(numeric, jac.d_pose[..., k]))
    for k in range(model.global_size):
        step = np.zeros_like(params.glob)
        step[k] = H
        numeric = (positions(glob=params.glob + step) - positions(glob=params.glob - step)) / (2 * H)
        worst = max(worst, _relative_error(numeric, jac.d_global[..., k]))
    for c in range(3):
        step = np.zeros_like(params.local)
        step[:, c] = H  # each marker's position depends on its own local position only
        numeric = (positions(local=params.local + step) - positions(local=params.local - step)) / (2 * H)
        worst = max(worst, _relative_error(numeric, jac.d_local[..., c]))
    for c in range(influence.shape[1]):
        step = np.zeros_like(blend)
        step[:, c] = H
        numeric = (positions(blend=blend + step) - positions(blend=blend - step)) / (2 * H)
        worst = max(worst, _relative_error(numeric, jac.d_blend[..., c]))
    assert worst < 1e-6, worst
    # A solve that holds the kinematics skips the global block; everything else is the same.
    held = kin.marker_jacobian(model, params, marker_joint, with_global=False)
    for block in ("positions", "d_pose", "d_local", "d_blend"):
        np.testing.assert_array_equal(getattr(held, block), getattr(jac, block))
    assert not held.d_global.any()
    np.testing.assert_allclose(positions(blend=np.zeros_like(blend)), kin.marker_positions(model, rigid, marker_joint),
                               atol=1e-12)
    # Weight 1 on the parent: the marker rides on its parent, at its local position plus its joint's bone translation.
    parent = influence[:, 0]
    on_parent = params.local + np.where(model.parents[marker_joint, None] >= 0,
                                        kin.bone_translations(model, params.glob)[marker_joint], 0.0)
    first = np.zeros_like(blend)
    first[:, 0] = 1.0
    np.testing.assert_allclose(positions(blend=first),
                               kin.marker_positions(model, replace(rigid, local=on_parent), parent), atol=1e-12)


def test_gauge_residual_jacobian(spec):
    model = kin.kinematic_model(spec)
    glob = _random_params(model, np.random.default_rng(3), 1, 1).glob
    r, d = kin.gauge_residuals(model, glob)
    assert r.shape == (3,)  # elbow bend, forearm twist, wrist: one per mirror pair
    numeric = np.zeros_like(d)
    for k in range(model.global_size):
        step = np.zeros_like(glob)
        step[k] = H
        plus, minus = kin.gauge_residuals(model, glob + step)[0], kin.gauge_residuals(model, glob - step)[0]
        numeric[:, k] = (plus - minus) / (2 * H)
    assert _relative_error(numeric, d) < 1e-6


def test_gauge_is_a_symmetry_of_the_markers(spec):
    """Sliding an axis joint along its axis (compensated below) moves no marker; the residual sees it."""
    model = kin.kinematic_model(spec)
    params = _random_params(model, np.random.default_rng(4), 3, 10)
    marker_joint = np.array([model.index(n) for n in ["l_wrist", "l_forearm", "l_hand"] * 3 + ["l_elbow"]])
    kinematics = kin.kinematics_of(model, params.glob)
    j, child = model.index("l_forearm"), model.index("l_wrist")
    t = kinematics.bone_translations.copy()
    t[j] += 0.05 * kinematics.axes[j]
    t[child] -= 0.05 * kinematics.axes[j]
    on_forearm = marker_joint == j
    local = params.local.copy()
    local[on_forearm] -= 0.05 * kinematics.axes[j]
    moved = kin.global_vector(model, kin.Kinematics(t, kinematics.axes))
    before = kin.marker_positions(model, params, marker_joint)
    after = kin.marker_positions(model, kin.Params(params.pose, moved, local, params.chart), marker_joint)
    np.testing.assert_allclose(after, before, atol=1e-12)
    assert np.abs(kin.gauge_residuals(model, moved)[0] - kin.gauge_residuals(model, params.glob)[0]).max() > 1e-3


def test_natural_form_round_trip_and_frames(spec):
    model = kin.kinematic_model(spec)
    params = _random_params(model, np.random.default_rng(5), 4, 6)
    kinematics, poses = kin.kinematics_of(model, params.glob), kin.poses_of(model, params)
    assert np.all(poses.rotations[..., 0] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(poses.rotations, axis=-1), 1.0, atol=1e-14)
    assert np.all(np.abs(poses.angles) <= np.pi)
    # Axis joints: the quaternion is the rotation by the angle about the axis.
    for j in np.flatnonzero(model.rot_size == 1):
        expected = quat_from_axis_angle(kinematics.axes[j], poses.angles[:, j])
        np.testing.assert_allclose(quat_to_matrix(poses.rotations[:, j]), quat_to_matrix(expected), atol=1e-12)
    rot, origin = kin.joint_frames(model, params)
    frames = kin.frames(model.parents, kinematics, poses)
    np.testing.assert_allclose(frames[..., :3, :3], rot, atol=1e-12)
    np.testing.assert_allclose(frames[..., :3, 3], origin, atol=1e-12)
    again = kin.params_of(model, kinematics, poses, params.local)
    rot2, origin2 = kin.joint_frames(model, again)
    np.testing.assert_allclose(rot2, rot, atol=1e-12)
    np.testing.assert_allclose(origin2, origin, atol=1e-12)


def test_mirrored_joints_move_as_mirror_images(spec):
    """Same angles left and right (M R M for ball joints) put the right arm at the mirror image."""
    model = kin.kinematic_model(spec)
    rng = np.random.default_rng(6)
    glob = _random_params(model, rng, 1, 1).glob
    for name in ("abdomen",):  # the spine stays in the sagittal plane
        glob[model.trans_offset[model.index(name)]] = 0.0
    kinematics = kin.kinematics_of(model, glob)
    names = model.names
    m = kin.MIRROR
    rotations = np.tile([1.0, 0.0, 0.0, 0.0], (1, model.joint_count, 1))
    angles = np.zeros((1, model.joint_count))
    for j, name in enumerate(names):
        if not name.startswith("l_"):
            continue
        r = names.index("r_" + name[2:])
        if model.kinds[j] == "quaternion":
            rotations[0, j] = quat_from_axis_angle(rng.normal(size=3), rng.uniform(-1, 1))
            rotations[0, r] = matrix_to_quat(m @ quat_to_matrix(rotations[0, j]) @ m)
        elif model.kinds[j] == "axis":
            angles[0, j] = angles[0, r] = rng.uniform(-2, 2)
            rotations[0, j] = quat_from_axis_angle(kinematics.axes[j], angles[0, j])
            rotations[0, r] = quat_from_axis_angle(kinematics.axes[r], angles[0, r])
    frames = kin.frames(model.parents, kinematics, kin.Poses(np.zeros((1, 3)), rotations, angles))
    for j, name in enumerate(names):
        if name.startswith("l_"):
            r = names.index("r_" + name[2:])
            np.testing.assert_allclose(frames[0, r, :3, 3], m @ frames[0, j, :3, 3], atol=1e-12)
            np.testing.assert_allclose(frames[0, r, :3, :3], m @ frames[0, j, :3, :3] @ m, atol=1e-12)
