"""The control cage (§4.1, §4.3): template topology, mirror maps, posing equal to UsdSkel's bake, no flipped faces,
closeness to the reference scan, refitting, the USD layer and its picture.

Most tests share one small virtual session built through the template stage (module fixture). Poses come from
the solved rig (every scan) and from extreme hand-set poses (a 130-degree elbow with a 130-degree twist, raised and
lowered shoulders, a bent and twisted torso), so the checks do not depend on how well the solver did.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.cage import (
    face_mirror_map,
    mirror_sample_map,
    point_transforms,
    posed_cage,
    refit_cage,
    surface_distances,
    unposed_cage,
)
from pipeline.core.rotations import matrix_to_quat, quat_from_axis_angle, quat_slerp, quat_to_matrix
from pipeline.core.subdivision import Subdivision
from pipeline.errors import InputError
from pipeline.specs.cage import CAGE_TEMPLATE, boundary_edges, load_cage, mirror_joint

MIRROR = np.array([-1.0, 1.0, 1.0])
# Two bent-elbow arm scans and a twisted one: with arm_11 alone (bent and twisted 130 degrees) the elbow's axis is
# not determined, and the solve may trade the bend for the forearm's twist (a nearly straight elbow twisted half a
# turn), a skeleton whose forearm then wrings the cage; arm_10 bends without the twist and fixes the elbow's
# axis. The twist's axis needs arm_03 (twisted, straight): without it the solve can put the forearm's axis across
# the forearm and bend arm_11 backwards, and the stage's Cauchy loss then flips a face of that pose.
SCANS = ("arm_03", "arm_10", "arm_11", "shoulder_02", "shoulder_08", "torso_03")

# Hand-set local rotations (axis in the parent's frame, degrees) on top of the bind pose.
EXTREME_POSES = {
    "elbow_130_twist_130": {"l_elbow": ((0, -1, 0), 130), "l_forearm": ((-1, 0, 0), 130), "l_wrist": ((0, 0, -1), -45)},
    "right_elbow_130_twist_-90": {"r_elbow": ((0, 1, 0), 130), "r_forearm": ((-1, 0, 0), -90),
                                  "r_wrist": ((0, 0, 1), 30)},
    "shoulder_raised": {"l_clavicle": ((0, 0, 1), 20), "l_shoulder": ((0, 0, 1), 60)},
    "shoulder_lowered": {"l_shoulder": ((0, 0, 1), -60)},
    "shoulder_forward": {"l_clavicle": ((0, 1, 0), -20), "l_shoulder": ((0, 1, 0), -60)},
    "torso_twisted_bent": {"base": ((1, 0, 0), 10), "waist": ((0, 1, 0), 30), "abdomen": ((0, 0, 1), 20)},
    "torso_flexed": {"waist": ((1, 0, 0), 30), "abdomen": ((1, 0, 0), 30)},
}


def _parents(joint_paths):
    names = [p.rsplit("/", 1)[-1] for p in joint_paths]
    return names, [names.index(p.rsplit("/", 2)[-2]) if "/" in p else -1 for p in joint_paths]


def pose_frames(joint_paths, bind, rotations):
    """World frames (J, 4, 4) of the skeleton with extra local rotations ``{joint: (axis, degrees)}``."""
    names, parents = _parents(joint_paths)
    frames = np.empty_like(bind)
    for j, name in enumerate(names):
        local = bind[j] if parents[j] < 0 else np.linalg.solve(bind[parents[j]], bind[j])
        turn = np.eye(4)
        if name in rotations:
            axis, degrees = rotations[name]
            turn[:3, :3] = quat_to_matrix(quat_from_axis_angle(axis, np.radians(degrees)))
        frames[j] = (local if parents[j] < 0 else frames[parents[j]] @ local) @ turn
    return frames


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from pipeline.builder import build
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("cage")
    synthesize(root / "session", "quick", seed=0, only=SCANS)
    reports = build(root / "session", root / "asset", stages=("ingest", "markers", "solve", "template"))
    assert reports[-1].stage == "template" and reports[-1].status == "ran"
    return root


@pytest.fixture(scope="module")
def cage(built):
    from pipeline.usd.cage import read_cage

    return read_cage(built / "asset" / "template" / "cage.usda")


@pytest.fixture(scope="module")
def rig(built):
    from pipeline.usd.skeleton import read_skeleton

    return read_skeleton(built / "asset" / "rig" / "skeleton.usda")


def test_rig_markers_reproduce_the_solve_residual(built, rig):
    """The rig layer round trip: its per-scan frames, local markers and skin blend weights (the solve stage's
    default marker model) put the markers where the solve did, to the report's residual. The markers are recomputed
    here with the mesh skinning kernel (:func:`pipeline.core.skinning.dual_quaternion`), not the solve's own."""
    import scipy.sparse as sp

    from pipeline.asset import checked_layout
    from pipeline.core.rotations import matrix_to_quat
    from pipeline.core.skinning import dual_quaternion
    from pipeline.session import load_session
    from pipeline.stages.solve import read_observations

    session = load_session(built / "session")
    obs, _ = read_observations(session, checked_layout(built / "asset", session.root))
    names = list(rig.joint_names)
    blend, skin_joints = rig.marker_blend, rig.marker_skin_joints
    assert rig.report.markers == "blended" and blend.shape == (len(rig.marker_labels), 3)
    assert blend.min() >= 0.0 and blend.sum(axis=1).max() <= 1.0 and blend.max() > 0.05
    index = {label: m for m, label in enumerate(rig.marker_labels)}
    rows = [index[label] for label in obs.labels]
    # Each marker's skin weights over all joints (its own gets the rest), and its point in the reference pose.
    weights = np.zeros((len(rows), len(names)))
    for i, r in enumerate(rows):
        weights[i, names.index(rig.marker_joints[r])] = 1.0 - blend[r].sum()
        for name, w in zip(skin_joints[r], blend[r], strict=True):
            weights[i, names.index(name)] += w
    bind = rig.bind
    joint = [names.index(rig.marker_joints[r]) for r in rows]
    rest = np.einsum("mij,mj->mi", bind[joint, :3, :3], rig.local_markers[rows]) + bind[joint, :3, 3]
    squares = []
    for s, scan in enumerate(obs.scans):
        motion = rig.poses[scan].frames @ np.linalg.inv(bind)  # (J, 4, 4): reference pose -> this scan
        posed = dual_quaternion(rest, sp.csr_array(weights), matrix_to_quat(motion[:, :3, :3]), motion[:, :3, 3])
        seen = np.isfinite(obs.positions[s, :, 0])
        squares += list(np.sum((posed[seen] - obs.positions[s, seen]) ** 2, axis=1))
    assert np.sqrt(np.mean(squares)) * 1000 == pytest.approx(rig.report.rms_mm, rel=1e-6)


def _subdivision(faces, n):
    return Subdivision(np.full(len(faces), 4), faces.ravel(), n)


def _all_poses(cage, rig):
    poses = {scan: pose.frames for scan, pose in rig.poses.items()}
    poses.update({name: pose_frames(cage.joint_paths, cage.bind, r) for name, r in EXTREME_POSES.items()})
    return poses


# ----------------------------------------------------------------------------------------------
# template


def test_template_is_a_watertight_all_quad_cage_open_only_where_designed():
    spec = load_cage()
    faces = spec.faces
    assert faces.shape == (98, 4) and spec.n_points == 108
    edges = np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    assert count.max() == 2  # manifold: no edge in three faces
    # Every edge with one face lies on the hips or the neck ring, and those rings are open all round.
    names = np.asarray(spec.point_names)
    boundary = uniq[count == 1]
    rings = {n.split(".")[0] for n in names[boundary.ravel()]}
    assert rings == {"hips", "neck"} and len(boundary) == 20
    assert all(names[a].split(".")[0] == names[b].split(".")[0] for a, b in boundary)
    # A sphere with two holes (torso open at the hips and neck, arms capped): Euler characteristic 0.
    assert spec.n_points - len(uniq) + len(faces) == 0
    # The arms are closed: no edge of an arm ring is open.
    arm = np.array([n.split(".")[0][2:] in ("deltoid", "upperarm", "elbow", "forearm", "wrist", "hand") for n in names])
    assert not arm[boundary].any()
    # Winding is consistent (each interior edge used once each way) and every face is tagged.
    directed = np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2)
    assert len({tuple(e) for e in directed.tolist()}) == len(directed)
    assert all(set(d) <= {"arm", "shoulder", "torso"} and d for d in spec.face_datasets)


def test_blended_frames_follow_the_paper():
    spec = load_cage()
    frame = dict(zip(spec.point_names, spec.point_frames, strict=True))
    assert frame["abdomen.fc"] == ("waist", "abdomen")  # halfway between lower and upper spine
    assert frame["waist.fc"] == ("base", "waist")
    assert frame["l_deltoid.tf"] == ("l_clavicle", "l_shoulder")
    assert frame["r_deltoid.tf"] == ("r_clavicle", "r_shoulder")
    assert frame["l_elbow.bb"] == ("l_shoulder", "l_elbow") and frame["l_forearm.bb"] == ("l_elbow", "l_forearm")
    assert frame["l_hand.tf"] == ("l_wrist",) and frame["chest.fc"] == ("abdomen",)
    assert all(len(f) in (1, 2) for f in spec.point_frames)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.replace('boundaries = ["hips", "neck"]', 'boundaries = ["hips"]'), "is open but not declared"),
    (lambda t: t.replace("skip = [2, 7]", "skip = [2]"), "not a valid manifold"),
    (lambda t: t.replace('name = "l_upperarm"\nside = "left"', 'name = "l_upperarm"\nside = "left"\ncolour = 1'),
     "unknown key 'colour'"),
    (lambda t: t.replace('{ name = "frc", dir = [-0.906, 0.0, 0.423], frame = ["r_clavicle"] }',
                         '{ name = "frc", dir = [-0.906, 0.0, 0.423], frame = ["abdomen"] }'), "mirrored frames"),
    (lambda t: t.replace('frame = ["waist", "abdomen"]', 'frame = ["waist", "abdomen", "base"]'),
     "one joint or two blended halfway"),
])
def test_template_errors_name_the_problem(tmp_path, edit, message):
    text = CAGE_TEMPLATE.read_text()
    changed = edit(text)
    assert changed != text
    path = tmp_path / "cage.toml"
    path.write_text(changed)
    with pytest.raises(InputError, match=message) as info:
        load_cage(path)
    assert str(path) in str(info.value)


# ----------------------------------------------------------------------------------------------
# mirror maps


def test_mirror_maps_are_involutions_that_mirror_the_reference_pose(cage):
    pm, fm = cage.point_mirror, cage.face_mirror
    assert (pm[pm] == np.arange(len(pm))).all() and (fm[fm] == np.arange(len(fm))).all()
    # In the reference (bind) pose each point is the x -> -x image of its mirror (float32 rounding only).
    assert np.abs(cage.points - cage.points[pm] * MIRROR).max() < 1e-6
    assert (face_mirror_map(cage.faces, pm) == fm).all()
    assert all(cage.face_datasets[f] == cage.face_datasets[fm[f]] for f in range(len(fm)))
    names = [p.rsplit("/", 1)[-1] for p in cage.joint_paths]
    frames = [{names[j] for j, w in zip(idx, wts, strict=True) if w > 0}
              for idx, wts in zip(cage.joint_indices, cage.joint_weights, strict=True)]
    assert all({mirror_joint(j) for j in frames[i]} == frames[pm[i]] for i in range(len(pm)))
    # The level-3 samples' map, built from the face grids, mirrors the limit surface too.
    sub = _subdivision(cage.faces, len(cage.points))
    sm = mirror_sample_map(sub, 3, pm, fm)
    x, _, _ = sub.limit(cage.points, 3)
    assert (sm[sm] == np.arange(len(sm))).all()
    assert np.abs(x - x[sm] * MIRROR).max() < 1e-6


# ----------------------------------------------------------------------------------------------
# posing


def _bake(cage_path, scans, extra_frames, joint_paths):
    """UsdSkel.BakeSkinning of the cage prim, one time sample per pose: the rig's scan animations, then hand-set
    poses authored as a SkelAnimation (local transforms from their world frames)."""
    from pxr import Gf, Usd, UsdSkel, Vt

    stage = Usd.Stage.Open(str(cage_path))
    stage.SetEditTarget(stage.GetSessionLayer())  # the bake's opinions never reach the file
    root = stage.GetDefaultPrim()
    skel = UsdSkel.Skeleton(root.GetChild("Skeleton"))
    anim = UsdSkel.Animation.Define(stage, root.GetPath().AppendChild("BakeTest"))
    anim.CreateJointsAttr(skel.GetJointsAttr().Get())
    translations, rotations, scales = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(), anim.CreateScalesAttr()
    _, parents = _parents(joint_paths)
    for t, scan in enumerate(scans):
        source = UsdSkel.Animation(root.GetChild("Animations").GetChild(scan))
        translations.Set(source.GetTranslationsAttr().Get(), t)
        rotations.Set(source.GetRotationsAttr().Get(), t)
        scales.Set(source.GetScalesAttr().Get(), t)
    for t, frames in enumerate(extra_frames, start=len(scans)):
        local = np.array([f if p < 0 else np.linalg.solve(frames[p], f) for f, p in zip(frames, parents, strict=True)])
        translations.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(local[:, :3, 3], np.float32)), t)
        quats = matrix_to_quat(local[:, :3, :3])
        rotations.Set(Vt.QuatfArray([Gf.Quatf(*q.tolist()) for q in quats]), t)
        scales.Set(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * len(frames)), t)
    UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().SetTargets([anim.GetPath()])
    assert UsdSkel.BakeSkinning(UsdSkel.Root(root), Gf.Interval(0, len(scans) + len(extra_frames) - 1))
    points = root.GetChild("cage").GetAttribute("points")
    return [np.asarray(points.Get(t), dtype=np.float64) for t in range(len(scans) + len(extra_frames))]


def _frame_blend_posing(cage, frames):
    """The other reading of "a frame halfway between two joints": slerp the two frames' rotations, average their
    origins, and carry the point rigidly with that frame. Not what UsdSkel (nor the paper's joint-centred frame) does.
    """
    def blended(f, a, b):
        out = np.eye(4)
        out[:3, :3] = quat_to_matrix(quat_slerp(matrix_to_quat(f[a, :3, :3]), matrix_to_quat(f[b, :3, :3]), 0.5))
        out[:3, 3] = 0.5 * (f[a, :3, 3] + f[b, :3, 3])
        return out

    out = np.empty_like(cage.points)
    for i, (idx, w) in enumerate(zip(cage.joint_indices, cage.joint_weights, strict=True)):
        m = frames[idx[0]] @ np.linalg.inv(cage.bind[idx[0]]) if w[1] == 0 else (
            blended(frames, *idx) @ np.linalg.inv(blended(cage.bind, *idx)))
        out[i] = m[:3, :3] @ cage.points[i] + m[:3, 3]
    return out


def test_posed_cage_equals_usdskel_bake_in_every_pose(built, cage, rig):
    scans = list(rig.scans)
    extreme = [pose_frames(cage.joint_paths, cage.bind, r) for r in EXTREME_POSES.values()]
    baked = _bake(built / "asset" / "template" / "cage.usda", scans, extreme, cage.joint_paths)
    frames = [rig.poses[s].frames for s in scans] + extreme
    ours = [posed_cage(cage.points, cage.joint_indices, cage.joint_weights, cage.bind, f) for f in frames]
    worst = max(np.abs(b - o).max() for b, o in zip(baked, ours, strict=True))
    print(f"posed cage vs UsdSkel.BakeSkinning over {len(frames)} poses: max {worst:.2e} m")
    assert worst < 1e-6
    # The frame-interpolation reading differs by centimetres once joints bend: DQS is the formulation to use.
    other = max(np.linalg.norm(_frame_blend_posing(cage, f) - b, axis=1).max()
                for f, b in zip(extreme, baked[len(scans):], strict=True))
    print(f"slerp-rotation + interpolated-origin frames vs UsdSkel: max {other * 1000:.1f} mm")
    assert other > 5e-3
    # In the bind pose nothing moves.
    assert np.abs(posed_cage(cage.points, cage.joint_indices, cage.joint_weights, cage.bind, cage.bind)
                  - cage.points).max() < 1e-12


def test_point_transforms_and_unposing_invert_posing(cage):
    frames = pose_frames(cage.joint_paths, cage.bind, EXTREME_POSES["elbow_130_twist_130"]
                         | EXTREME_POSES["torso_twisted_bent"])
    posed = posed_cage(cage.points, cage.joint_indices, cage.joint_weights, cage.bind, frames)
    t = point_transforms(cage.joint_indices, cage.joint_weights, cage.bind, frames)
    assert np.abs(np.einsum("nab,nb->na", t[:, :3, :3], cage.points) + t[:, :3, 3] - posed).max() < 1e-12
    rot = t[:, :3, :3]
    assert np.abs(np.einsum("nba,nbc->nac", rot, rot) - np.eye(3)).max() < 1e-12  # rigid
    assert np.abs(np.linalg.det(rot) - 1).max() < 1e-12
    back = unposed_cage(posed, cage.joint_indices, cage.joint_weights, cage.bind, frames)
    assert np.abs(back - cage.points).max() < 1e-12


# ----------------------------------------------------------------------------------------------
# geometry


def _capped(x, quads):
    """Triangles of the level-L quads plus a fan closing each boundary loop at its centroid."""
    tris = [quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]
    directed = np.stack([quads, np.roll(quads, -1, axis=1)], axis=2).reshape(-1, 2).tolist()
    present = {tuple(e) for e in directed}
    following = {a: b for a, b in directed if (b, a) not in present}
    points, seen = [x], set()
    for start in following:
        if start in seen:
            continue
        loop = [start]
        while following[loop[-1]] != start:
            loop.append(following[loop[-1]])
        seen.update(loop)
        centre = len(x) + len(points) - 1
        points.append(x[loop].mean(axis=0, keepdims=True))
        tris.append(np.array([[following[a], a, centre] for a in loop]))  # against the quads' boundary edges
    return np.concatenate(points), np.concatenate(tris)


def _winding_numbers(queries, vertices, triangles):
    """Generalised winding number of each query point (Jacobson et al. 2013): 1 inside a closed surface, 0 outside."""
    out = []
    for q in np.array_split(queries, max(1, len(queries) // 64)):
        a, b, c = (vertices[triangles[:, k]][None] - q[:, None] for k in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
        det = np.einsum("qti,qti->qt", a, np.cross(b, c))
        dots = (np.einsum("qti,qti->qt", a, b) * lc + np.einsum("qti,qti->qt", b, c) * la
                + np.einsum("qti,qti->qt", c, a) * lb)
        out.append(2 * np.arctan2(det, la * lb * lc + dots).sum(axis=1) / (4 * np.pi))
    return np.concatenate(out)


def test_no_flipped_faces_in_reference_scan_and_extreme_poses(cage, rig):
    sub = _subdivision(cage.faces, len(cage.points))
    boundary = np.array(sorted({v for e in boundary_edges(sub.faces(2)) for v in e}))
    # Level-1 vertices come first at level 2; their limit points are a coarse, even set of probes.
    probes = np.setdiff1d(np.arange(sub.vertex_count(1)), boundary)
    poses = {"reference": cage.bind} | _all_poses(cage, rig)
    for name, frames in poses.items():
        p = posed_cage(cage.points, cage.joint_indices, cage.joint_weights, cage.bind, frames)
        # Neighbour consistency: every level-3 quad turns the same way as the limit normals at its corners.
        x3, n3, q3 = sub.limit(p, 3)
        geometric = np.cross(x3[q3[:, 2]] - x3[q3[:, 0]], x3[q3[:, 3]] - x3[q3[:, 1]])
        assert (np.einsum("fi,fi->f", geometric, n3[q3].sum(axis=1)) > 0).all(), name
        # Outwards: 1 mm along the limit normal is outside the (capped) surface, 1 mm against it inside.
        # Checked in the reference pose only: in a deep crease (elbow bent 130 degrees) the surface
        # meets itself like the skin does, which is contact, not a flipped face (paper section 6).
        if name != "reference":
            continue
        x2, n2, q2 = sub.limit(p, 2)
        vertices, triangles = _capped(x2, q2)
        outside = _winding_numbers(x2[probes] + 1e-3 * n2[probes], vertices, triangles)
        inside = _winding_numbers(x2[probes] - 1e-3 * n2[probes], vertices, triangles)
        assert np.abs(outside).max() < 0.5 and inside.min() > 0.5, name


def test_limit_surface_lies_close_to_the_reference_scan(built, cage):
    from pipeline.usd.scans import read_scan_layer

    vertices, _, _, _ = read_scan_layer(built / "asset" / "scans" / "reference.usdc")
    sub = _subdivision(cage.faces, len(cage.points))
    distance, covered = surface_distances(sub, cage.points, vertices)
    d = distance[covered] * 1000
    median, p90 = float(np.median(d)), float(np.percentile(d, 90))
    print(f"reference scan to limit surface: median {median:.2f} mm, 90% {p90:.2f} mm, "
          f"{covered.mean():.1%} of scan points on the cage")
    assert median < 4.0 and p90 < 12.0
    assert covered.mean() > 0.7  # the head, neck and the scan's lower cut lie beyond the cage
    # The report describes the fit to the reference scan, before the refit to every scan (§4.3) moved it.
    fit_distance, fit_covered = surface_distances(sub, cage.fit_points, vertices)
    fit_median = float(np.median(fit_distance[fit_covered] * 1000))
    assert abs(cage.report["scanToSurfaceMedianMm"] - fit_median) < 0.1  # float32 points vs the stage's float64


def test_refit_reproduces_target_limit_positions(cage):
    sub = _subdivision(cage.faces, len(cage.points))
    limit0 = sub.limit_matrix(0)
    rng = np.random.default_rng(7)
    # In the bind pose: targets a few millimetres off the current limit points, one left as it is.
    targets = limit0 @ cage.points + rng.normal(0, 0.004, cage.points.shape)
    targets[5] = np.nan
    new = refit_cage(sub, cage.points, targets)
    reached = limit0 @ new
    assert np.abs(reached[np.arange(len(new)) != 5] - np.delete(targets, 5, axis=0)).max() < 1e-12
    assert np.abs(reached[5] - limit0[[5]] @ cage.points).max() < 1e-12
    # In an "average" pose (§4.3): pose, refit, bring back; posing the result hits the targets there.
    frames = pose_frames(cage.joint_paths, cage.bind, EXTREME_POSES["shoulder_raised"])
    posed = posed_cage(cage.points, cage.joint_indices, cage.joint_weights, cage.bind, frames)
    targets = limit0 @ posed + rng.normal(0, 0.004, posed.shape)
    rest = unposed_cage(refit_cage(sub, posed, targets), cage.joint_indices, cage.joint_weights, cage.bind, frames)
    again = posed_cage(rest, cage.joint_indices, cage.joint_weights, cage.bind, frames)
    assert np.abs(limit0 @ again - targets).max() < 1e-10


# ----------------------------------------------------------------------------------------------
# the layer, the stage, the picture


def test_cage_layer_is_a_valid_skinned_catmull_clark_mesh(built, cage):
    from pxr import Usd, UsdGeom, UsdSkel, UsdValidation

    from pipeline.formats.exr import AtlasLayout, face_corner_st

    path = built / "asset" / "template" / "cage.usda"
    stage = Usd.Stage.Open(str(path))
    root = stage.GetDefaultPrim()
    assert root.IsA(UsdSkel.Root) and root.GetChild("Skeleton").IsA(UsdSkel.Skeleton)  # through the reference
    mesh = UsdGeom.Mesh(root.GetChild("cage"))
    assert mesh.GetSubdivisionSchemeAttr().Get() == "catmullClark"
    assert mesh.GetInterpolateBoundaryAttr().Get() == "edgeAndCorner"
    assert mesh.GetFaceVaryingLinearInterpolationAttr().Get() == "all"
    ok, why = UsdGeom.Mesh.ValidateTopology(mesh.GetFaceVertexIndicesAttr().Get(), mesh.GetFaceVertexCountsAttr().Get(),
                                            len(cage.points))
    assert ok, why
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == "faceVarying"
    layout = AtlasLayout(len(cage.faces), cage.atlas_level, cage.atlas_gutter)
    assert np.abs(cage.st - face_corner_st(layout)).max() < 1e-6
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(root), Usd.PrimDefaultPredicate)
    query = cache.GetSkinningQuery(mesh.GetPrim())
    assert query.GetSkinningMethod() == "dualQuaternion"
    assert np.allclose(np.array(query.GetGeomBindTransform()), np.eye(4))
    assert UsdSkel.BindingAPI(mesh.GetPrim()).ValidateJointIndices(query.GetJointIndicesPrimvar().Get(),
                                                                   len(cage.joint_paths))[0]
    assert np.abs(cage.joint_weights.sum(axis=1) - 1).max() == 0
    assert set(np.unique(cage.joint_weights)) <= {0.0, 0.5, 1.0}
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    assert [e.GetMessage() for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error] == []
    # The file itself holds the reference, not a copy of the skeleton.
    text = path.read_text()
    assert "@../rig/skeleton.usda@</Rig>" in text and "def Skeleton" not in text


def test_template_stage_skips_when_current(built):
    from pipeline.builder import build

    (report,) = build(built / "session", built / "asset", stages=("template",))
    assert report.status == "skipped"


def test_cage_picture(built, tmp_path):
    from pipeline.formats.images import write_png
    from pipeline.pictures.cage import DATASET_COLOURS, NET_COLOUR, cage_picture

    image = cage_picture(built / "asset", "arm_11", "front", width=480)
    assert image.shape == (180, 480, 3) and image.dtype == np.uint8
    left, right = image[:, :240], image[:, 240:]
    net = (np.abs(image.astype(int) - NET_COLOUR).sum(axis=2) < 10)
    assert net[:, :240].sum() > 200 and net[:, 240:].sum() > 200  # the control net is drawn on both panels
    # The right panel shows data-set tints: blue-dominant torso pixels and green-dominant arm pixels.
    r, g, b = (right[..., k].astype(int) for k in range(3))
    assert ((b > r + 30) & (b > g)).sum() > 200 and ((g > r + 30) & (g > b + 20)).sum() > 50
    assert (np.abs(left.astype(int) - (236, 236, 236)).sum(axis=2) > 0).mean() > 0.1  # the scan is drawn
    write_png(tmp_path / "cage.png", image)
    assert DATASET_COLOURS.keys() == {"arm", "shoulder", "torso"}


def test_cli_renders_the_cage_over_a_scan(built, tmp_path):
    import subprocess
    import sys

    import OpenImageIO as oiio

    out = tmp_path / "cage.png"
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "render", str(built / "asset"), "--cage", "--scan",
                           "reference", "--width", "400", "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    image = oiio.ImageBuf(str(out)).get_pixels(oiio.UINT8)
    assert image.shape[1] == 400 and image.std() > 10  # a picture, not a blank canvas
