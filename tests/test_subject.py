"""The virtual subject (MakeHuman hm08), its posing, and the rotation and skinning kernels."""

from __future__ import annotations

import hashlib
import importlib.util
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial.transform import Rotation, Slerp

from pipeline.core import rotations as rot
from pipeline.core.skinning import dual_quaternion, linear_blend
from pipeline.errors import InputError
from pipeline.specs.poses import POSE_PARAMETERS
from pipeline.synth import posing
from pipeline.synth.subject import (
    ASSET,
    REGIONS,
    body_height,
    dominant_bones,
    load_subject,
    parse_morph,
    region_vertices,
)

FLIP = np.array([-1.0, 1.0, 1.0])
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def subject():
    return load_subject()


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def _volume(s) -> float:
    tri = s.rest_points[s.triangles]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


# --- the converted asset -------------------------------------------------------------------------


def test_body_mesh_is_closed_and_outward(subject):
    faces = subject.faces
    assert subject.rest_points.shape == (13380, 3) and faces.shape == (13378, 4)
    directed = np.stack([faces, np.roll(faces, -1, axis=1)], axis=-1).reshape(-1, 2)
    undirected = Counter(map(tuple, np.sort(directed, axis=1).tolist()))
    assert set(undirected.values()) == {2}  # every edge shared by exactly two faces
    assert len(set(map(tuple, directed.tolist()))) == len(directed)  # consistently oriented
    assert len(undirected) == 26756 and 13380 - 26756 + 13378 == 2  # a sphere
    assert 0.04 < _volume(subject) < 0.08  # m^3, positive: outward normals
    assert np.array_equal(subject.triangles[0::2], faces[:, [0, 1, 2]])
    assert np.array_equal(subject.triangles[1::2], faces[:, [0, 2, 3]])


def test_mirror_map_and_symmetry(subject):
    m = subject.mirror
    assert np.array_equal(m[m], np.arange(len(m)))
    assert np.abs(subject.rest_points[m] - subject.rest_points * FLIP).max() < 1e-9
    b = subject.bone_mirror
    assert np.array_equal(b[b], np.arange(len(b)))
    assert np.abs(subject.bone_heads[b] - subject.bone_heads * FLIP).max() < 1e-12
    assert np.abs(subject.bone_tails[b] - subject.bone_tails * FLIP).max() < 1e-12


def test_skeleton_and_weights(subject):
    parents = subject.bone_parents
    assert len(subject.bone_names) == 163 and parents[0] == -1 and np.all(parents[1:] < np.arange(1, 163))
    w = subject.weights
    assert sp.issparse(w) and w.shape == (13380, 163) and w.data.min() > 0
    assert np.abs(np.asarray(w.sum(axis=1)).ravel() - 1.0).max() < 1e-12
    heads = {n: subject.bone_heads[subject.bone_index(n)] for n in ("upperarm01.L", "lowerarm01.L", "wrist.L")}
    assert 0.20 < np.linalg.norm(heads["lowerarm01.L"] - heads["upperarm01.L"]) < 0.30  # upper arm, m
    assert 0.20 < np.linalg.norm(heads["wrist.L"] - heads["lowerarm01.L"]) < 0.30  # forearm, m


def test_height_and_regions(subject):
    assert 1.5 < body_height(subject) < 1.9
    dom = dominant_bones(subject)
    seen = np.zeros(len(dom), dtype=bool)
    for name in REGIONS:
        ids = region_vertices(subject, name)
        assert len(ids) > 10 and np.all(np.diff(ids) > 0)
        if not name.endswith("_arm"):
            seen[ids] = True
        if name.startswith("l_"):
            assert np.array_equal(np.sort(subject.mirror[ids]), region_vertices(subject, "r_" + name[2:]))
    hand = region_vertices(subject, "l_hand")
    assert subject.rest_points[hand, 0].min() > 0.3  # the left hand is at +X
    assert seen.sum() > 0.95 * len(dom)
    with pytest.raises(InputError, match=r"region\.elbow"):
        region_vertices(subject, "elbow")


def test_morphs_change_shape_keep_symmetry_and_validate(subject):
    assert load_subject({"muscle": 0.8}) is load_subject({"muscle": 0.8, "gender": 0.5})
    assert load_subject() is subject and dict(subject.morph) == dict.fromkeys(subject.morph, 0.5)
    heights = {}
    for morph in ({"gender": 0.0}, {"gender": 1.0}, {"muscle": 1.0, "weight": 1.0}, {"muscle": 0.0, "weight": 0.0},
                  {"height": 0.0}, {"height": 1.0}):
        s = load_subject(morph)
        p = s.rest_points
        assert np.abs(p - subject.rest_points).max() > 0.02, morph
        assert np.abs(p[s.mirror] - p * FLIP).max() < 1e-9, morph
        assert np.abs(s.bone_heads[s.bone_mirror] - s.bone_heads * FLIP).max() < 1e-12, morph
        heights[tuple(morph.items())] = body_height(s)
    assert heights[(("gender", 1.0),)] > heights[(("gender", 0.0),)] + 0.1
    assert heights[(("height", 0.0),)] < 1.4 and heights[(("height", 1.0),)] > 2.2
    assert _volume(load_subject({"weight": 1.0})) > 1.08 * _volume(subject)
    assert _volume(load_subject({"weight": 0.0})) < 0.95 * _volume(subject)
    with pytest.raises(InputError, match=r"morph\.age"):
        load_subject({"age": 0.3})
    with pytest.raises(InputError, match=r"morph\.muscle"):
        load_subject({"muscle": 1.2})
    assert parse_morph(" muscle=0.8, weight=0.3 ") == {"gender": 0.5, "muscle": 0.8, "weight": 0.3, "height": 0.5}
    assert parse_morph("") == dict.fromkeys(("gender", "muscle", "weight", "height"), 0.5)
    for bad, where in (("muscle", "morph"), ("muscle=abc", "morph.muscle"), ("muscle=0.2,muscle=0.3", "morph.muscle"),
                       ("girth=0.1", "morph.girth"), ("weight=-0.1", "morph.weight")):
        with pytest.raises(InputError) as err:
            parse_morph(bad)
        assert err.value.where == where


def test_asset_readme_matches_the_committed_file():
    readme = (ASSET.parent / "README.md").read_text()
    digest = hashlib.sha256(ASSET.read_bytes()).hexdigest()
    assert f"`{ASSET.name}` sha256 `{digest}`" in readme
    assert ASSET.stat().st_size < 6e6
    assert "CC0 1.0" in readme and re.search(r"`3dobjs/base\.obj` \| `[0-9a-f]{64}`", readme)


def test_converter_writes_deterministic_npz(tmp_path):
    spec = importlib.util.spec_from_file_location("convert_makehuman", REPO / "tools" / "convert_makehuman.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    arrays = {"b": np.arange(5, dtype=np.int16), "a": np.array(["x", "yz"]), "s": np.array(3.5)}
    module.write_npz(tmp_path / "one.npz", arrays)
    module.write_npz(tmp_path / "two.npz", dict(reversed(arrays.items())))
    assert (tmp_path / "one.npz").read_bytes() == (tmp_path / "two.npz").read_bytes()
    with np.load(tmp_path / "one.npz", allow_pickle=False) as z:
        assert z["s"].shape == () and z["a"].tolist() == ["x", "yz"]
    assert module._fixed("-0.3492", 4) == -3492 and module._fixed(".904", 3) == 904


# --- rotations ------------------------------------------------------------------------------------


def _random_rotations(n: int, seed: int = 0) -> Rotation:
    return Rotation.random(n, random_state=seed)


def test_quaternions_round_trip_against_scipy():
    r = _random_rotations(64)
    q = r.as_quat(scalar_first=True)
    q = np.where(q[:, :1] < 0, -q, q)
    rotvec = r.as_rotvec()
    angle = np.linalg.norm(rotvec, axis=1)
    assert np.allclose(rot.quat_from_axis_angle(rotvec, angle), q, atol=1e-12)
    assert np.allclose(rot.quat_to_matrix(q), r.as_matrix(), atol=1e-12)
    assert np.allclose(rot.matrix_to_quat(r.as_matrix()), q, atol=1e-12)
    half_turns = Rotation.from_rotvec(np.pi * np.eye(3))  # Shepperd's worst cases
    assert np.allclose(rot.quat_to_matrix(rot.matrix_to_quat(half_turns.as_matrix())), half_turns.as_matrix())
    r2 = _random_rotations(64, seed=1)
    q2 = r2.as_quat(scalar_first=True)
    product = rot.quat_multiply(q, q2)
    assert np.all(product[:, 0] >= 0)
    assert np.allclose(rot.quat_to_matrix(product), (r * r2).as_matrix(), atol=1e-12)
    v = np.random.default_rng(2).normal(size=(64, 3))
    assert np.allclose(rot.quat_rotate(q, v), r.apply(v), atol=1e-12)
    assert np.allclose(rot.quat_to_matrix(rot.quat_conjugate(q)), r.inv().as_matrix(), atol=1e-12)
    t = np.linspace(0, 1, 7)
    ours = rot.quat_slerp(q[0], q[1], t)
    theirs = Slerp([0, 1], Rotation.concatenate([r[0], r[1]]))(t)
    assert np.allclose(rot.quat_to_matrix(ours), theirs.as_matrix(), atol=1e-12)
    # Vectorised over leading dimensions, broadcasting.
    grid = q.reshape(4, 16, 4)
    assert rot.quat_to_matrix(grid).shape == (4, 16, 3, 3)
    assert rot.quat_multiply(grid, q[0]).shape == (4, 16, 4)
    assert rot.quat_from_axis_angle([0, 0, 1], np.zeros((2, 3))).shape == (2, 3, 4)


def test_great_arc_distance_is_sign_invariant_half_angle():
    r1, r2 = _random_rotations(50, 3), _random_rotations(50, 4)
    q1, q2 = r1.as_quat(scalar_first=True), r2.as_quat(scalar_first=True)
    d = rot.great_arc_distance(q1, q2)
    assert np.allclose(d, rot.great_arc_distance(q1, -q2)) and np.allclose(d, rot.great_arc_distance(-q1, q2))
    assert np.allclose(d, np.arccos(np.clip(np.abs(np.sum(q1 * q2, axis=1)), 0, 1)), atol=1e-7)
    assert np.allclose(d, (r1.inv() * r2).magnitude() / 2, atol=1e-12)
    assert np.all((d >= 0) & (d <= np.pi / 2 + 1e-15))
    tiny = rot.quat_from_axis_angle([1.0, 0, 0], 2e-9)
    assert np.isclose(rot.great_arc_distance([1.0, 0, 0, 0], tiny), 1e-9, rtol=1e-6)


# --- skinning -------------------------------------------------------------------------------------


def _cylinder(n_rings: int = 41, n_around: int = 24):
    """Unit-radius cylinder along x from 0 to 2, two bones (0: x < 1, 1: x > 1), weights blending
    linearly over 0.5 < x < 1.5."""
    x = np.linspace(0.0, 2.0, n_rings)
    a = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    xx, aa = np.meshgrid(x, a, indexing="ij")
    points = np.stack([xx.ravel(), np.cos(aa).ravel(), np.sin(aa).ravel()], axis=1)
    w1 = np.clip(points[:, 0] - 0.5, 0.0, 1.0)
    weights = sp.csr_array(np.stack([1.0 - w1, w1], axis=1))
    weights.eliminate_zeros()
    return points, weights


def _transform(r: Rotation, pivot: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = r.as_matrix()
    t[:3, 3] = pivot - r.apply(pivot)
    return t


def test_dqs_equals_lbs_for_rigid_weights():
    points = np.random.default_rng(5).normal(size=(300, 3))
    bones = np.arange(300) % 3
    weights = sp.csr_array((np.ones(300), (np.arange(300), bones)), shape=(300, 3))
    rs = _random_rotations(3, 6)
    transforms = np.stack([_transform(rs[i], np.array([i, 0.5, -1.0])) for i in range(3)])
    lbs = linear_blend(points, weights, transforms)
    q = rs.as_quat(scalar_first=True) * np.array([[1], [-1], [1]])  # sign must not matter
    dqs = dual_quaternion(points, weights, q, transforms[:, :3, 3])
    assert np.abs(dqs - lbs).max() < 1e-12
    expected = np.einsum("vij,vj->vi", transforms[bones, :3, :3], points) + transforms[bones, :3, 3]
    assert np.abs(lbs - expected).max() < 1e-12


def test_dqs_preserves_a_twisted_cylinder_better_than_lbs():
    points, weights = _cylinder()
    twist = Rotation.from_rotvec([np.radians(150), 0.0, 0.0])
    transforms = np.stack([np.eye(4), _transform(twist, np.zeros(3))])
    q = np.stack([[1.0, 0, 0, 0], twist.as_quat(scalar_first=True)])
    lbs = linear_blend(points, weights, transforms)
    dqs = dual_quaternion(points, weights, q, transforms[:, :3, 3])
    radius_lbs = np.linalg.norm(lbs[:, 1:], axis=1)
    radius_dqs = np.linalg.norm(dqs[:, 1:], axis=1)
    assert radius_lbs.min() < 0.3  # the candy-wrapper collapse
    assert np.abs(radius_dqs - 1.0).max() < 1e-9  # DQS twists about the axis: radii kept
    ring = np.arange(len(points)).reshape(41, 24)
    edges = np.stack([ring.ravel(), np.roll(ring, -1, axis=1).ravel()], axis=1)  # around each ring

    def length_error(p):
        rest = np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1)
        return np.abs(np.linalg.norm(p[edges[:, 0]] - p[edges[:, 1]], axis=1) - rest).max()

    assert length_error(dqs) < 0.5 * length_error(lbs)


def test_skinning_rejects_bad_shapes():
    points, weights = _cylinder()
    with pytest.raises(ValueError, match="transforms"):
        linear_blend(points, weights, np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match="weights"):
        dual_quaternion(points[:10], weights, np.array([[1.0, 0, 0, 0]] * 2), np.zeros((2, 3)))


# --- posing ---------------------------------------------------------------------------------------


def test_zero_pose_is_the_neutral_pose_arms_out(subject):
    neutral = posing.neutral_transforms(subject)
    assert np.array_equal(posing.bone_transforms(subject, {}), neutral)
    expected = dual_quaternion(subject.rest_points, subject.weights, rot.matrix_to_quat(neutral[:, :3, :3]),
                               neutral[:, :3, 3])
    zero = dict.fromkeys(POSE_PARAMETERS, 0.0)
    assert np.array_equal(posing.posed_points(subject, zero), expected)
    j = posing.joint_centres(subject, {})
    assert set(j) == set(posing.JOINT_CENTRES)
    for side in ("L", "R"):
        upper = j[f"lowerarm01.{side}"] - j[f"upperarm01.{side}"]
        fore = j[f"wrist.{side}"] - j[f"lowerarm01.{side}"]
        assert _angle(upper, upper * np.array([1, 0, 1])) < 15.0  # about horizontal
        assert _angle(upper, fore) < 5.0  # elbow straight
        assert abs(upper[0]) > 0.95 * np.linalg.norm(upper)  # out to the side
    assert np.allclose(j["spine05"], subject.bone_heads[subject.bone_index("spine05")])  # torso at rest
    with pytest.raises(InputError, match=r"pose\.l_knee"):
        posing.posed_points(subject, {"l_knee": 10})


def test_pose_parameter_signs(subject):
    j0 = posing.joint_centres(subject, {})

    def moved(pose, key):
        return posing.joint_centres(subject, pose)[key] - j0[key]

    assert moved({"l_clavicle_elevation": 15}, "upperarm01.L")[1] > 0.03
    assert moved({"l_clavicle_protraction": 15}, "upperarm01.L")[2] > 0.03
    assert moved({"l_shoulder_abduction": 30}, "lowerarm01.L")[1] > 0.1
    assert moved({"l_shoulder_abduction": -30}, "lowerarm01.L")[1] < -0.1
    assert moved({"l_shoulder_flexion": 30}, "lowerarm01.L")[2] > 0.1
    assert moved({"r_shoulder_flexion": 30}, "lowerarm01.R")[2] > 0.1
    assert moved({"l_elbow_bend": 90}, "wrist.L")[2] > 0.2
    bent = posing.joint_centres(subject, {"l_elbow_bend": 90})["wrist.L"]
    assert (posing.joint_centres(subject, {"l_elbow_bend": 90, "l_shoulder_rotation": 30})["wrist.L"] - bent)[1] < -0.1
    assert moved({"l_wrist_flexion": 30}, "hand_tip.L")[1] < -0.05  # toward the palm (down)
    assert moved({"torso_twist": 20}, "upperarm01.L")[2] < -0.04  # chest turns left
    assert moved({"torso_lateral_flexion": 20}, "head")[0] > 0.1
    assert moved({"torso_flexion": 20}, "head")[2] > 0.1
    # Supination turns the palm from down to forward.
    t = posing.bone_transforms(subject, {"l_elbow_twist": 90})
    w = subject.bone_index("wrist.L")
    palm_rest = np.linalg.inv(posing.neutral_transforms(subject)[w, :3, :3]) @ posing._rig(subject).palm
    assert (t[w, :3, :3] @ palm_rest)[2] > 0.9


def test_shoulder_moves_the_arm_rigidly_about_the_shoulder_centre(subject):
    j0 = posing.joint_centres(subject, {})
    centre = j0["upperarm01.L"]
    d = (j0["lowerarm01.L"] - centre) / np.linalg.norm(j0["lowerarm01.L"] - centre)
    flexion, abduction, rotation = 25.0, 35.0, 40.0
    expected = (Rotation.from_rotvec(np.radians(flexion) * np.array([0.0, -1.0, 0.0]))
                * Rotation.from_rotvec(np.radians(abduction) * np.cross(d, [0.0, 1.0, 0.0])
                                       / np.linalg.norm(np.cross(d, [0.0, 1.0, 0.0])))
                * Rotation.from_rotvec(np.radians(rotation) * d))
    pose = {"l_shoulder_flexion": flexion, "l_shoulder_abduction": abduction, "l_shoulder_rotation": rotation}
    j = posing.joint_centres(subject, pose)
    for key in ("lowerarm01.L", "wrist.L", "hand_tip.L"):
        assert np.abs(j[key] - (centre + expected.apply(j0[key] - centre))).max() < 1e-9, key
    assert np.abs(j["upperarm01.L"] - centre).max() < 1e-12
    assert np.abs(j["lowerarm01.R"] - j0["lowerarm01.R"]).max() == 0.0
    # Rotation alone leaves the elbow where it was (it is on the humerus axis).
    only = posing.joint_centres(subject, {"l_shoulder_rotation": 50})
    assert np.abs(only["lowerarm01.L"] - j0["lowerarm01.L"]).max() < 1e-12


def test_posing_is_mirror_symmetric(subject):
    rng = np.random.default_rng(7)
    pose = {k: float(rng.uniform(-40, 60)) for k in POSE_PARAMETERS}
    a = posing.posed_points(subject, pose)
    b = posing.posed_points(subject, posing.mirrored_pose(pose))
    assert np.abs(b - a[subject.mirror] * FLIP).max() < 1e-6
    ja, jb = posing.joint_centres(subject, pose), posing.joint_centres(subject, posing.mirrored_pose(pose))
    swap = {"L": "R", "R": "L"}
    for key, value in ja.items():
        twin = key[:-1] + swap[key[-1]] if key[-2:] in (".L", ".R") else key
        assert np.abs(jb[twin] - value * FLIP).max() < 1e-9


NEAR = {  # bones near each corrective's driving joint
    "biceps": {"upperarm01.L", "upperarm02.L", "lowerarm01.L", "lowerarm02.L"},
    "olecranon": {"upperarm02.L", "lowerarm01.L", "lowerarm02.L"},
    "forearm": {"upperarm02.L", "lowerarm01.L", "lowerarm02.L", "wrist.L"},
    "deltoid": {"clavicle.L", "shoulder01.L", "upperarm01.L", "upperarm02.L", "spine01", "spine02"},
    "pectoral": {"clavicle.L", "shoulder01.L", "upperarm01.L", "upperarm02.L", "spine01", "spine02", "breast.L"},
    "torso_lateral": {"spine05", "spine04", "spine03", "spine02", "spine01"},
    "torso_flexion": {"spine05", "spine04", "spine03", "spine02", "spine01"},
}
EXTREMES = {  # a pose at a Table 1 extreme driving each corrective, and the expected max offset (mm)
    "biceps": ({"l_elbow_bend": 130}, 12), "olecranon": ({"l_elbow_bend": 130}, 8),
    "forearm": ({"l_wrist_flexion": 30}, 8), "deltoid": ({"l_shoulder_abduction": 60}, 10),
    "pectoral": ({"l_shoulder_flexion": 60}, 10), "torso_lateral": ({"torso_lateral_flexion": 30}, 12),
    "torso_flexion": ({"torso_flexion": 30}, 12),
}


def test_correctives_zero_at_neutral_local_and_sized(subject):
    assert not posing.correctives(subject, {}).any()
    assert all(not c.any() for c in posing.corrective_components(subject, {}).values())
    dominant = np.array(subject.bone_names)[dominant_bones(subject)]
    for name, (pose, mm) in EXTREMES.items():
        comps = posing.corrective_components(subject, pose)
        key = name if name.startswith("torso") else f"l_{name}"
        field = comps[key]
        moved = np.linalg.norm(field, axis=1) > 0
        assert 20 < moved.sum() < 1000, name
        assert set(dominant[moved]) <= NEAR[name], (name, set(dominant[moved]) - NEAR[name])
        assert np.isclose(np.linalg.norm(field, axis=1).max() * 1e3, mm, rtol=1e-6), name
        assert np.allclose(sum(comps.values()), posing.correctives(subject, pose))
    extension = posing.corrective_components(subject, {"l_wrist_flexion": -45})["l_forearm"]
    assert np.isclose(np.linalg.norm(extension, axis=1).max(), 0.006)
    # Joints without a corrective leave the body alone.
    assert not posing.correctives(subject, {"l_shoulder_rotation": 40, "torso_twist": 30}).any()


def test_correctives_are_smooth_in_the_angles(subject):
    # Zero slope at neutral on both sides (C1): the offset grows like angle^2.
    for key in ("l_elbow_bend", "l_wrist_flexion", "l_shoulder_abduction", "r_shoulder_flexion",
                "torso_lateral_flexion", "torso_flexion"):
        small = [np.abs(posing.correctives(subject, {key: a})).max() for a in (0.5, 1.0, -0.5, -1.0)]
        assert small[0] < 1e-5 and small[2] < 1e-5, key
        for near, far in ((small[0], small[1]), (small[2], small[3])):
            assert near == far == 0.0 or np.isclose(far / near, 4.0, rtol=0.02), key
    # Continuous through the saturation angle and monotone before it.
    values = [np.abs(posing.correctives(subject, {"l_elbow_bend": a})).max() for a in (60, 90, 129.9, 130, 150)]
    assert values[0] < values[1] < values[2] <= values[3] == values[4]
    assert values[3] - values[2] < 1e-7  # the slope vanishes at saturation


def test_posed_points_moves_only_what_the_pose_moves(subject):
    neutral = posing.posed_points(subject, {})
    elbow = posing.posed_points(subject, {"l_elbow_bend": 90})
    moved = np.linalg.norm(elbow - neutral, axis=1) > 1e-9
    assert not moved[region_vertices(subject, "r_arm")].any()
    assert not moved[region_vertices(subject, "head")].any()
    assert moved[region_vertices(subject, "l_hand")].all()
    # The hand moves rigidly with the forearm: distances within it are kept.
    hand = region_vertices(subject, "l_hand")[::40]
    far = region_vertices(subject, "l_hand")[-1]

    def spread(p):
        return np.linalg.norm(p[hand] - p[far], axis=1)

    assert np.abs(spread(elbow) - spread(neutral)).max() < 2e-3
