"""The posable body (pipeline.body.model): the fast evaluator against a direct eq. 1-2, pose weights (§5.1), mirroring
(§5.2), editing (Fig. 8), and reading an asset's layers. A small synthetic asset is built from the real skeleton
and cage templates at atlas level 2 (1,570 samples), with smooth made-up displacements."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.body.data import BodyData, Example, read_body_data
from pipeline.body.edits import edit_rig
from pipeline.body.model import PosableBody
from pipeline.body.poses import interpolate_poses, mirror_pose, stack_poses
from pipeline.core import posespace as ps
from pipeline.core.cage import posed_cage
from pipeline.core.kinematics import Kinematics, Poses
from pipeline.core.kinematics import frames as kinematic_frames
from pipeline.core.patchsurface import PatchSurface
from pipeline.core.rotations import quat_from_axis_angle
from pipeline.core.subdivision import Subdivision
from pipeline.specs.cage import bind_rings, load_cage
from pipeline.specs.skeleton import load_skeleton

ATLAS_LEVEL = 2
MIRROR = np.array([-1.0, 1.0, 1.0])


def _random_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    return quat_from_axis_angle(rng.standard_normal(3), rng.uniform(0.0, max_angle))


def _pose(names, kin, base, rotations=None, angles=None) -> Poses:
    rot = np.tile([1.0, 0.0, 0.0, 0.0], (1, len(names), 1))
    ang = np.zeros((1, len(names)))
    for name, q in (rotations or {}).items():
        rot[0, names.index(name)] = q
    for name, a in (angles or {}).items():
        j = names.index(name)
        ang[0, j] = a
        rot[0, j] = quat_from_axis_angle(kin.axes[j], a)
    return Poses(np.asarray(base, dtype=np.float64)[None], rot, ang)


def synthetic_data(seed: int = 0, counts: tuple[int, int, int] = (7, 6, 5)) -> BodyData:
    """A symmetric skeleton and cage (the templates' defaults), a symmetric reference displacement, and examples
    of the arm, shoulder and torso data sets at random poses of their own joints with smooth displacements."""
    rng = np.random.default_rng(seed)
    spec = load_skeleton()
    names = list(spec.names)
    parents = np.array([-1 if j.parent is None else names.index(j.parent) for j in spec.joints])
    kin = Kinematics(np.array([j.translation for j in spec.joints]),
                     np.array([j.axis if j.axis is not None else (0.0, 0.0, 0.0) for j in spec.joints]))
    base = np.array([0.0, 1.0, 0.0])
    ref_pose = _pose(names, kin, base)
    bind = kinematic_frames(parents, kin, ref_pose)[0]
    cage = load_cage()
    rings = bind_rings(cage, names, bind)
    points = rings.centres[cage.point_ring] + rings.directions * rings.radius[cage.point_ring][:, None]
    idx, w = cage.influences(names)
    sd = Subdivision(np.full(len(cage.faces), 4), cage.faces.ravel(), len(points))
    from pipeline.core.cage import mirror_sample_map

    pos, _, _ = sd.limit(points, ATLAS_LEVEL)
    mirror = mirror_sample_map(sd, ATLAS_LEVEL, cage.point_mirror, cage.face_mirror)

    def field(scale: float) -> np.ndarray:
        k = rng.standard_normal((3, 3)) * 6.0
        phase = rng.uniform(0, 2 * np.pi, 3)
        return scale * np.sin(pos @ k + phase).sum(axis=1) / 3.0

    ref_d = field(0.004)
    ref_d = 0.5 * (ref_d + ref_d[mirror])
    examples = [Example("reference", "reference", ref_pose.rotations[0], ref_pose.angles[0], ref_d, base)]
    n_arm, n_shoulder, n_torso = counts
    for i in range(n_arm):
        angles = {"l_elbow": rng.uniform(0.0, 2.2), "l_forearm": rng.uniform(-1.0, 1.0),
                  "l_wrist": rng.uniform(-0.8, 0.8)}
        p = _pose(names, kin, base, angles=angles)
        examples.append(Example(f"arm_{i}", "arm", p.rotations[0], p.angles[0], ref_d + field(0.003), base))
    for i in range(n_shoulder):
        p = _pose(names, kin, base, rotations={"l_clavicle": _random_rotation(rng, 0.3),
                                               "l_shoulder": _random_rotation(rng, 0.9)})
        examples.append(Example(f"shoulder_{i}", "shoulder", p.rotations[0], p.angles[0], ref_d + field(0.003), base))
    for i in range(n_torso):
        p = _pose(names, kin, base, rotations={"waist": _random_rotation(rng, 0.3),
                                               "abdomen": _random_rotation(rng, 0.3)})
        examples.append(Example(f"torso_{i}", "torso", p.rotations[0], p.angles[0], ref_d + field(0.003), base))
    return BodyData(
        joint_names=tuple(names), parents=parents, kinematics=kin, bind=bind, reference_pose=ref_pose,
        cage_points=points, cage_faces=cage.faces, joint_indices=idx.astype(np.int64),
        joint_weights=w.astype(np.float64), point_mirror=cage.point_mirror, face_mirror=cage.face_mirror,
        face_datasets=cage.face_datasets, point_names=cage.point_names, atlas_level=ATLAS_LEVEL,
        examples=tuple(examples))


@pytest.fixture(scope="module")
def data() -> BodyData:
    return synthetic_data()


@pytest.fixture(scope="module")
def body(data: BodyData) -> PosableBody:
    return PosableBody(data)


def random_pose(body: PosableBody, rng: np.random.Generator, sides: str = "lr", torso: bool = True) -> Poses:
    rotations, angles = {}, {}
    for s in sides:
        rotations[f"{s}_clavicle"] = _random_rotation(rng, 0.3)
        rotations[f"{s}_shoulder"] = _random_rotation(rng, 0.9)
        angles.update({f"{s}_elbow": rng.uniform(0.0, 2.2), f"{s}_forearm": rng.uniform(-1.0, 1.0),
                       f"{s}_wrist": rng.uniform(-0.8, 0.8)})
    if torso:
        rotations.update({"waist": _random_rotation(rng, 0.3), "abdomen": _random_rotation(rng, 0.3)})
    return body.make_pose(rotations, angles)


# ----------------------------------------------------------------------------------------------
# The fast evaluator against eq. 1-2 written out


def direct_surface(body: PosableBody, pose: Poses, level: int, method: str = "knn") -> np.ndarray:
    """Eq. 1-2 sample by sample: the library's posed cage and limit surface, the pose weights from the
    posespace kernels, the displacement summed example by example at each sample (the mirror sample for a
    right-side group)."""
    data = body.data
    cage = posed_cage(body.cage_points, data.joint_indices, data.joint_weights, body.bind, body.frames(pose)[0])
    sd = body.subdivision
    limit, normals, _ = sd.limit(cage, level)
    step = 2 ** (data.atlas_level - level)
    index = np.zeros(sd.vertex_count(level), dtype=np.int64)
    index[sd.face_grids(level)] = sd.face_grids(data.atlas_level)[:, ::step, ::step]
    maps = [e.displacement[index] for e in data.examples]
    ref = maps[body.examples.index(body.reference)]
    from pipeline.core.cage import mirror_sample_map

    mirror = mirror_sample_map(sd, level, data.point_mirror, data.face_mirror)
    blend = body.blend_weights(level)
    out = np.empty_like(limit)
    weights = []
    for g in body.groups:
        side = "r" if g.mirrored else "l"
        q = ps.dataset_features(g.dataset, data.joint_names, pose.rotations, pose.angles, side)
        q = ps.mirror_features(q) if g.mirrored else q
        d = ps.pose_distances(q, g.features)[0]
        weights.append(ps.knn_weights(d, 1 if method == "nearest" else body.k))
    for u in range(len(limit)):
        disp = ref[u] if body.blend == "delta" else 0.0
        for g, wp, wb in zip(body.groups, weights, blend[:, u], strict=True):
            v = mirror[u] if g.mirrored else u
            for i, w in zip(g.examples, wp, strict=True):
                change = maps[i][v] - ref[v] if body.blend == "delta" else maps[i][v]
                disp += wb * w * change
        out[u] = limit[u] + disp * normals[u]
    return out


@pytest.mark.parametrize("engine", ["numba", "numpy"])
@pytest.mark.parametrize("blend", ["delta", "paper"])
@pytest.mark.parametrize("method", ["knn", "nearest"])
def test_fast_evaluator_equals_direct_eq_1_2(data, blend, method, engine):
    body = PosableBody(data, blend=blend, engine=engine)
    rng = np.random.default_rng(3)
    for pose in (random_pose(body, rng), body.example_pose("arm_2"), random_pose(body, rng, sides="r")):
        fast = body.evaluate(pose, method=method)
        np.testing.assert_allclose(fast, direct_surface(body, pose, ATLAS_LEVEL, method), rtol=0, atol=1e-9)


def test_static_and_template_methods(body):
    pose = random_pose(body, np.random.default_rng(4))
    cage = body.posed_cage(pose)
    limit, normals, _ = body.subdivision.limit(cage, ATLAS_LEVEL)
    np.testing.assert_allclose(body.evaluate(pose, method="template"), limit, atol=1e-12)
    ref = body.data.examples[0].displacement
    np.testing.assert_allclose(body.evaluate(pose, method="static"), limit + ref[:, None] * normals, atol=1e-12)


def test_coarser_levels_are_the_same_surface(body):
    """Level 1's vertices are the first of level 2's (Far's order) and the same limit points."""
    pose = random_pose(body, np.random.default_rng(5))
    fine = body.evaluate(pose, 2)
    coarse = body.evaluate(pose, 1)
    np.testing.assert_allclose(coarse, fine[: len(coarse)], atol=1e-12)
    assert len(coarse) == body.sample_count(1) and body.faces(1).max() == len(coarse) - 1


def test_evaluate_many_equals_evaluate(body):
    rng = np.random.default_rng(6)
    poses = stack_poses([random_pose(body, rng) for _ in range(4)])
    many = body.evaluate_many(poses)
    for i in range(len(poses)):
        np.testing.assert_allclose(many[i], body.evaluate(poses.scan(i)), atol=1e-12)


@pytest.mark.parametrize("base_level", [0, 1, 2])
@pytest.mark.parametrize("level", [1, 3])
def test_patch_surface_matches_subdivision_limit(data, level, base_level):
    sd = Subdivision(np.full(len(data.cage_faces), 4), data.cage_faces.ravel(), len(data.cage_points))
    points = data.cage_points + 0.02 * np.random.default_rng(7).standard_normal(data.cage_points.shape)
    ref_x, ref_n, _ = sd.limit(points, level)
    for dtype, tol in ((np.float64, 1e-12), (np.float32, 2e-6)):
        surface = PatchSurface(sd, level, base_level, dtype)
        x, n = surface.limit(points)
        assert np.abs(x - ref_x).max() < tol * 10 and np.abs(n - ref_n).max() < tol * 1e3
        d = np.random.default_rng(8).uniform(-0.01, 0.01, len(x))
        np.testing.assert_allclose(surface.displaced(points, d), ref_x + d[:, None] * ref_n, atol=tol * 10)
    if base_level <= level:
        assert PatchSurface(sd, level, base_level).n_regular > 0  # the B-spline path is exercised


# ----------------------------------------------------------------------------------------------
# The compiled engine (pipeline.core.surfacekernels) against the numpy reference


@pytest.fixture(scope="module")
def reference_body(data: BodyData) -> PosableBody:
    return PosableBody(data, engine="numpy")


def _test_poses(body: PosableBody, seed: int) -> Poses:
    rng = np.random.default_rng(seed)
    return stack_poses([random_pose(body, rng), body.example_pose("arm_2"), body.example_pose("torso_1"),
                        random_pose(body, rng, sides="r"), body.rest_pose(), random_pose(body, rng, torso=False)])


@pytest.mark.parametrize("blend", ["delta", "paper"])
def test_numba_engine_equals_numpy_engine(data, blend):
    """Every method and level, single and batched, with and without leave-one-out: 1e-12 m in float64."""
    fast, ref = PosableBody(data, blend=blend), PosableBody(data, blend=blend, engine="numpy")
    assert fast.engine == "numba" and ref.engine == "numpy"
    poses = _test_poses(fast, 11)
    for level in (1, 2):
        for method in ("template", "static", "nearest", "knn", "rbf"):
            many = fast.evaluate_many(poses, level, method=method)
            np.testing.assert_allclose(many, ref.evaluate_many(poses, level, method=method), rtol=0, atol=1e-12)
            for i in (0, 1, 3):
                np.testing.assert_allclose(fast.evaluate(poses.scan(i), level, method=method),
                                           ref.evaluate(poses.scan(i), level, method=method), rtol=0, atol=1e-12)
                np.testing.assert_allclose(many[i], fast.evaluate(poses.scan(i), level, method=method), rtol=0,
                                           atol=1e-12)
    for method in ("nearest", "knn", "rbf"):
        np.testing.assert_allclose(fast.evaluate_many(poses, method=method, exclude="shoulder_2"),
                                   ref.evaluate_many(poses, method=method, exclude="shoulder_2"), rtol=0, atol=1e-12)
    x, n = fast.template(poses.scan(0))
    x_ref, n_ref = ref.template(poses.scan(0))
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(n, n_ref, rtol=0, atol=1e-10)


def test_numba_float32_is_within_a_micrometre(data, reference_body):
    """float32 arithmetic: within 1e-6 m of the float64 reference, and of the float32 numpy engine."""
    fast = PosableBody(data, dtype=np.float32)
    ref32 = PosableBody(data, dtype=np.float32, engine="numpy")
    poses = _test_poses(fast, 12)
    for method in ("static", "knn"):
        many = fast.evaluate_many(poses, method=method)
        assert many.dtype == np.float32
        exact = reference_body.evaluate_many(poses, method=method)
        assert np.abs(many.astype(np.float64) - exact).max() < 1e-6
        assert np.abs(many.astype(np.float64) - ref32.evaluate_many(poses, method=method)).max() < 1e-6
        single = fast.evaluate(poses.scan(3), method=method)
        assert np.abs(single.astype(np.float64) - exact[3]).max() < 1e-6


def test_compiled_cages_and_weights_equal_the_reference(data, body):
    """The kernels' posed cages and k-NN weights are posed_cages and pose_weights to rounding, the weights
    exactly one at each example (the great arc of a pose to itself stays exactly 0), also with edits."""
    poses = _test_poses(body, 13)
    for b in (body, body.edited({"forearm_length": 0.03}, girth={"arm": 1.2})):
        cages = b._kernel_cages(poses)
        np.testing.assert_allclose(cages, b.posed_cages(poses), rtol=0, atol=1e-12)
        np.testing.assert_allclose(cages[1], b.posed_cage(poses.scan(1)), rtol=0, atol=1e-12)
    everyone = [np.arange(len(g.examples)) for g in body.groups]
    for method in ("knn", "nearest"):
        for exclude in (None, "arm_1", "torso_3"):
            got = body._kernel_weights(poses, method, exclude, everyone)
            for gi, w in enumerate(body.pose_weights(poses, method, exclude)):
                np.testing.assert_allclose(got[:, gi, :w.shape[1]], w, rtol=0, atol=1e-14)
    for gi, g in enumerate(body.groups):
        for i in g.examples:
            e = body.data.examples[i]
            pose = Poses(e.base_translation[None], e.rotations[None], e.angles[None])
            if g.mirrored:
                pose = mirror_pose(pose, body.joint_names)
            got = body._kernel_weights(pose, "knn", None, everyone)[0, gi, :len(g.examples)]
            assert np.array_equal(got, (g.examples == i).astype(float)), (g.name, body.examples[i], got)
    with pytest.raises(ValueError, match="finite"):
        body.evaluate(Poses(np.full((1, 3), np.nan), poses.rotations[:1], poses.angles[:1]))
    with pytest.raises(ValueError, match="reference"):
        body.evaluate(poses.scan(0), exclude="reference")


@pytest.mark.parametrize("base_level", [0, 1])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_patch_surface_engines_agree(data, dtype, base_level):
    """PatchSurface's compiled pass against its numpy reference: limit, displaced (per vertex, in the patch
    layout, into an ``out`` array), at levels with B-spline and dense patches."""
    sd = Subdivision(np.full(len(data.cage_faces), 4), data.cage_faces.ravel(), len(data.cage_points))
    points = data.cage_points + 0.02 * np.random.default_rng(9).standard_normal(data.cage_points.shape)
    tol = 1e-12 if dtype == np.float64 else 1e-6
    for level in (0, 2, 3):
        fast, ref = PatchSurface(sd, level, base_level, dtype), PatchSurface(sd, level, base_level, dtype,
                                                                             engine="numpy")
        assert fast.engine == "numba"
        (x, n), (x_ref, n_ref) = fast.limit(points), ref.limit(points)
        np.testing.assert_allclose(x, x_ref, rtol=0, atol=tol)
        np.testing.assert_allclose(n, n_ref, rtol=0, atol=1e-10 if dtype == np.float64 else 2e-3)  # unit vectors
        d = np.random.default_rng(10).uniform(-0.01, 0.01, fast.n_verts)
        np.testing.assert_allclose(fast.displaced(points, d), ref.displaced(points, d), rtol=0, atol=tol)
        np.testing.assert_allclose(fast.displaced(points, None), ref.displaced(points, None), rtol=0, atol=tol)
        dp = d[fast.patch_vertex]
        out = np.full((fast.n_verts, 3), np.nan)
        fast.displaced(points, dp, patch_layout=True, out=out)
        np.testing.assert_allclose(out, ref.displaced(points, d), rtol=0, atol=tol)


def test_patch_surface_falls_back_to_numpy_for_large_patches(data, monkeypatch):
    from pipeline.core import surfacekernels

    sd = Subdivision(np.full(len(data.cage_faces), 4), data.cage_faces.ravel(), len(data.cage_points))
    monkeypatch.setattr(surfacekernels, "HS", 4)  # the kernels' buffers, as if patches of 5 x 5 did not fit
    assert PatchSurface(sd, 3, 1).engine == "numpy"
    assert PatchSurface(sd, 2, 1).engine == "numba"
    with pytest.raises(ValueError, match="engine"):
        PatchSurface(sd, 2, 1, engine="cuda")
    with pytest.raises(ValueError, match="engine"):
        PosableBody(data, engine="cuda")


# ----------------------------------------------------------------------------------------------
# Pose weights (§5.1)


def test_knn_weights_are_one_at_each_example_and_sum_to_one(body):
    for g in body.groups:
        for i in g.examples:
            e = body.data.examples[i]
            pose = Poses(e.base_translation[None], e.rotations[None], e.angles[None])
            if g.mirrored:
                pose = mirror_pose(pose, body.joint_names)  # the right side in the example's (mirrored) pose
            w = body.pose_weights(pose)[body.groups.index(g)][0]
            expected = (g.examples == i).astype(float)
            assert np.array_equal(w, expected), (g.name, body.examples[i], w)


@pytest.mark.parametrize("method", ["knn", "rbf"])
def test_weights_sum_to_one_and_knn_weights_are_non_negative(body, method):
    rng = np.random.default_rng(9)
    poses = stack_poses([random_pose(body, rng) for _ in range(50)])
    for w in body.pose_weights(poses, method):
        np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
        if method == "knn":
            assert (w >= 0).all()
            assert ((w > 0).sum(axis=1) <= body.k).all()


def test_rbf_weights_are_one_at_each_example(body):
    for gi, g in enumerate(body.groups):
        if g.mirrored:
            continue
        for i in g.examples:
            e = body.data.examples[i]
            w = body.pose_weights(Poses(e.base_translation[None], e.rotations[None], e.angles[None]), "rbf")[gi][0]
            np.testing.assert_allclose(w, (g.examples == i).astype(float), atol=1e-8)


def _largest_step(body: PosableBody, poses: Poses, method: str) -> float:
    return max(float(np.abs(np.diff(w, axis=0)).max()) for w in body.pose_weights(poses, method))


def test_knn_weights_are_continuous_along_random_pose_paths(body):
    """Halving the step along a path halves (about) the largest change of a weight; the single-nearest weights,
    which jump where the nearest example changes, do not shrink, so the test can tell."""
    rng = np.random.default_rng(10)
    for _ in range(3):
        a, b = random_pose(body, rng), random_pose(body, rng)
        coarse = _largest_step(body, interpolate_poses(a, b, np.linspace(0, 1, 400)), "knn")
        fine = _largest_step(body, interpolate_poses(a, b, np.linspace(0, 1, 1600)), "knn")
        assert fine < 0.4 * coarse + 1e-9 and fine < 0.02
    a, b = body.example_pose("arm_0"), body.example_pose("arm_1")
    assert _largest_step(body, interpolate_poses(a, b, np.linspace(0, 1, 1600)), "nearest") == 1.0


def test_great_arc_distance_is_invariant_to_quaternion_sign(body):
    pose = random_pose(body, np.random.default_rng(11))
    flipped = Poses(pose.base_translation, -pose.rotations, pose.angles)
    for a, b in zip(body.pose_weights(pose), body.pose_weights(flipped), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    np.testing.assert_allclose(body.evaluate(pose), body.evaluate(flipped), atol=1e-12)


def test_leave_one_out_gives_the_example_no_weight(body):
    pose = body.example_pose("arm_3")
    gi = [g.name for g in body.groups].index("arm.l")
    w = body.pose_weights(pose, "knn", exclude="arm_3")[gi][0]
    g = body.groups[gi]
    assert w[list(g.examples).index(body.examples.index("arm_3"))] == 0.0
    np.testing.assert_allclose(w.sum(), 1.0)
    with pytest.raises(ValueError, match="reference"):
        body.pose_weights(pose, "knn", exclude="reference")


# ----------------------------------------------------------------------------------------------
# Mirroring (§5.2)


@pytest.mark.parametrize("blend", ["delta", "paper"])
def test_mirrored_poses_give_mirror_images(data, blend):
    """A pose of the left arm and shoulder, and its mirror image on the right: the surfaces are mirror images
    (the templates and the reference displacement are symmetric; the right side is the left's data)."""
    body = PosableBody(data, blend=blend)
    rng = np.random.default_rng(12)
    sd = body.subdivision
    from pipeline.core.cage import mirror_sample_map

    mirror = mirror_sample_map(sd, body.level, data.point_mirror, data.face_mirror)
    for _ in range(3):
        left = random_pose(body, rng, sides="l", torso=False)
        right = body.mirror_pose(left)
        assert np.abs(body.mirror_pose(right).rotations - left.rotations).max() == 0.0
        for method in ("knn", "static", "rbf"):
            a = body.evaluate(left, method=method)
            b = body.evaluate(right, method=method)
            np.testing.assert_allclose(b[mirror] * MIRROR, a, rtol=0, atol=1e-9)


def test_right_side_reads_the_left_examples(body):
    """The right arm in a mirrored example pose weights that example fully, as the left arm does."""
    pose = body.mirror_pose(body.example_pose("arm_4"))
    weights = body.example_weights(pose)
    assert weights["arm.r"] == {"arm_4": 1.0}
    assert weights["arm.l"] == {"reference": 1.0}


# ----------------------------------------------------------------------------------------------
# Editing (Fig. 8)


def _length(body: PosableBody, pose: Poses, a: str, b: str) -> float:
    f = body.frames(pose)[0]
    names = list(body.joint_names)
    return float(np.linalg.norm(f[names.index(b), :3, 3] - f[names.index(a), :3, 3]))


@pytest.mark.parametrize(("bone", "joints"), [("forearm", ("l_forearm", "l_wrist")),
                                              ("upper_arm", ("l_shoulder", "l_elbow")),
                                              ("spine", ("waist", "abdomen"))])
def test_edits_change_the_bone_length_by_exactly_the_edit(body, bone, joints):
    delta = -0.06
    edited = body.edited({f"{bone}_length": delta})
    rng = np.random.default_rng(13)
    for pose in (body.rest_pose(), random_pose(body, rng)):
        assert _length(edited, pose, *joints) == pytest.approx(_length(body, pose, *joints) + delta, abs=1e-12)
        if joints[0].startswith("l_"):
            r = tuple("r_" + j[2:] for j in joints)
            assert _length(edited, pose, *r) == pytest.approx(_length(body, pose, *r) + delta, abs=1e-12)


def test_forearm_edit_moves_the_hand_and_stretches_the_forearm(body):
    data = body.data
    rig = edit_rig(data, {"forearm_length": -0.06})
    names = list(data.joint_names)
    f = data.bind[:, :3, 3]
    direction = f[names.index("l_wrist")] - f[names.index("l_forearm")]
    direction /= np.linalg.norm(direction)
    shift = rig.cage_points - data.cage_points
    rings = [n.split(".")[0] for n in data.point_names]
    for ring, expected in (("l_hand", 1.0), ("l_elbow", 0.0), ("hips", 0.0)):
        members = np.array([r == ring for r in rings])
        np.testing.assert_allclose(shift[members], np.tile(-0.06 * expected * direction, (members.sum(), 1)),
                                   atol=1e-12)
    forearm = np.array([r == "l_forearm" for r in rings])
    along = shift[forearm] @ direction
    assert (along < 0).all() and (along > -0.06).all()  # in between: stretched with the bone
    # The edited body evaluates (a displaced surface on the edited template).
    edited = body.edited({"forearm_length": -0.06})
    assert np.isfinite(edited.evaluate(body.rest_pose())).all()


def test_girth_scales_points_about_their_ring_centre(body):
    data = body.data
    rings = np.array([n.split(".")[0] for n in data.point_names])
    thin = edit_rig(data, girth=0.8).cage_points
    for ring in ("l_forearm", "abdomen"):
        m = rings == ring
        c = data.cage_points[m].mean(axis=0)
        np.testing.assert_allclose(thin[m] - c, 0.8 * (data.cage_points[m] - c), atol=1e-12)
    arms = edit_rig(data, girth={"arm": 1.44}).cage_points
    m = rings == "l_forearm"
    c = data.cage_points[m].mean(axis=0)
    np.testing.assert_allclose(arms[m] - c, 1.44 * (data.cage_points[m] - c), atol=1e-12)
    np.testing.assert_allclose(arms[rings == "hips"], data.cage_points[rings == "hips"], atol=1e-15)
    with pytest.raises(ValueError, match="unknown region"):
        edit_rig(data, girth={"leg": 1.1})
    with pytest.raises(ValueError, match="unknown key"):
        edit_rig(data, {"neck_length": 0.01})


# ----------------------------------------------------------------------------------------------
# The asset's layers


def write_asset(root, data: BodyData) -> None:
    """Write ``data`` as the solve, template and displace stages would: skeleton.usda, cage.usda, the EXR atlases
    and examples.usda (the solve report listing two underdetermined joints)."""
    from pxr import Sdf, Usd, UsdGeom

    from pipeline.asset import AssetLayout
    from pipeline.formats.exr import DEFAULT_GUTTER, AtlasLayout, AtlasMeta, face_corner_st, write_atlas
    from pipeline.usd.cage import cage_stage
    from pipeline.usd.skeleton import Rig, ScanPose, SolveReport, skeleton_stage

    layout = AssetLayout(root)
    names = list(data.joint_names)
    paths, parents = [], data.parents
    for j, n in enumerate(names):
        paths.append(n if parents[j] < 0 else f"{paths[parents[j]]}/{n}")
    scans = [e.scan for e in data.examples]
    poses = Poses(np.stack([e.base_translation for e in data.examples]),
                  np.stack([e.rotations for e in data.examples]), np.stack([e.angles for e in data.examples]))
    frames = kinematic_frames(parents, data.kinematics, poses)
    report = SolveReport(underdetermined=("arm_1:l_wrist", "shoulder_0:l_wrist"))
    rig = skeleton_stage(Rig(tuple(paths), data.kinematics.bone_translations, data.kinematics.axes, (), (),
                             np.zeros((0, 3)), report,
                             {scan: ScanPose(frames[s], poses.base_translation[s], poses.rotations[s], poses.angles[s])
                              for s, scan in enumerate(scans)}, scans[0]))
    layout.skeleton_layer.parent.mkdir(parents=True)
    rig.GetRootLayer().Export(str(layout.skeleton_layer))
    st = face_corner_st(AtlasLayout(len(data.cage_faces), ATLAS_LEVEL, DEFAULT_GUTTER))
    layer = cage_stage(data.cage_points, data.cage_faces, data.joint_indices, data.joint_weights, st,
                       data.point_mirror, data.face_mirror, data.face_datasets, data.point_names, ATLAS_LEVEL,
                       DEFAULT_GUTTER, {})
    layout.cage_layer.parent.mkdir(parents=True)
    layer.Export(str(layout.cage_layer))
    sd = Subdivision(np.full(len(data.cage_faces), 4), data.cage_faces.ravel(), len(data.cage_points))
    grids = sd.face_grids(ATLAS_LEVEL)
    stage = Usd.Stage.CreateInMemory()
    root = UsdGeom.Scope.Define(stage, "/Examples").GetPrim()
    stage.SetDefaultPrim(root)
    for e in data.examples:
        texture = layout.displacement_texture(e.scan)
        write_atlas(texture, e.displacement[grids].astype(np.float32), np.ones(grids.shape, np.float32),
                    AtlasMeta(e.scan, ATLAS_LEVEL, {}, DEFAULT_GUTTER))
        prim = UsdGeom.Scope.Define(stage, f"/Examples/{e.scan}").GetPrim()
        for key, kind, value in (("scan", Sdf.ValueTypeNames.Token, e.scan),
                                 ("dataset", Sdf.ValueTypeNames.Token, e.dataset),
                                 ("texture", Sdf.ValueTypeNames.Asset, Sdf.AssetPath(f"./displacement/{e.scan}.exr")),
                                 ("coverage", Sdf.ValueTypeNames.Float, 1.0),
                                 ("level", Sdf.ValueTypeNames.Int, ATLAS_LEVEL)):
            prim.CreateAttribute(f"posable:example:{key}", kind, custom=True).Set(value)
    stage.GetRootLayer().Export(str(layout.examples_layer))



def test_load_reads_what_the_stages_write(tmp_path, data):
    """Write the synthetic body as the solve, template and displace stages would, and read it back."""
    write_asset(tmp_path, data)
    read = read_body_data(tmp_path)
    assert read.joint_names == data.joint_names and read.reference == "reference"
    assert read.underdetermined == (("arm_1", "l_wrist"), ("shoulder_0", "l_wrist"))
    for a, b in zip(read.examples, data.examples, strict=True):
        assert a.scan == b.scan and a.dataset == b.dataset
        np.testing.assert_allclose(a.displacement, b.displacement, atol=1e-9)  # float32 in the EXR
        np.testing.assert_allclose(a.rotations, b.rotations, atol=1e-12)
    loaded = PosableBody.load(tmp_path)
    assert loaded.dropped == {"arm_1": ("l_wrist",)}  # the wrist is the arm set's; not the shoulder set's
    assert "arm_1" not in [loaded.examples[i] for g in loaded.groups for i in g.examples]
    pose = random_pose(loaded, np.random.default_rng(14))
    kept = PosableBody(data, drop_underdetermined=False)
    np.testing.assert_allclose(PosableBody.load(tmp_path, drop_underdetermined=False).evaluate(pose),
                               kept.evaluate(pose), atol=1e-6)


def test_body_pictures_are_written(tmp_path, data):
    """The pictures of a (tiny) asset: readable PNGs of the expected sizes (the error picture needs a truth)."""
    import OpenImageIO as oiio

    from pipeline.pictures.body import body_pictures

    write_asset(tmp_path / "asset", data)
    written = body_pictures(tmp_path / "asset", tmp_path / "pictures", None)
    assert [p.name for p in written] == ["body_blend_weights.png", "body_interpolation.png", "body_edits.png"]
    for path in written:
        image = oiio.ImageInput.open(str(path))
        spec = image.spec()
        pixels = image.read_image()
        image.close()
        assert spec.width > 800 and spec.height > 300 and spec.nchannels == 3
        assert np.asarray(pixels).std() > 0.01  # not a blank picture


# ----------------------------------------------------------------------------------------------
# Which samples of each example the body reads


@pytest.mark.parametrize("blend", ["delta", "paper"])
def test_example_support_is_exactly_what_the_body_reads(data: BodyData, blend: str) -> None:
    # Garbage outside an example's support changes no pose of the body; inside it, the example's own pose moves.
    from dataclasses import replace

    body = PosableBody(data, blend=blend)
    support = body.example_support()
    assert support.shape == (len(body.examples), body.sample_count(ATLAS_LEVEL))
    ref = body.examples.index(data.reference)
    if blend == "delta":
        assert support[ref].all()
    rng = np.random.default_rng(5)
    poses = [random_pose(body, rng) for _ in range(4)]
    for name in ("arm_0", "shoulder_1", "torso_2"):
        e = body.examples.index(name)
        assert 0.05 < support[e].mean() < 0.8  # a data set's region (and its mirror), not the whole body
        before = [body.evaluate(p, ATLAS_LEVEL) for p in [*poses, body.example_pose(name)]]
        for inside, moved in ((False, False), (True, True)):
            examples = list(data.examples)
            ex = examples[[x.scan for x in examples].index(name)]
            where = support[e] if inside else ~support[e]
            examples[examples.index(ex)] = replace(ex, displacement=np.where(where, 1.0, ex.displacement))
            other = PosableBody(replace(data, examples=tuple(examples)), blend=blend)
            after = [other.evaluate(p, ATLAS_LEVEL) for p in [*poses, other.example_pose(name)]]
            same = all(np.array_equal(a, b) for a, b in zip(before, after, strict=True))
            assert same != moved, (name, inside)
