"""Pose-space weights (pipeline.core.posespace): the paper's three constraints on w^p (§5.1), eq. 5 against a
direct per-query reference, cardinal RBFs, eq. 6 blending on meshes, and mirroring through x -> -x (§5.2)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.core.posespace import (
    DATASET_JOINTS,
    PoseFeatures,
    blend_weights,
    boundary_distances,
    cardinal_rbf,
    cosine_blend,
    dataset_features,
    knn_weights,
    mirror_features,
    mirror_quaternions,
    mirror_samples,
    pose_distances,
    pose_features,
    rbf_coordinates,
)
from pipeline.core.rotations import (
    great_arc_distance,
    quat_from_axis_angle,
    quat_multiply,
    quat_rotate,
    quat_slerp,
    quat_to_matrix,
)
from pipeline.core.subdivision import Subdivision
from pipeline.specs.skeleton import load_skeleton

MIRROR = np.array([-1.0, 1.0, 1.0])


def random_quats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    q = rng.standard_normal((*shape, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def shoulder_examples(rng: np.random.Generator, n: int) -> PoseFeatures:
    """``n`` shoulder poses: clavicle within about 30 degrees, shoulder anywhere."""
    clav = quat_from_axis_angle(rng.standard_normal((n, 3)), rng.uniform(0, 0.5, n))
    return pose_features(np.stack([clav, random_quats(rng, (n,))], axis=1))


def arm_examples(rng: np.random.Generator, n: int) -> PoseFeatures:
    return pose_features(angles=rng.uniform([0.0, -1.5, -1.0], [2.5, 1.5, 1.0], (n, 3)))


def knn_reference(d: np.ndarray, k: int) -> np.ndarray:
    """Eq. 5 read literally, one query at a time: the k nearest by sort, D_t the next one."""
    w = np.zeros_like(d)
    if (d == 0).any():
        w[d == 0] = 1.0
        return w / w.sum()
    order = np.argsort(d, kind="stable")
    d_t = d[order[k]] if len(d) > k else np.inf
    near = order[:k]
    w[near] = 1.0 / d[near] - 1.0 / d_t
    return w / w.sum()


# -- distances -------------------------------------------------------------------------------------------

def test_great_arc_matches_rotations_and_is_sign_invariant():
    rng = np.random.default_rng(0)
    a, b = random_quats(rng, (50, 1)), random_quats(rng, (40, 1))
    d = pose_distances(pose_features(a), pose_features(b))
    expected = great_arc_distance(a[:, None, 0], b[None, :, 0])
    np.testing.assert_allclose(d, expected, atol=1e-13)
    signs = rng.choice([-1.0, 1.0], (40, 1, 1))
    np.testing.assert_array_equal(pose_distances(pose_features(a), pose_features(signs * b)), d)
    # The distance kernel itself (not only the canonicalisation) ignores sign: quaternions at w = 0 stay as given.
    q0 = np.array([[[0.0, 1.0, 0.0, 0.0]]])
    np.testing.assert_allclose(pose_distances(PoseFeatures(q0, np.zeros((1, 0))),
                                              PoseFeatures(-q0, np.zeros((1, 0)))), 0.0, atol=1e-15)


def test_great_arc_accurate_near_zero():
    """A 2e-9 rad relative rotation is at great-arc distance 1e-9 to 1e-6 relative (arccos would give ~1e-8)."""
    q = random_quats(np.random.default_rng(1), (1, 1))
    r = quat_multiply(q[0, 0], quat_from_axis_angle([0.3, -0.2, 0.9], 2e-9))
    d = pose_distances(pose_features(q), pose_features(r[None, None]))
    assert abs(d[0, 0] - 1e-9) < 1e-15


def test_combined_distance_is_root_sum_square():
    rng = np.random.default_rng(2)
    qa, qb = random_quats(rng, (5, 2)), random_quats(rng, (7, 2))
    d = pose_distances(pose_features(qa), pose_features(qb))
    per_joint = great_arc_distance(qa[:, None], qb[None])  # (5, 7, 2)
    np.testing.assert_allclose(d, np.sqrt((per_joint ** 2).sum(-1)), atol=1e-13)
    # The arm: plain Euclidean over the angles, with differences taken on the circle.
    a = np.array([[0.5, 0.1, -0.2], [3.1, 0.0, 0.0]])
    b = np.array([[0.2, 0.5, 0.2], [-3.1, 0.0, 0.0]])
    np.testing.assert_allclose(pose_distances(pose_features(angles=a), pose_features(angles=b)).diagonal(),
                               [np.sqrt(0.09 + 0.16 + 0.16), 2 * np.pi - 6.2], atol=1e-12)


def test_dataset_features_pick_the_skeletons_joints():
    spec = load_skeleton()
    names = spec.names
    for ds in DATASET_JOINTS.values():
        for base in ds.quaternion + ds.axis:
            for name in ([f"l_{base}", f"r_{base}"] if ds.sided else [base]):
                assert spec.joint(name).kind == ("quaternion" if base in ds.quaternion else "axis")
    rng = np.random.default_rng(3)
    rot, ang = random_quats(rng, (4, len(names))), rng.uniform(-1, 1, (4, len(names)))
    f = dataset_features("shoulder", names, rot, ang, side="r")
    cols = [names.index("r_clavicle"), names.index("r_shoulder")]
    np.testing.assert_allclose(np.abs(np.sum(f.quaternions * rot[:, cols], -1)), 1.0, atol=1e-15)
    arm = dataset_features("arm", names, rot[0], ang[0])
    assert arm.quaternions.shape == (1, 0, 4)
    np.testing.assert_array_equal(arm.angles[0], ang[0, [names.index(n) for n in ("l_elbow", "l_forearm", "l_wrist")]])
    with pytest.raises(ValueError, match="needs joint 'waist'"):
        dataset_features("torso", [n for n in names if n != "waist"], rot[:, 1:], ang[:, 1:])


# -- k-NN weights (eq. 5) --------------------------------------------------------------------------------

@pytest.mark.parametrize("n,k", [(100, 8), (9, 8), (8, 8), (3, 8), (20, 1)])
def test_knn_matches_direct_reference(n, k):
    d = np.random.default_rng(n).uniform(0.01, 2.0, (30, n))
    w = knn_weights(d, k)
    np.testing.assert_allclose(w, np.array([knn_reference(row, k) for row in d]), rtol=1e-12, atol=1e-15)
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-14)
    assert ((w > 0).sum(-1) == min(n, k)).all()
    np.testing.assert_allclose(knn_weights(d[0], k), w[0], rtol=0, atol=0)  # one query, same numbers


def test_knn_exact_at_examples_and_ties():
    rng = np.random.default_rng(4)
    ex = shoulder_examples(rng, 30)
    w = knn_weights(pose_distances(ex, ex))
    np.testing.assert_array_equal(w, np.eye(30))
    # Ties at D_t: whichever of the tied is "the k-th", both get exactly zero.
    d = np.array([1.0, 2.0, 3.0, 3.0, 5.0])
    np.testing.assert_array_equal(knn_weights(d, 2), knn_weights(d[[0, 1, 3, 2, 4]], 2)[[0, 1, 3, 2, 4]])
    np.testing.assert_allclose(knn_weights(d, 2), [0.8, 0.2, 0, 0, 0], atol=1e-15)
    # Coinciding examples share; k + 1 equidistant nearest (no limit exists) share equally.
    np.testing.assert_array_equal(knn_weights([0.0, 0.0, 1.0], 1), [0.5, 0.5, 0.0])
    np.testing.assert_array_equal(knn_weights([1.0, 1.0, 1.0, 2.0], 2), [1 / 3, 1 / 3, 1 / 3, 0.0])
    assert np.isfinite(knn_weights([1e-300, 1.0, 2.0], 1)).all()


def _path_jump(features_of_t, examples: PoseFeatures, steps: int) -> float:
    w = knn_weights(pose_distances(features_of_t(np.linspace(0.0, 1.0, steps + 1)), examples))
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-13)
    assert (w >= 0).all()
    return float(np.abs(np.diff(w, axis=0)).max())


def test_knn_continuous_along_pose_paths():
    """Along fine paths (great circles between random shoulder poses, including from one example to another,
    and straight lines in arm angles) the largest change of any weight between steps is small and halves with
    the step: the weights are continuous (and Lipschitz) in the query."""
    rng = np.random.default_rng(5)
    shoulder = shoulder_examples(rng, 40)
    arm = arm_examples(rng, 36)
    paths = []
    for _ in range(3):
        a, b = shoulder_examples(rng, 1).quaternions[0], shoulder_examples(rng, 1).quaternions[0]
        paths.append((lambda t, a=a, b=b: pose_features(quat_slerp(a, b, t[:, None])), shoulder))
    e0, e1 = shoulder.quaternions[0], shoulder.quaternions[1]
    paths.append((lambda t: pose_features(quat_slerp(e0, e1, t[:, None])), shoulder))
    a0, a1 = rng.uniform(-1, 2, 3), rng.uniform(-1, 2, 3)
    paths.append((lambda t: pose_features(angles=a0 + t[:, None] * (a1 - a0)), arm))
    for path, examples in paths:
        coarse, fine = _path_jump(path, examples, 2000), _path_jump(path, examples, 4000)
        assert coarse < 0.02
        assert fine < 0.6 * coarse
    # The example-to-example path starts and ends exactly at the examples.
    w = knn_weights(pose_distances(paths[3][0](np.array([0.0, 1.0])), shoulder))
    np.testing.assert_allclose(w[:, :2], [[1.0, 0.0], [0.0, 1.0]], atol=1e-9)


def test_knn_rejects_bad_input():
    with pytest.raises(ValueError, match="distances"):
        knn_weights([1.0, -0.1])
    with pytest.raises(ValueError, match="distances"):
        knn_weights(np.zeros((3, 0)))
    with pytest.raises(ValueError, match="k:"):
        knn_weights([1.0, 2.0], k=0)


# -- cardinal RBF --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kernel,degree", [("cubic", 1), ("linear", 1), ("linear", 0)])
def test_cardinal_rbf_exact_and_sums_to_one(kernel, degree):
    rng = np.random.default_rng(6)
    ex = shoulder_examples(rng, 33)
    x = rbf_coordinates(ex)
    assert x.shape == (33, 8)
    rbf = cardinal_rbf(x, kernel, degree)
    np.testing.assert_allclose(rbf.weights(x), np.eye(33), atol=1e-9)
    q = rbf_coordinates(shoulder_examples(rng, 500))
    w = rbf.weights(q)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-10)
    if degree == 1:
        np.testing.assert_allclose(w @ x, q, atol=1e-9)  # the linear term reproduces linear functions
    assert w.min() < -0.05  # unlike k-NN, cardinal weights go negative between examples (§5.1)
    np.testing.assert_allclose(rbf.weights(q[0]), w[0], atol=1e-15)


def test_cardinal_rbf_on_arm_angles_and_errors():
    rng = np.random.default_rng(7)
    x = rbf_coordinates(arm_examples(rng, 36))
    rbf = cardinal_rbf(x)
    np.testing.assert_allclose(rbf.weights(x), np.eye(36), atol=1e-9)
    with pytest.raises(ValueError, match="coincide"):
        cardinal_rbf(np.vstack([x, x[3]]))
    with pytest.raises(ValueError, match="hyperplane"):
        cardinal_rbf(np.c_[x[:, :2], np.zeros(36)])
    cardinal_rbf(np.c_[x[:, :2], np.zeros(36)], kernel="linear", degree=0)
    with pytest.raises(ValueError, match="degree"):
        cardinal_rbf(x, kernel="cubic", degree=0)


# -- cosine blending (eq. 6) -----------------------------------------------------------------------------------

def test_cosine_blend_values_and_c1():
    x = 0.07
    np.testing.assert_array_equal(cosine_blend([-1.0, 0.0, x, 2 * x], x), [0.0, 0.0, 1.0, 1.0])
    b = np.linspace(0, x, 101)
    np.testing.assert_allclose(cosine_blend(b, x) + cosine_blend(x - b, x), 1.0, atol=1e-15)
    # Slopes just inside and just outside each end of the overlap agree, to O(h): C1 at the ends.
    for h in (1e-3 * x, 1e-4 * x):
        for end in (0.0, x):
            inner = (cosine_blend(end + h, x) - cosine_blend(end, x)) / h
            outer = (cosine_blend(end, x) - cosine_blend(end - h, x)) / h
            assert abs(inner - outer) < 2.5 * h / x ** 2  # pi^2 h / (4 x^2) for the one-sided cosine slope
    mid = (cosine_blend(x / 2 + 1e-7, x) - cosine_blend(x / 2 - 1e-7, x)) / 2e-7
    assert mid == pytest.approx(np.pi / (2 * x), rel=1e-6)


def grid(nx: int, ny: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(positions ((nx+1)(ny+1), 3), quads (nx ny, 4)) of a flat sheet with spacing h, x along i."""
    i, j = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), indexing="ij")
    pos = np.stack([i.ravel() * h, j.ravel() * h, np.zeros(i.size)], axis=1)
    v = lambda a, b: a * (ny + 1) + b  # noqa: E731
    a, b = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    a, b = a.ravel(), b.ravel()
    return pos, np.stack([v(a, b), v(a + 1, b), v(a + 1, b + 1), v(a, b + 1)], axis=1)


@pytest.mark.parametrize("units", ["metres", "rings"])
def test_blend_across_a_strip_is_the_cosine_and_c1(units):
    """Set A covers x <= 0.6, set B x >= 0.4 on a 1 m sheet: across the 0.2 m overlap B's weight is eq. 6 of the
    distance from x = 0.4, A's its complement, and the slope jump at the overlap's ends shrinks with the spacing."""
    jumps = []
    for nx in (50, 100, 200):
        h = 1.0 / nx
        pos, quads = grid(nx, 6, h)
        x = pos[:, 0]
        member = np.stack([x <= 0.6 + 1e-9, x >= 0.4 - 1e-9])
        width = 0.2 if units == "metres" else round(0.2 / h)
        w = blend_weights(member, quads, width, pos if units == "metres" else None)
        expected_b = cosine_blend(x - 0.4, 0.2)
        np.testing.assert_allclose(w[1], expected_b, atol=1e-12)
        np.testing.assert_allclose(w[0], 1.0 - expected_b, atol=1e-12)
        np.testing.assert_allclose(w.sum(0), 1.0, atol=1e-14)
        row = np.argsort(x[pos[:, 1] == 0])
        slope = np.diff(w[1][pos[:, 1] == 0][row]) / h
        jumps.append(np.abs(np.diff(slope)).max())
    # A C1 profile's slope changes by O(h) between neighbouring intervals (a linear ramp's would jump by
    # 1 / 0.2 m = 5 at each end, whatever the spacing): pi^2 h / (2 x^2) = 2.5 at h = 2 cm, 4x less at h / 4.
    assert jumps[0] < 2.6
    assert jumps[2] < 0.3 * jumps[0]


def test_blend_on_a_closed_surface_three_sets():
    """Three overlapping bands around a subdivided cube (closed, valence-3 corners) plus an uncovered cap:
    weights in [0, 1], one where one set covers, summing to one wherever covered, zero where not."""
    p = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1.0]])
    f = [0, 3, 2, 1, 4, 5, 6, 7, 0, 1, 5, 4, 1, 2, 6, 5, 2, 3, 7, 6, 3, 0, 4, 7]
    sub = Subdivision([4] * 6, f, 8)
    pos, _, faces = sub.limit(p, 4)
    x = pos[:, 0]
    member = np.stack([x < -0.1, (x > -0.3) & (x < 0.3), (x > 0.1) & (pos[:, 1] < 0.4)])
    w = blend_weights(member, faces, 0.15, pos)
    covered = member.any(0)
    assert not covered.all()
    np.testing.assert_allclose(w[:, covered].sum(0), 1.0, atol=1e-14)
    assert (w[:, ~covered] == 0).all()
    assert (w >= 0).all() and (w <= 1).all() and (w[~member] == 0).all()
    single = member.sum(0) == 1
    np.testing.assert_array_equal(w[:, single].max(0), 1.0)
    # Set 2's border against the uncovered cap does not ramp: only borders facing another set do.
    b = boundary_distances(member, faces, pos)
    cap_border = member[2] & (pos[:, 1] > 0.3) & (x > 0.5)
    assert cap_border.any() and (b[2, cap_border] > 0.15).all()


def test_boundary_distance_limit_stops_the_search_only_beyond_it():
    """With ``limit``, distances up to it are the unlimited ones and those beyond are inf; the blend weights
    (which search to twice the width) are unchanged."""
    pos, quads = grid(100, 4, 0.01)
    x = pos[:, 0]
    member = np.stack([x <= 0.6 + 1e-9, x >= 0.4 - 1e-9])
    full = boundary_distances(member, quads, pos)
    cut = boundary_distances(member, quads, pos, limit=0.1)
    near = full <= 0.1
    np.testing.assert_array_equal(cut[near], full[near])
    assert np.isinf(cut[member & ~near]).all() and (full[member & ~near] > 0.1).all()
    np.testing.assert_array_equal(cut[~member], 0.0)
    raw = np.where(member, cosine_blend(full, 0.2), 0.0)
    np.testing.assert_allclose(blend_weights(member, quads, 0.2, pos), raw / raw.sum(0), atol=1e-15)


def test_blend_abutting_sets_and_input_errors():
    pos, quads = grid(10, 2, 0.1)
    x = pos[:, 0]
    member = np.stack([x < 0.45, x > 0.45])
    w = blend_weights(member, quads, 0.2, pos)
    np.testing.assert_allclose(w.sum(0), 1.0, atol=1e-14)  # a step, but still a partition of unity
    with pytest.raises(ValueError, match="membership"):
        blend_weights(member.astype(float), quads, 0.2)
    with pytest.raises(ValueError, match="faces"):
        blend_weights(member, quads + 1000, 0.2)
    with pytest.raises(ValueError, match="width"):
        blend_weights(member, quads, 0.0)


# -- mirroring (§5.2) ------------------------------------------------------------------------------------

def test_mirrored_rotation_acts_on_mirrored_points():
    rng = np.random.default_rng(8)
    q = random_quats(rng, (200,))
    pts = rng.standard_normal((200, 3))
    np.testing.assert_allclose(quat_rotate(mirror_quaternions(q), pts * MIRROR), quat_rotate(q, pts) * MIRROR,
                               atol=1e-14)
    m = np.diag(MIRROR)
    np.testing.assert_allclose(quat_to_matrix(mirror_quaternions(q)), m @ quat_to_matrix(q) @ m, atol=1e-14)
    np.testing.assert_array_equal(mirror_quaternions(mirror_quaternions(q)), q)
    # Axis joints: the same angle about the skeleton's mirrored axis -M a is the mirrored rotation.
    axis, angle = rng.standard_normal((200, 3)), rng.uniform(-3, 3, 200)
    np.testing.assert_allclose(mirror_quaternions(quat_from_axis_angle(axis, angle)),
                               quat_from_axis_angle(-axis * MIRROR, angle), atol=1e-14)


def test_mirror_features_is_an_involution_and_preserves_distances():
    rng = np.random.default_rng(9)
    ex, qs = shoulder_examples(rng, 20), shoulder_examples(rng, 15)
    back = mirror_features(mirror_features(ex))
    np.testing.assert_allclose(back.quaternions, ex.quaternions, atol=1e-15)
    np.testing.assert_allclose(pose_distances(mirror_features(qs), mirror_features(ex)), pose_distances(qs, ex),
                               atol=1e-13)
    # A right-side pose that mirrors left example 4 is weighted exactly as that example.
    names = load_skeleton().names
    rot = np.tile([1.0, 0.0, 0.0, 0.0], (len(names), 1))
    rot[names.index("r_clavicle")], rot[names.index("r_shoulder")] = mirror_quaternions(ex.quaternions[4])
    right = dataset_features("shoulder", names, rot, np.zeros(len(names)), side="r")
    w = knn_weights(pose_distances(mirror_features(right), ex))
    np.testing.assert_array_equal(w[0], np.eye(20)[4])


def test_mirror_samples_on_a_symmetric_surface():
    p = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1.0]])
    p *= [0.8, 1.0, 0.6]
    f = [0, 3, 2, 1, 4, 5, 6, 7, 0, 1, 5, 4, 1, 2, 6, 5, 2, 3, 7, 6, 3, 0, 4, 7]
    pos = Subdivision([4] * 6, f, 8).limit(p, 4)[0]
    dist, mirror_map = cKDTree(pos).query(pos * MIRROR)
    assert dist.max() < 1e-12
    field = np.sin(3 * pos[:, 0]) + pos[:, 1] ** 2 + pos[:, 2]  # not symmetric in x
    out = mirror_samples(field, mirror_map)
    np.testing.assert_allclose(out, np.sin(-3 * pos[:, 0]) + pos[:, 1] ** 2 + pos[:, 2], atol=1e-12)
    np.testing.assert_array_equal(mirror_samples(out, mirror_map), field)
    channels = np.stack([field, 2 * field], axis=1)
    np.testing.assert_array_equal(mirror_samples(channels, mirror_map)[:, 1], 2 * out)
    bad = mirror_map.copy()
    bad[0] = next(u for u in range(len(bad)) if u not in (0, mirror_map[0]))
    with pytest.raises(ValueError, match="involution"):
        mirror_samples(field, bad)
    with pytest.raises(ValueError, match="values"):
        mirror_samples(field[:-1], mirror_map)


def test_pose_features_validation():
    with pytest.raises(ValueError, match="zero quaternion"):
        pose_features(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="angles"):
        pose_features(np.ones((3, 2, 4)), np.ones((2, 1)))
    with pytest.raises(ValueError, match="quaternions"):
        pose_distances(pose_features(np.ones((1, 4))), pose_features(np.ones((2, 4))))
    f = pose_features([[-2.0, 0.0, 0.0, 0.0]], [0.5])
    np.testing.assert_array_equal(f.quaternions, [[[1.0, 0.0, 0.0, 0.0]]])
    assert len(f) == 1 and f.angles.shape == (1, 1)
    with pytest.raises(ValueError):
        f.quaternions[0, 0, 0] = 1.0
