"""Eq. 3's solve: exact recovery on a known skeleton, locks, mirrors, both minimisers, robust loss,
input errors, IK with fixed kinematics, and a virtual session's skin markers."""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from pipeline.core import kinematics as kin
from pipeline.core.posesolve import LocalMarkers, MarkerObservations, SolveOptions, solve, solve_pose
from pipeline.core.rotations import quat_from_axis_angle, quat_to_matrix
from pipeline.errors import InputError
from pipeline.specs.skeleton import load_skeleton
from pipeline.synth.session import synthesize

RIGHT_ARM = ("r_clavicle", "r_shoulder", "r_elbow", "r_forearm", "r_wrist")
# Marker counts per joint, as on the virtual subject: none on the elbow's bend frame.
MARKERS_PER_JOINT = {"base": 5, "waist": 5, "abdomen": 6, "l_clavicle": 4, "l_shoulder": 5, "l_forearm": 5,
                     "l_wrist": 4}
TORSO_JOINTS = ("base", "waist")  # painted for torso scans only; the rest for arm and shoulder scans


@dataclass(frozen=True)
class Truth:
    """A known skeleton, poses and markers, generated with the model's own forward kinematics."""

    observations: MarkerObservations
    kinematics: kin.Kinematics
    poses: kin.Poses
    local: np.ndarray
    model: kin.KinematicModel
    blend: np.ndarray | None = None


def _gauge_fixed(model: kin.KinematicModel, glob: np.ndarray) -> np.ndarray:
    """Slide each axis joint along its axis to where the solver's gauge residual is zero."""
    glob = glob.copy()
    for _ in range(3):  # each residual depends on its own joint's translation only: one pass is exact
        kinematics = kin.kinematics_of(model, glob)
        r, _ = kin.gauge_residuals(model, glob)
        rows = [g[0] for g in sorted(set(model.global_joints))
                if model.trans_offset[g[0]] >= 0 and model.axis_offset[g[0]] >= 0]
        for residual, j in zip(r, rows, strict=True):
            a, p = kinematics.axes[j], model.parents[j]
            a_p = kinematics.axes[p] if model.kinds[p] == "axis" else np.zeros(3)
            slope = a @ a - (a @ a_p) ** 2
            glob[model.trans_offset[j]:model.trans_offset[j] + 3] -= residual / slope * a
    return glob


def _truth(seed: int = 0, datasets: tuple[str, ...] = ("arm",) * 4 + ("shoulder",) * 4 + ("torso",) * 3,
           noise: float = 0.0, scale: float = 1.0, still: tuple[str, ...] = (), paired: bool = False,
           blend: dict[str, tuple[float, ...]] | None = None, still_in: dict[str, tuple[int, ...]] | None = None,
           twist_on_hinge: bool = False) -> Truth:
    """``scale``: the true bone translations are the template's times this (plus 1 cm noise); ``still``: joints
    that turn in no scan; ``still_in``: joint -> the scans (indices, the reference is 0) where it stays at the
    reference pose; ``paired``: the midline joints' markers painted in mirror pairs (the first two of a
    joint, the next two, ...), declared in the observations; ``blend``: joint -> the skin blend weights of its
    markers on the joint's parent and children (:func:`pipeline.core.kinematics.skin_influences` order; None: rigid
    markers); ``twist_on_hinge``: the elbow twist's axis through the bend's hinge, as the template's
    ``translation_spread`` expects (else it is 1 cm off, like every bone's noise)."""
    spec = load_skeleton()
    model = kin.kinematic_model(spec)
    rng = np.random.default_rng(seed)
    template = kin.global_vector(model, kin.Kinematics(model.default_translations, model.default_axes))
    is_translation = np.array([".translation." in g for g in model.global_labels])
    glob = template * np.where(is_translation, scale, 1.0) + np.where(
        is_translation, rng.normal(scale=0.01, size=model.global_size), rng.normal(scale=0.1, size=model.global_size))
    if twist_on_hinge:
        twist = model.trans_offset[model.index("l_forearm")]
        glob[twist:twist + 3] = 0.0
    glob = _gauge_fixed(model, glob)
    kinematics = kin.kinematics_of(model, glob)

    datasets = ("reference", *datasets)
    s_count = len(datasets)
    rotations = np.tile([1.0, 0.0, 0.0, 0.0], (s_count, model.joint_count, 1))
    angles = np.zeros((s_count, model.joint_count))
    base = np.array([0.0, 1.0, 0.2]) + rng.normal(scale=0.05, size=(s_count, 3))
    for s, dataset in enumerate(datasets):
        if s:
            rotations[s, 0] = quat_from_axis_angle(rng.normal(size=3), rng.uniform(-0.3, 0.3))
        locked = spec.locked(dataset)
        for j, name in enumerate(model.names):
            if s == 0 or name in locked or name in still or model.kinds[j] not in ("quaternion", "axis"):
                continue
            if s in (still_in or {}).get(name, ()):
                continue
            if model.kinds[j] == "quaternion":
                rotations[s, j] = quat_from_axis_angle(rng.normal(size=3), rng.uniform(-0.6, 0.6))
            else:
                angles[s, j] = rng.uniform(-1.2, 1.2)
                rotations[s, j] = quat_from_axis_angle(kinematics.axes[j], angles[s, j])
    poses = kin.Poses(base, rotations, angles)

    joints = [j for j, n in MARKERS_PER_JOINT.items() for _ in range(n)]
    marker_joint = np.array([model.index(j) for j in joints])
    local = np.empty((len(joints), 3))
    for m, j in enumerate(marker_joint):
        child = np.flatnonzero(model.parents == j)
        along = 0.5 * kinematics.bone_translations[child[0]] if child.size else np.zeros(3)
        local[m] = along + rng.normal(scale=0.05, size=3)
    pairs = []
    if paired:
        for joint in ("base", "waist", "abdomen"):
            mine = [m for m, j in enumerate(joints) if j == joint]
            pairs += list(zip(mine[0:-1:2], mine[1::2], strict=False))
        for a, b in pairs:
            local[b] = local[a] * [-1.0, 1.0, 1.0]
    weights = None
    if blend is not None:
        weights = np.zeros(kin.skin_influences(model, marker_joint).shape)
        for m, j in enumerate(joints):
            shares = blend.get(j, ())
            weights[m, :len(shares)] = shares
    params = replace(kin.params_of(model, kinematics, poses, local), blend=weights)
    positions = kin.marker_positions(model, params, marker_joint)
    positions += rng.normal(scale=noise, size=positions.shape)
    torso = np.isin(joints, TORSO_JOINTS)
    abdomen = np.array(joints) == "abdomen"
    for s, dataset in enumerate(datasets):
        painted = np.ones(len(joints), dtype=bool) if dataset == "reference" else \
            (torso | abdomen) if dataset == "torso" else ~torso
        hidden = ~painted
        if s:  # one dropout per scan, from a joint that keeps at least four
            candidates = [m for m in np.flatnonzero(painted) if MARKERS_PER_JOINT[joints[m]] >= 5]
            hidden[rng.choice(candidates)] = True
        positions[s, hidden] = np.nan
    scans = tuple("reference" if d == "reference" else f"{d}_{s:02d}" for s, d in enumerate(datasets))
    obs = MarkerObservations(scans, datasets, tuple(f"M{m:02d}" for m in range(len(joints))), tuple(joints),
                             positions, 0, tuple(pairs))
    return Truth(obs, kinematics, poses, local, model, weights)


@pytest.fixture(scope="module")
def spec():
    return load_skeleton()


@pytest.fixture(scope="module")
def exact():
    return _truth()


@pytest.fixture(scope="module")
def exact_solution(spec, exact):
    return solve(spec, exact.observations, SolveOptions(bone_prior=0.0))


def _same_rotations(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference between rotation matrices of two quaternion arrays (sign-free)."""
    return float(np.abs(quat_to_matrix(a) - quat_to_matrix(b)).max())


def test_exact_markers_are_recovered(spec, exact, exact_solution):
    r = exact_solution
    assert r.converged and r.method == "lm"
    assert r.rms < 1e-9 and np.nanmax(r.residuals) < 1e-8
    np.testing.assert_allclose(r.local_markers.positions, exact.local, atol=1e-6)
    # The reference scan fixes the gauge completely (with the axis-slide gauge the truth was put in):
    # every solved bone translation and axis comes back, not just the marker positions.
    solved = [j for j in range(exact.model.joint_count) if exact.model.trans_offset[j] >= 0]
    np.testing.assert_allclose(r.kinematics.bone_translations[solved], exact.kinematics.bone_translations[solved],
                               atol=1e-6)
    axis_joints = np.flatnonzero(exact.model.axis_offset >= 0)
    np.testing.assert_allclose(r.kinematics.axes[axis_joints], exact.kinematics.axes[axis_joints], atol=1e-6)
    np.testing.assert_allclose(r.poses.base_translation, exact.poses.base_translation, atol=1e-6)
    assert _same_rotations(r.poses.rotations, exact.poses.rotations) < 1e-6
    np.testing.assert_allclose(r.poses.angles, exact.poses.angles, atol=1e-6)
    # Frames are the forward kinematics of the solved pose; the markers reproduce the observations.
    frames = kin.frames(exact.model.parents, r.kinematics, r.poses)
    np.testing.assert_allclose(r.frames, frames, atol=1e-12)
    assert r.frames.shape == (len(r.scans), len(r.joints), 4, 4)
    assert np.all(r.poses.rotations[..., 0] >= 0.0)


def test_locks_reference_and_mirrors_hold(spec, exact, exact_solution):
    r = exact_solution
    names = r.joints
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(r.poses.rotations[0], np.tile(identity, (len(names), 1)))  # base included
    assert np.all(r.poses.angles[0] == 0.0)
    for s, dataset in enumerate(exact.observations.datasets):
        for name in spec.locked(dataset):
            j = names.index(name)
            np.testing.assert_array_equal(r.poses.rotations[s, j], identity, err_msg=f"{dataset} {name}")
            assert r.poses.angles[s, j] == 0.0
    for name in RIGHT_ARM:
        assert np.all(r.poses.rotations[:, names.index(name)] == identity)
    mirror = kin.MIRROR
    for joint in spec.joints:
        if joint.mirror:
            j, o = names.index(joint.name), names.index(joint.mirror)
            np.testing.assert_array_equal(r.kinematics.bone_translations[j], mirror @ r.kinematics.bone_translations[o])
            np.testing.assert_array_equal(r.kinematics.axes[j], -mirror @ r.kinematics.axes[o])
    # Fixed translations stay at the template's.
    for name in ("waist", "l_hand", "r_hand"):
        np.testing.assert_array_equal(r.kinematics.bone_translations[names.index(name)],
                                      spec.joint(name).translation)


def test_a_far_template_does_not_bias_the_bones(spec):
    """A subject 10 % smaller than the template, exact markers, the default bone prior: the prior
    steers the first solve and is then re-centred and loosened, so the markers decide the bones."""
    small = _truth(seed=3, scale=0.9)
    solved = [j for j in range(small.model.joint_count) if small.model.trans_offset[j] >= 0]

    def error(result) -> float:
        return float(np.abs(result.kinematics.bone_translations[solved]
                            - small.kinematics.bone_translations[solved]).max())

    held = solve(spec, small.observations, SolveOptions(prior_rounds=0))
    free = solve(spec, small.observations)
    assert held.converged and free.converged
    assert error(held) > 0.005  # the template's pull, with the prior at the template
    assert error(free) < 5e-5 and free.rms < 1e-6


def test_the_prior_holds_only_what_the_markers_leave_open(spec):
    """A clavicle that turns in no scan leaves its centre anywhere along the arm's chain: the clavicle's and the
    shoulder's translations trade against each other and only their sum (where the shoulder turns) is decided.
    On a subject 10 % larger than the template the prior must hold only the split at the template's, and let the
    markers place the shoulder: holding each translation where it cannot be decided alone would hold both. The split
    is held at the template's scaled to the subject (the scale the decided bones give), not at its own size."""
    big = _truth(seed=4, scale=1.1, still=("l_clavicle",))
    model = big.model
    clavicle, shoulder = model.index("l_clavicle"), model.index("l_shoulder")

    def chain(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return t[clavicle] + t[shoulder], t[clavicle] - t[shoulder]

    result = solve(spec, big.observations)
    assert result.converged and result.rms < 1e-5
    true_sum, _ = chain(big.kinematics.bone_translations)
    solved_sum, solved_split = chain(result.kinematics.bone_translations)
    _, template_split = chain(model.default_translations)
    np.testing.assert_allclose(solved_sum, true_sum, atol=1e-4)  # the shoulder centre, where the markers put it
    size = float(solved_split @ template_split / (template_split @ template_split))
    np.testing.assert_allclose(solved_split, size * template_split, atol=1e-4)  # the rest, the template's shape
    assert abs(size - 1.1) < 0.03  # at the subject's size
    assert np.abs(true_sum - chain(model.default_translations)[0]).max() > 0.01  # the template alone is far off


def test_what_the_markers_leave_open_is_held_at_the_subjects_size(spec):
    """A subject a third larger than the template whose wrists turn in no scan: the hand's markers ride the forearm
    and the wrist's centre could be anywhere along it. The prior holds it where the template's is once scaled to
    the subject: a tall subject's forearm as long as his decided bones say, not the template's 25 cm
    (docs/solve-accuracy.md)."""
    tall = _truth(seed=6, scale=4 / 3, still=("l_wrist", "r_wrist"), noise=0.0005)
    wrist = tall.model.index("l_wrist")
    result = solve(spec, tall.observations)
    assert result.converged and result.rms < 0.001
    # Along the forearm (the template's x): across it the hinge's gauge and axis, which a still wrist leaves open.
    solved, true = result.kinematics.bone_translations[wrist, 0], tall.kinematics.bone_translations[wrist, 0]
    template = tall.model.default_translations[wrist, 0]
    assert abs(template - true) > 0.07  # the template's own forearm
    assert abs(solved - true) < 0.02  # the template at the subject's size (the truth has 1 cm of noise)


def test_the_subjects_scale_is_read_only_from_what_the_markers_decide():
    """The scale of the template along the decided directions (least squares), bounded; 1 where they hold too little
    of the template to say how large the subject is (a session of the reference scan alone decides one direction
    across the bones: read from it, the skeleton came out 10^9 m long)."""
    from pipeline.core.solveprior import SCALE_SHARE, SUBJECT_SCALES, subject_scale

    template = np.array([0.25, 0.27, 0.15, 0.2, 0.0, 0.001])
    solved = 1.3 * template + np.array([0.0, 0.0, 0.0, 0.0, 0.05, -0.2])  # the last two: the undecided ones
    decided = np.array([True, True, True, True, False, False])
    assert subject_scale(template, solved, decided) == pytest.approx(1.3, abs=1e-12)
    assert subject_scale(template, 3.0 * template, decided) == SUBJECT_SCALES[1]
    sideways = np.array([False, False, False, False, True, True])  # 1e-6 of the template's squared length
    assert float(template[sideways] @ template[sideways]) < SCALE_SHARE * float(template @ template)
    assert subject_scale(template, solved, sideways) == 1.0
    assert subject_scale(template, solved, np.zeros(6, dtype=bool)) == 1.0


@pytest.mark.parametrize("robust", [None, "cauchy"])
def test_both_methods_reach_the_same_minimum(spec, robust):
    truth = _truth(seed=2, datasets=("arm", "shoulder", "torso"), noise=0.001)  # small: L-BFGS-B is slow
    # One fixed objective (the prior at the template: no re-centred rounds, where L-BFGS-B crawls). With the Cauchy
    # loss, LM's steps carry the loss's own curvature and lengthen where the model falls short (the paper's minimiser
    # is the reference for where that objective's minimum is).
    lm = solve(spec, truth.observations, SolveOptions(method="lm", robust=robust, prior_rounds=0))
    lbfgsb = solve(spec, truth.observations, SolveOptions(method="lbfgsb", robust=robust, prior_rounds=0))
    assert lm.converged and lbfgsb.converged
    assert abs(lbfgsb.cost - lm.cost) <= 1e-5 * lm.cost
    if robust is None:  # (the Cauchy objective has minima of one cost that set aside different markers)
        assert 0.0005 < lm.rms < 0.002  # the noise, less what the fit absorbs
        np.testing.assert_allclose(lbfgsb.residuals, lm.residuals, atol=2e-5)
        np.testing.assert_allclose(lbfgsb.kinematics.bone_translations, lm.kinematics.bone_translations, atol=2e-4)
    assert lm.iterations < lbfgsb.iterations


def test_mirror_pairs_pin_the_midline(spec):
    """Markers painted in mirror pairs on the midline joints: with the pairs declared, the solved midline (the
    plane the right side mirrors the left through, the abdomen's x in the reference pose) is where the paint is
    symmetric, despite noise that moves it without them; both minimisers agree on the objective with the
    pairs' term (the LM normal equations and the L-BFGS-B gradient carry it alike)."""
    truth = _truth(seed=1, datasets=("arm", "shoulder") + ("torso",) * 3, noise=0.003, paired=True)
    obs = truth.observations
    assert len(obs.mirror_pairs) == 7
    true_x = kin.frames(truth.model.parents, truth.kinematics, truth.poses)[0, truth.model.index("abdomen"), 0, 3]

    def midline_error(result) -> float:
        return abs(result.frames[obs.reference, result.joints.index("abdomen"), 0, 3] - true_x)

    pinned = solve(spec, obs, SolveOptions(prior_rounds=0))
    free = solve(spec, replace(obs, mirror_pairs=()), SolveOptions(prior_rounds=0))
    # The noise moves the midline by millimetres without the pairs; with them it stays where the paint is symmetric.
    assert midline_error(pinned) < 0.2e-3 and midline_error(free) > 5e-3
    a, b = np.array(obs.mirror_pairs).T
    local = pinned.local_markers.positions
    asymmetry = np.abs(local[a] - local[b] * [-1.0, 1.0, 1.0]).max()
    assert asymmetry < 2e-3  # ten observations' worth: the noise leaves them a little apart
    lbfgsb = solve(spec, obs, SolveOptions(method="lbfgsb", prior_rounds=0))
    assert abs(lbfgsb.cost - pinned.cost) <= 1e-5 * pinned.cost
    np.testing.assert_allclose(lbfgsb.local_markers.positions, local, atol=2e-4)


BLENDED = {"l_forearm": (0.4,), "l_shoulder": (0.1,), "abdomen": (0.3,)}
"""Skin blend weights on the parent of the synthetic skin-like markers: a half-twisting forearm, a lagging shoulder
cap, a chest that follows the waist by a share."""
BLENDED_BOTH_WAYS = {**BLENDED, "l_shoulder": (0.1, 0.2), "waist": (0.2, 0.3)}
"""The same with children's shares too: an upper arm that follows the elbow, a waist between the pelvis and the
chest."""


def test_ik_with_blended_markers_recovers_the_poses(spec):
    """Markers that blend their joint's motion with the parent's and a child's: IK with the true weights recovers
    new poses exactly; the same markers taken as rigid leave millimetres."""
    truth = _truth(seed=4, blend=BLENDED_BOTH_WAYS)
    new = _truth(seed=5, datasets=("arm", "shoulder", "torso")).poses
    params = replace(kin.params_of(truth.model, truth.kinematics, new, truth.local), blend=truth.blend)
    marker_joint = np.array([truth.model.index(j) for j in truth.observations.joints])
    frames = kin.marker_positions(truth.model, params, marker_joint)[1:]  # every marker seen; skip the neutral pose
    expected = kin.poses_of(truth.model, params)
    labels, joints = truth.observations.labels, truth.observations.joints
    fit = solve_pose(spec, truth.kinematics, LocalMarkers(labels, joints, truth.local, truth.blend), frames)
    assert np.all(fit.residual < 1e-9)
    assert _same_rotations(fit.poses.rotations, expected.rotations[1:]) < 1e-6
    np.testing.assert_allclose(fit.poses.base_translation, expected.base_translation[1:], atol=1e-6)
    rigid = solve_pose(spec, truth.kinematics, LocalMarkers(labels, joints, truth.local), frames)
    assert rigid.residual.mean() > 3e-3, rigid.residual


def test_blended_solve_keeps_the_rigid_skeleton_and_fits_the_skin(spec):
    """``SolveOptions(blended=True)``: the skeleton is the rigid solve's (held while the weights are solved), the
    residual falls to a fraction, the weights come out near the truth's and stay in [0, 1] (0 in the padding
    columns); on rigid markers every weight stays at zero."""
    truth = _truth(seed=4, blend=BLENDED, twist_on_hinge=True)
    rigid = solve(spec, truth.observations)
    blended = solve(spec, truth.observations, SolveOptions(blended=True))
    assert rigid.local_markers.blend is None
    np.testing.assert_array_equal(blended.kinematics.bone_translations, rigid.kinematics.bone_translations)
    np.testing.assert_array_equal(blended.kinematics.axes, rigid.kinematics.axes)
    assert blended.rms < 0.5 * rigid.rms, (blended.rms, rigid.rms)
    weights = blended.local_markers.blend
    joints = np.array(truth.observations.joints)
    influence = kin.skin_influences(truth.model, np.array([truth.model.index(j) for j in joints]))
    own = np.array([truth.model.index(j) for j in joints])[:, None]
    assert weights.min() >= 0.0 and weights.max() <= 1.0 and (weights[influence == own] == 0.0).all()
    assert weights.sum(axis=1).max() <= 1.0
    # Near the truth's but below it: the skeleton they are solved on is the rigid solve's, which has taken up some
    # of the lag. The chest's are not recoverable and come out near 0: one weight shared by every
    # marker of a joint whose rotation is free in those scans is only a smaller rotation of it.
    for joint in ("l_forearm", "l_shoulder"):
        got = np.median(weights[joints == joint, 0])
        assert abs(got - BLENDED[joint][0]) < 0.07, (joint, weights[joints == joint])
    exact = solve(spec, _truth().observations, SolveOptions(blended=True))
    assert exact.local_markers.blend.max() < 1e-5 and exact.rms < 1e-6


def test_rotations_the_markers_do_not_need_are_held(spec):
    """Exact markers of a clavicle that stays at the reference pose in two shoulder scans and a wrist in one arm
    scan: with a tolerance far below any turn's effect, exactly those rotations are held, and everything is still
    recovered (the poses refitted with every rotation free)."""
    still = {"l_clavicle": (5, 6), "l_wrist": (2,)}
    truth = _truth(seed=3, still_in=still)
    result = solve(spec, truth.observations, SolveOptions(bone_prior=0.0, hold_tolerance=1e-4))
    scans = truth.observations.scans
    assert sorted(result.held) == sorted((scans[s], joint) for joint, where in still.items() for s in where)
    assert result.converged and result.rms < 1e-9
    np.testing.assert_allclose(result.kinematics.bone_translations, truth.kinematics.bone_translations, atol=1e-6)
    assert _same_rotations(result.poses.rotations, truth.poses.rotations) < 1e-6
    with pytest.raises(InputError, match="hold_tolerance"):
        SolveOptions(hold_tolerance=0.0)


def test_mirror_pairs_off_the_midline_are_input_errors(spec, exact):
    obs = exact.observations
    shoulder = [m for m, j in enumerate(obs.joints) if j == "l_shoulder"]
    waist = obs.joints.index("waist")
    for pairs, expected in (([(shoulder[0], shoulder[1])], "one midline joint"),
                            ([(shoulder[0], waist)], "one midline joint"),
                            ([(waist, waist)], "not its own mirror")):
        with pytest.raises(InputError, match=expected) as err:
            solve(spec, replace(obs, mirror_pairs=tuple(pairs)))
        assert obs.labels[pairs[0][0]] in str(err.value)


@pytest.mark.parametrize("loss", ["soft_l1", "cauchy"])
def test_robust_loss_flags_a_mislabelled_marker(spec, exact, loss):
    obs = exact.observations
    positions = obs.positions.copy()
    s = obs.scans.index("arm_02")
    m = next(m for m, j in enumerate(obs.joints) if j == "l_shoulder" and np.isfinite(positions[s, m, 0]))
    positions[s, m] += [0.024, 0.0, 0.032]  # the dot labelled m is a neighbour's, 4 cm away
    mislabelled = replace(obs, positions=positions)
    robust = solve(spec, mislabelled, SolveOptions(robust=loss, bone_prior=0.0))
    plain = solve(spec, mislabelled, SolveOptions(bone_prior=0.0))
    # The loss refines the least-squares fit, at that fit's RMS distance (no prior rounds here: the same fit).
    assert robust.robust_scale == pytest.approx(plain.rms, rel=1e-9)
    assert [(o.scan, o.label) for o in robust.outliers] == [("arm_02", obs.labels[m])]
    assert robust.outliers[0].distance > 0.035
    others, plain_others = robust.residuals.copy(), plain.residuals.copy()
    others[s, m] = plain_others[s, m] = np.nan
    assert np.nanmax(others) < 0.002  # the other markers fit almost as if the label were right
    assert np.nanmax(plain_others) > 3 * np.nanmax(others)  # least squares smears the error around


def test_underdetermined_joint_is_an_error_naming_joint_and_scans(spec, exact):
    obs = exact.observations
    positions = obs.positions.copy()
    wrist = [m for m, j in enumerate(obs.joints) if j == "l_wrist"]
    for scan in ("arm_01", "arm_03"):
        positions[obs.scans.index(scan), wrist[:2]] = np.nan  # 2 of 4 left
    short = replace(obs, positions=positions)
    with pytest.raises(InputError, match=re.escape("joint 'l_wrist': is free in data set 'arm' but fewer than 3 "
                                                   "markers on it or below it are seen in scans arm_01 (2 seen), "
                                                   "arm_03 (2 seen)")):
        solve(spec, short)
    locked = solve(spec, short, SolveOptions(underdetermined="lock", bone_prior=0.0))
    assert set(locked.underdetermined) == {("arm_01", "l_wrist"), ("arm_03", "l_wrist")}
    j = locked.joints.index("l_wrist")
    assert locked.poses.angles[obs.scans.index("arm_01"), j] == 0.0
    allowed = solve(spec, short, SolveOptions(underdetermined="allow", bone_prior=0.0))
    assert allowed.rms < 1e-8  # two markers still determine a single angle


def test_bad_observations_are_input_errors(spec, exact):
    obs = exact.observations
    positions = obs.positions.copy()
    positions[:, 3] = np.nan
    with pytest.raises(InputError, match="marker 'M03': is never seen in any scan"):
        solve(spec, replace(obs, positions=positions))
    with pytest.raises(InputError, match="no reference scan"):
        solve(spec, replace(obs, reference=len(obs.scans)))
    with pytest.raises(InputError, match="scan 'arm_01': data set 'legs' has no \\[locks\\] entry"):
        solve(spec, replace(obs, datasets=("reference", "legs", *obs.datasets[2:])))
    with pytest.raises(InputError, match="marker 'M00': rides on unknown joint 'pelvis'"):
        solve(spec, replace(obs, joints=("pelvis", *obs.joints[1:])))
    with pytest.raises(InputError, match=r"observations\.positions"):
        solve(spec, replace(obs, positions=positions[:, :-1]))
    with pytest.raises(InputError, match=r"solve\.method"):
        SolveOptions(method="newton")


@pytest.mark.parametrize("option", [{"robust": "l2"}, {"underdetermined": "guess"}, {"robust_scale": 0.0},
                                    {"outlier_threshold": -0.01}, {"min_markers": 0}, {"bone_prior": -1.0},
                                    {"prior_rounds": -1}, {"prior_decay": 0.0}, {"prior_tolerance": -1e-4},
                                    {"mirror_weight": -1.0}, {"blend_smoothing": -0.1}, {"blend_radius": 0.0},
                                    {"hold_tolerance": float("nan")}, {"max_iterations": 0}, {"max_seconds": 0.0}])
def test_bad_solve_options_are_input_errors_naming_the_option(option):
    (name, value), = option.items()
    with pytest.raises(InputError, match=rf"solve\.{name}\b"):
        SolveOptions(**{name: value})


def test_the_solve_stage_means_its_options_and_stamps_its_fields():
    """The stage's config: the solve it means (unknown marker models refused), and a provenance stamp of its four
    fields (plus the skin model's form when blended), so rigs solved before stay current."""
    from pipeline.stages.solve import SKIN_MODEL, SolveConfig

    assert SolveConfig().options() == SolveOptions(robust="cauchy", underdetermined="allow", blended=True,
                                                   hold_tolerance=0.003)
    rigid = SolveConfig(method="lbfgsb", robust=None, markers="rigid", hold_mm=None)
    assert rigid.options() == SolveOptions(method="lbfgsb", underdetermined="allow")
    assert SolveConfig().as_dict() == {"method": "lm", "robust": "cauchy", "markers": "blended", "hold_mm": 3.0,
                                       "skin": SKIN_MODEL}
    assert rigid.as_dict() == {"method": "lbfgsb", "robust": None, "markers": "rigid", "hold_mm": None}
    with pytest.raises(InputError, match=r"solve\.markers"):
        SolveConfig(markers="soft").options()


def test_solve_pose_with_fixed_kinematics(spec, exact, exact_solution):
    """New frames (held out of the solve) from their markers: exact, cold or warm, one or many."""
    frames = _truth(seed=5, datasets=("arm", "shoulder", "torso"))
    # Same skeleton and markers as `exact` (seed 0), new poses: rebuild their markers with exact's model.
    params = kin.params_of(exact.model, exact.kinematics, frames.poses, exact.local)
    marker_joint = np.array([exact.model.index(j) for j in exact.observations.joints])
    positions = kin.marker_positions(exact.model, params, marker_joint)[1:]  # skip the neutral pose
    expected = kin.poses_of(exact.model, params)
    positions[0, 7] = np.nan  # a marker lost in the first frame
    local = exact_solution.local_markers
    fit = solve_pose(spec, exact_solution.kinematics, local, positions)
    assert len(fit.poses) == 3 and np.all(fit.residual < 1e-9) and fit.locked == ()
    assert _same_rotations(fit.poses.rotations, expected.rotations[1:]) < 1e-6
    np.testing.assert_allclose(fit.poses.angles, expected.angles[1:], atol=1e-6)
    np.testing.assert_allclose(fit.poses.base_translation, expected.base_translation[1:], atol=1e-6)
    # Warm start from the previous frame, one frame at a time.
    warm = solve_pose(spec, exact_solution.kinematics, local, positions[1], initial=fit.poses.scan(0))
    assert warm.residual[0] < 1e-9
    assert _same_rotations(warm.poses.rotations[0], expected.rotations[2]) < 1e-6
    # A frame where nothing on the hand is seen: the wrist keeps its initial angle and is reported.
    blind = positions[1].copy()
    blind[[m for m, j in enumerate(local.joints) if j == "l_wrist"]] = np.nan
    held = solve_pose(spec, exact_solution.kinematics, local, blind, dataset="arm")
    assert held.locked == ((0, "l_wrist"),) and held.residual[0] < 1e-9
    assert held.poses.angles[0, local_index(spec, "l_wrist")] == 0.0
    with pytest.raises(InputError, match="frame_positions"):
        solve_pose(spec, exact_solution.kinematics, local, positions[:, :3])
    with pytest.raises(InputError, match="marker 'M00': rides on unknown joint"):
        solve_pose(spec, exact_solution.kinematics, replace(local, joints=("hip", *local.joints[1:])), blind)


def test_mirrored_twins_move_as_the_mirror_image(spec, exact, exact_solution):
    """A twin at the mirrored pose is the mirror image of its marker at the pose; IK with the twins seen finds
    the unscanned right arm, which the scanned side's markers alone leave where it was."""
    from pipeline.body.poses import mirror_pose
    from pipeline.core.posesolve import LocalMarkers, with_mirrored_twins

    local = exact_solution.local_markers
    named = LocalMarkers(tuple(("L" if j.startswith("l_") else "C") + f"{m:02d}" for m, j in enumerate(local.joints)),
                         local.joints, local.positions)
    both = with_mirrored_twins(named, spec)
    left = [m for m, j in enumerate(local.joints) if j.startswith("l_")]
    assert both.labels[len(local.labels):] == tuple("R" + named.labels[m][1:] for m in left)
    assert with_mirrored_twins(both, spec) == both  # twins are not twinned again
    names = list(spec.names)
    parents = np.array([-1 if j.parent is None else names.index(j.parent) for j in spec.joints])

    # The mirror of a whole pose is exact when the spine lies in the sagittal plane (x = 0).
    translations = exact_solution.kinematics.bone_translations.copy()
    translations[[j for j, n in enumerate(names) if not n.startswith(("l_", "r_"))], 0] = 0.0
    kinematics = kin.Kinematics(translations, exact_solution.kinematics.axes)

    def world(poses, markers):
        frames = kin.frames(parents, kinematics, poses)
        joint = np.array([names.index(j) for j in markers.joints])
        return np.einsum("fmab,mb->fma", frames[:, joint, :3, :3], markers.positions) + frames[:, joint][..., :3, 3]

    poses = exact.poses
    mirrored = mirror_pose(poses, names)
    twins = world(mirrored, both)[:, len(local.labels):]
    np.testing.assert_allclose(twins, world(poses, named)[:, left] * np.array([-1.0, 1.0, 1.0]), atol=1e-12)
    # A pose with the right arm raised: its markers (twins included) give it back; without the twins the right
    # arm is not driven and stays at the initial (zero) rotation.
    raised = replace(poses.scan(2), rotations=poses.scan(2).rotations.copy())
    raised.rotations[0, names.index("r_shoulder")] = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), -0.6)
    seen = world(raised, both)[0]
    fit = solve_pose(spec, kinematics, both, seen)
    assert fit.residual[0] < 1e-9 and fit.locked == ()
    assert _same_rotations(fit.poses.rotations, raised.rotations) < 1e-6
    scanned_only = solve_pose(spec, kinematics, local, seen[:len(local.labels)])
    assert np.allclose(scanned_only.poses.rotations[0, names.index("r_shoulder")], [1.0, 0.0, 0.0, 0.0])


def local_index(spec, name: str) -> int:
    return spec.names.index(name)


# ----------------------------------------------------------------------------------------------
# A virtual session: skin markers that slide over the body, as on a person.

NOISE = 0.0005


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("virtual") / "session"
    synthesize(root, "quick", seed=0)
    return root


def _session_observations(root: Path, rng: np.random.Generator) -> tuple[MarkerObservations, dict]:
    """The true positions of the visible markers plus Gaussian noise; markers never seen are dropped."""
    truth = json.loads((root / "truth" / "truth.json").read_text())
    with open(root / "markerset.toml", "rb") as handle:
        joint_of = {m["label"]: m["joint"] for m in tomllib.load(handle)["markers"]}
    scans = ["reference", *(s for s in truth["scans"] if s != "reference")]
    positions, centres = [], {}
    for scan in scans:
        with np.load(root / "truth" / "scans" / f"{scan}.npz") as data:
            p = data["markers"] + rng.normal(scale=NOISE, size=data["markers"].shape)
            p[~data["marker_visible"]] = np.nan
            positions.append(p)
            centres[scan] = dict(zip(truth["joint_names"], data["joint_centres"], strict=True))
    positions = np.array(positions)
    keep = np.isfinite(positions[..., 0]).any(axis=0)
    labels = tuple(label for label, k in zip(truth["marker_labels"], keep, strict=True) if k)
    obs = MarkerObservations(tuple(scans), tuple(truth["scans"][s]["dataset"] for s in scans), labels,
                             tuple(joint_of[label] for label in labels), positions[:, keep], 0)
    return obs, centres


def _rigid_reference_fit(obs: MarkerObservations) -> float:
    """RMS (metres) of the best rigid motion of each joint's markers from the reference scan to each
    scan (joints with three or more markers seen in both): the residual a perfect rigid segment would
    leave if the markers kept their reference-scan layout, a yardstick for how far the skin slides."""
    squares = []
    for s in range(1, len(obs.scans)):
        for joint in set(obs.joints):
            sel = np.array([j == joint for j in obs.joints]) & np.isfinite(obs.positions[s, :, 0]) \
                & np.isfinite(obs.positions[0, :, 0])
            if sel.sum() < 3:
                continue
            a, b = obs.positions[0, sel], obs.positions[s, sel]
            a, b = a - a.mean(axis=0), b - b.mean(axis=0)
            u, _, vt = np.linalg.svd(a.T @ b)
            rot = vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
            squares.append(np.sum((a @ rot.T - b) ** 2, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(squares))))


def test_virtual_session_skin_markers(spec, session, capsys):
    obs, centres = _session_observations(session, np.random.default_rng(0))
    joint_of = dict(zip(obs.labels, obs.joints, strict=True))
    spec_checked = load_skeleton(markers=joint_of)
    with pytest.raises(InputError, match=r"joint 'l_wrist': is free in data set '\w+' but fewer than 3 markers"):
        solve(spec_checked, obs)  # the hand is nearly hidden in a few scans
    result = solve(spec_checked, obs, SolveOptions(underdetermined="allow"))
    rigid = _rigid_reference_fit(obs)
    assert result.converged
    # Markers ride on skin that slides and bulges (DQS skinning, muscle correctives, a twist spread
    # over two bones, a spine bending at four joints): one free rigid body per joint and scan,
    # moving the reference scan's markers, leaves `rigid` (6-7 mm); the skeleton, one set of
    # kinematics and local markers for all scans, does no worse. A 2 mm RMS is out of reach of any
    # rigid-segment model of these markers (the torso alone leaves 7-8 mm).
    assert result.rms <= 1.05 * rigid
    assert result.residual_scan[0] < 0.003  # the reference scan (the neutral pose)
    frame = result.frames[0]

    def solved(a: str, b: str) -> float:
        return float(np.linalg.norm(frame[result.joints.index(b), :3, 3] - frame[result.joints.index(a), :3, 3]))

    def true(a: str, b: str) -> float:
        return float(np.linalg.norm(centres["reference"][b] - centres["reference"][a]))

    bones = {"clavicle": (("l_clavicle", "l_shoulder"), ("clavicle.L", "upperarm01.L")),
             "upper arm": (("l_shoulder", "l_elbow"), ("upperarm01.L", "lowerarm01.L")),
             "forearm": (("l_elbow", "l_wrist"), ("lowerarm01.L", "wrist.L"))}
    errors = {name: solved(*ours) - true(*theirs) for name, (ours, theirs) in bones.items()}
    elbow_error = np.linalg.norm(frame[result.joints.index("l_elbow"), :3, 3] - centres["reference"]["lowerarm01.L"])
    with capsys.disabled():
        print(f"\nvirtual quick session: {len(obs.scans)} scans, {len(obs.labels)} markers, "
              f"RMS {result.rms * 1000:.2f} mm (rigid fit per segment {rigid * 1000:.2f} mm), "
              f"{result.iterations} iterations, {result.seconds:.1f} s; bone length errors (mm): "
              + ", ".join(f"{k} {v * 1000:+.1f}" for k, v in errors.items())
              + f"; elbow centre {elbow_error * 1000:.1f} mm off")
    # Markers on skin that one joint carries and the re-centred bone prior: the arm's bones within a
    # few mm (docs/solve-accuracy.md). The clavicle's centre is weakly determined (four markers on
    # skin the spine carries as much as the clavicle, two girdle scans): 20-25 mm off along the bone.
    assert abs(errors["upper arm"]) < 0.005 and abs(errors["forearm"]) < 0.005 and abs(errors["clavicle"]) < 0.035
    assert elbow_error < 0.008


@pytest.fixture(scope="module")
def held_solve(session) -> tuple[MarkerObservations, dict, object]:
    """The virtual session's noisy true markers, their true joint centres, and their solve as the stage's rigid part
    does it (Cauchy loss, rotations the markers do not need held at 3 mm)."""
    obs, centres = _session_observations(session, np.random.default_rng(0))
    checked = load_skeleton(markers=dict(zip(obs.labels, obs.joints, strict=True)))
    return obs, centres, solve(checked, obs, SolveOptions(robust="cauchy", underdetermined="allow",
                                                          hold_tolerance=0.003))


def test_virtual_session_twists_the_forearm_about_the_elbow(held_solve):
    """The virtual subject's forearm twists about its bone, through the elbow and the wrist. Rigid markers on skin that
    takes a share of the twist put the solved axis off it without the template's translation_spread; the spread's
    prior of 1 mm keeps the axis on the hinge, and it then runs through both true centres (docs/solve-accuracy.md)."""
    _, centres, result = held_solve
    joints, frame = result.joints, result.frames[0]
    twist = joints.index("l_forearm")
    hinge_offset = result.kinematics.bone_translations[twist]
    origin = frame[twist, :3, 3]
    axis = frame[joints.index("l_elbow"), :3, :3] @ result.kinematics.axes[twist]
    elbow, wrist = centres["reference"]["lowerarm01.L"], centres["reference"]["wrist.L"]

    def off_axis(point: np.ndarray) -> float:
        d = point - origin
        return float(np.linalg.norm(d - (d @ axis) * axis))

    assert np.linalg.norm(hinge_offset) < 0.002
    assert off_axis(elbow) < 0.003 and off_axis(wrist) < 0.003
    assert np.degrees(np.arccos(abs(axis @ (wrist - elbow)) / np.linalg.norm(wrist - elbow))) < 1.5


# The virtual subject's pose parameters (truth.json) that turn each joint of the solve's skeleton.
TRUE_TURNS = {"l_clavicle": ("l_clavicle_elevation", "l_clavicle_protraction"),
              "l_shoulder": ("l_shoulder_abduction", "l_shoulder_flexion", "l_shoulder_rotation"),
              "l_elbow": ("l_elbow_bend",), "l_forearm": ("l_elbow_twist",), "l_wrist": ("l_wrist_flexion",)}


def test_virtual_session_holds_what_the_subject_held_still(session, held_solve):
    """The skin markers of the virtual session, solved as the stage does (Cauchy loss, rotations the markers do not
    need held at 3 mm): every held rotation is one the virtual subject held still, the clavicle is held in every
    scan where it stayed still, and the shoulder width is closer to the truth than with every rotation free."""
    obs, centres, result = held_solve
    poses = {s: p["pose"] for s, p in json.loads((session / "truth" / "truth.json").read_text())["scans"].items()}
    checked = load_skeleton(markers=dict(zip(obs.labels, obs.joints, strict=True)))
    free = solve(checked, obs, SolveOptions(robust="cauchy", underdetermined="allow"))
    width = {}
    for hold, solved_with in ((None, free), (0.003, result)):
        frame = solved_with.frames[0]
        solved = np.linalg.norm(frame[solved_with.joints.index("l_shoulder"), :3, 3]
                                - frame[solved_with.joints.index("r_shoulder"), :3, 3])
        true = centres["reference"]["upperarm01.L"] - centres["reference"]["upperarm01.R"]
        width[hold] = solved - np.linalg.norm(true)
    turned = [(s, j) for s, j in result.held if any(poses[s][k] != 0.0 for k in TRUE_TURNS[j])]
    assert not turned
    still_clavicle = [s for s, d in zip(obs.scans, obs.datasets, strict=True) if d in ("arm", "shoulder")
                      and not any(poses[s][k] for k in TRUE_TURNS["l_clavicle"])]
    assert sorted(s for s, j in result.held if j == "l_clavicle") == sorted(still_clavicle)
    # With every rotation free the still clavicle's turns widen the shoulders; the holds take most of that away
    # (docs/solve-accuracy.md).
    assert abs(width[0.003]) < 0.003 and abs(width[0.003]) < 0.6 * abs(width[None]), width


def test_a_template_with_every_translation_fixed_solves(spec, exact):
    """Every bone translation given (fixed at the truth's) and nothing global left but the axes, which the first solve
    holds: the solve still runs (a data set then shares no column in its first steps) and recovers the markers."""
    truth = exact.kinematics.bone_translations
    fixed = replace(spec, joints=tuple(replace(j, translation=tuple(float(x) for x in truth[i]), translation_fixed=True)
                                       if j.parent is not None else j for i, j in enumerate(spec.joints)))
    result = solve(fixed, exact.observations, SolveOptions(bone_prior=0.0))
    assert result.rms < 1e-6
    np.testing.assert_allclose(result.kinematics.bone_translations, truth, rtol=0, atol=1e-12)


def test_a_weight_the_scans_leave_open_follows_its_neighbours(spec):
    """A forearm marker seen only in the reference scan and one arm scan, which leave its weight open (one scan's
    three coordinates for its position and weight): the smoothing between neighbouring markers' weights gives it its
    neighbours' share of the elbow; without it the weight lands wherever that one scan's fit puts it."""
    truth = _truth(seed=4, blend=BLENDED)
    obs = truth.observations
    forearm = [m for m, j in enumerate(obs.joints) if j == "l_forearm"]
    positions = obs.positions.copy()
    positions[2:, forearm[0]] = np.nan  # the reference (scan 0) and arm scan 1 only
    obs = replace(obs, positions=positions)
    rest = {}
    for smoothing in (0.0, 1.0):
        result = solve(spec, obs, SolveOptions(blended=True, blend_smoothing=smoothing, blend_radius=0.5))
        rest[smoothing] = result.local_markers.blend[forearm, 0]
    assert abs(rest[1.0][0] - np.median(rest[1.0][1:])) < 0.05, rest
    assert abs(rest[0.0][0] - np.median(rest[0.0][1:])) > 0.15, rest


@pytest.mark.parametrize("loss", ["soft_l1", "huber", "cauchy", "arctan"])
def test_robust_losses_derivatives_match_finite_differences(loss):
    from pipeline.core.solveproblem import robust_loss

    z = np.array([0.01, 0.3, 0.7, 1.5, 4.0, 12.0])  # both sides of huber's kink at 1, away from it
    h = 1e-6
    _, d1, d2 = robust_loss(loss, z)
    up, down = robust_loss(loss, z + h), robust_loss(loss, z - h)
    np.testing.assert_allclose(d1, (up[0] - down[0]) / (2 * h), rtol=1e-7)
    np.testing.assert_allclose(d2, (up[1] - down[1]) / (2 * h), rtol=1e-6, atol=1e-9)


def test_loss_metric_carries_the_robust_losses_own_curvature():
    from pipeline.core import solveproblem

    rng = np.random.default_rng(3)
    scale = 0.004
    r = rng.normal(0.0, scale, (2, 5, 3))  # squared distances over the scale squared from ~0 to ~10
    z = np.sum(r * r, axis=-1) / scale ** 2
    _, d1, d2 = solveproblem.robust_loss("cauchy", z)
    terms = solveproblem.Terms(0.0, r, d1, 2.0 * z * d2 / d1, None, np.zeros(0), np.zeros((0, 0)), np.zeros((0, 3)),
                               None, np.zeros((0, 0)))
    metric, scaled = solveproblem.loss_metric(terms, exact_loss=True)
    # The gradient of each marker's cost 0.5 f^2 rho(|r|^2 / f^2) with respect to r is rho' r, exactly.
    np.testing.assert_allclose(np.einsum("smji,smj->smi", metric, scaled), d1[..., None] * r, rtol=1e-12)
    # Its Hessian rho' I + 2 rho'' r r^T / f^2, wherever the curvature along r stays above the floor.
    outer = r[..., :, None] * r[..., None, :]
    hessian = d1[..., None, None] * np.eye(3) + 2.0 * d2[..., None, None] * outer / scale ** 2
    kept = 1.0 + 2.0 * z * d2 / d1 >= solveproblem.CURVATURE_FLOOR
    assert kept.any() and (~kept).any()
    product = np.swapaxes(metric, -1, -2) @ metric
    np.testing.assert_allclose(product[kept], hessian[kept], atol=1e-12)
    # Past the floor, the curvature along r is the floor's, and across r it is still rho'.
    unit = r / np.linalg.norm(r, axis=-1, keepdims=True)
    along = np.einsum("smi,smij,smj->sm", unit, product, unit)
    np.testing.assert_allclose(along[~kept], solveproblem.CURVATURE_FLOOR * d1[~kept], rtol=1e-12)
    # Least squares, or the loss's weights held (IRLS): sqrt(rho') on every row.
    held, held_scaled = solveproblem.loss_metric(terms, exact_loss=False)
    np.testing.assert_allclose(held[..., 0, 0] ** 2, d1, rtol=1e-12)
    np.testing.assert_allclose(held_scaled, np.sqrt(d1)[..., None] * r, rtol=1e-12)
