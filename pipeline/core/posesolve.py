"""Kinematics and poses from marker positions: eq. 3 of §3.3 over all scans at once, and IK for new frames.

Pure numpy/scipy. :func:`solve` minimises

    sum_i sum_j  rho(|o_ij - c(m_j; q_i, k)|^2)        (eq. 3; rho the identity unless ``robust``)

over the per-scan poses ``q``, the global kinematics ``k`` and the local marker positions ``m``
(layout: :mod:`pipeline.core.kinematics`), skipping markers not seen in a scan. As in §3.3:

1. the reference scan's rotations are locked at zero (it is the frame of reference the other
   poses are measured from); its base rotation is locked at the identity, so the skeleton's axes
   are the scanner's (Y up, the subject facing +Z in the reference scan), and only its base
   translation is solved; rotations named by the skeleton's locks for each scan's data set are
   locked at zero too;
2. initial local marker positions come from the reference scan with a rough base transform (the
   default skeleton placed at the centroid of its markers); initial poses of the other scans
   from a joint-by-joint rigid fit to those markers (a closed form, so no local minimum is met
   from a far start);
3. the problem is solved with ``m`` locked, then again with ``m`` free (the paper's first
   convergence trick); markers not seen in the reference scan join in the second solve, placed
   where the first solve's poses put them. The first solve also holds the axis directions at the
   template's: with the reference scan's ``m`` and rough initial poses it would otherwise turn an
   axis to stand in for another (the wrist hinge taking the forearm's twist, measured on the
   virtual session: a minimum with 7 mm residual in the arm scans instead of 3.5 mm);
4. the weak bone prior (below) is re-centred on the solution and loosened, round by round, along
   the combinations of bone translations the markers pin to within :data:`PRIOR_SPREAD` (the
   eigen-directions of their curvature, each with its standard error, :func:`_prior_directions`), so
   the template's bone lengths decide only where the markers cannot, not where they merely decide
   weakly (docs/solve-accuracy.md: the shoulder centre sits in a valley so flat that the template
   pulled it 8 mm off on exact rigid markers); what the markers leave centimetres uncertain (one arm
   scan; how the shoulder's offset splits between the clavicle and the shoulder) stays at the template
   scaled to the subject (:func:`_subject_scale`: a tall subject's undecided forearm as long as his
   decided bones make it, not the template's). A translation the template gives a ``translation_spread`` has a prior
   of its own beside these rounds, never loosened (:func:`_spread_rows`: the elbow twist's axis on the bend's hinge);
5. DOFs are scaled (the second trick): metres by 1 m and radians by pi, so all range over about
   [-1, 1], then by the number of transforms each moves (per-scan DOFs) or that number times the
   number of scans (global DOFs).

Markers painted in mirror pairs on the midline joints (``MarkerObservations.mirror_pairs``) add a residual
that holds each pair's local positions near mirror images (``solve(mirror_weight=)``).

Skin-blended markers (``solve(blended=True)``, beyond the paper): once the skeleton is solved with rigid markers,
each marker's skin weights on its joint's parent, children and ``skin_follows`` (dual-quaternion blending,
:mod:`pipeline.core.kinematics`) are solved with the skeleton held, so IK follows skin that lags its bone;
:func:`solve_pose` uses the weights of the ``LocalMarkers`` it is given.

Two minimisers of the same objective: ``"lm"`` (default), Levenberg-Marquardt whose normal
equations exploit the block structure (each scan's rows touch only its own pose: the per-scan
blocks are eliminated with a Schur complement, leaving a dense system in ``k`` and ``m`` only);
``"lbfgsb"``, the paper's L-BFGS-B with the analytic gradient; ``"lbfgsb-fd"``, L-BFGS-B with
finite-difference gradients (a baseline for benchmarks only). Rotation vectors are re-centred on
their charts after every LM step and between the two solves. Under a robust loss LM's curvature carries the loss's
own second derivative along each marker's residual (Triggs' correction, :func:`_loss_metric`), and a step that
falls far short of the minimum along its line is lengthened (:func:`_longer_step`).

Single-axis joints may slide along their own axes without moving any marker (a gauge of eq. 3):
one extra residual per such joint (:func:`pipeline.core.kinematics.gauge_residuals`) picks the
point of the axis nearest to what it hangs from (the parent's origin, or the parent's axis line);
it vanishes at every minimum.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import scipy.optimize
from numpy.typing import NDArray
from scipy.linalg import null_space

from pipeline.core import kinematics as kin
from pipeline.core.kinematics import KinematicModel, Kinematics, Params, Poses
from pipeline.errors import InputError

if TYPE_CHECKING:
    from pipeline.specs.skeleton import SkeletonSpec

Array = NDArray[np.float64]
METHODS = ("lm", "lbfgsb", "lbfgsb-fd")
ROBUST_LOSSES = ("soft_l1", "huber", "cauchy", "arctan")
UNDERDETERMINED = ("error", "lock", "allow")
NO_PAIRS = np.zeros((0, 2), dtype=np.int64)
METRE_RANGE = 1.0
"""Metres per unit of a scaled translation DOF: a body fits in [-1, 1] m around its base."""
RADIAN_RANGE = np.pi
"""Radians per unit of a scaled angle or rotation-vector DOF."""
BLEND_PRIOR = 0.01
"""Metres of residual per unit of a marker's blend weight (:func:`solve` with ``blended``): a weak pull toward the
rigid marker, so a weight the scans do not decide (a joint that never turns) stays at zero."""
CURVATURE_FLOOR = 0.1
"""The least curvature a robust loss keeps along a residual in the LM steps (:func:`_loss_metric`), relative to
``rho'``: past the Cauchy loss's inflection (a marker more than one scale off) its curvature there is negative."""
LONG_STEP_GAIN = 1.5
"""An accepted LM step whose actual decrease is this many times the predicted one is tried longer
(:func:`_longer_step`)."""
LONG_STEP_LIMIT = 100.0
"""The longest multiple of an LM step :func:`_longer_step` tries."""
WEIGHT_FTOL = 1e-6
"""The weight step's stopping tolerance (:func:`solve` with ``blended``): relative decrease per iteration. Weights
meeting their bounds converge linearly; on the paper session's true markers 1e-8 took 200 iterations (45 s) for
0.0007 mm of residual over 1e-6's 26, and on its labelled markers both end at the same 1.886 mm."""
BLEND_SMOOTHING = 0.1
"""Metres of residual per unit difference between the blend weights of two markers of one joint at the same place
(:func:`solve` with ``blended``; it fades with their distance over :data:`BLEND_RADIUS`): skin weights vary
smoothly over the skin, so a marker the scans never saw turn (a forearm marker hidden in every twisted scan) takes
its neighbours' weights instead of the pull toward rigid."""
BLEND_RADIUS = 0.05
"""Metres: the distance over which neighbouring markers' blend weights are held alike (:data:`BLEND_SMOOTHING`)."""
MIRROR_WEIGHT = 10.0
"""The weight of each mirror pair's residual (:func:`solve`), as many marker observations' worth."""
HOLD_ITERATIONS = 20
"""LM iterations for each trial hold of a rotation (:func:`_held_still`); a rotation the markers do not need is held
from a fit that was near it already, and settles in 5-12."""
PRIOR_FLOOR = 0.01
"""The bone prior's weight never drops below this share of ``bone_prior`` in the re-centred rounds
(:func:`solve`)."""
SCALE_SHARE = 0.5
"""The least share of the template's squared bone length that the decided directions must hold for the subject's
scale to be read from them (:func:`_subject_scale`). Measured: 0.75-0.98 on the virtual sessions, 1e-28 on a session
of the reference scan alone."""
SUBJECT_SCALES = (0.5, 2.0)
"""The range of the subject's scale relative to the template (:func:`_subject_scale`): no adult is half or twice its
size (the virtual subjects: 0.75-1.24)."""
PRIOR_SPREAD = 0.01
"""Metres: the bone prior is loosened only along combinations of bone translations the markers leave at
most this uncertain (a standard error, :func:`_prior_directions`); along the others it stays at the
template scaled to the subject (:func:`_subject_scale`), full weight. Measured: the quick virtual session's arm and
shoulder bones have spreads of 2-9 mm, a session with a single arm scan centimetres to decimetres."""


@dataclass(frozen=True)
class MarkerObservations:
    """Observed marker positions of ``S`` scans and ``M`` markers, the input of :func:`solve`.

    ``scans (S)`` names, ``datasets (S)`` each scan's data set (a key of the skeleton's
    ``[locks]``), ``labels (M)`` marker labels, ``joints (M)`` the joint each marker rides on,
    ``positions (S, M, 3)`` float64 metres, NaN where a marker was not seen, ``reference`` the
    index of the reference scan. ``mirror_pairs``: ``(a, b)`` marker indices painted as mirror images of each
    other across the midline, both on one midline joint (the markerset's ``mirror``).
    """

    scans: tuple[str, ...]
    datasets: tuple[str, ...]
    labels: tuple[str, ...]
    joints: tuple[str, ...]
    positions: Array
    reference: int
    mirror_pairs: tuple[tuple[int, int], ...] = ()


@dataclass(frozen=True)
class LocalMarkers:
    """Each marker's position in its joint's frame: ``labels (M)``, ``joints (M)``, ``positions (M, 3)`` metres;
    ``blend (M, B)``: each marker's skin weights on its joint's parent, children and ``skin_follows``
    (:func:`pipeline.core.kinematics.skin_influences` order, :mod:`pipeline.core.kinematics`; None: rigid
    markers, the paper's)."""

    labels: tuple[str, ...]
    joints: tuple[str, ...]
    positions: Array
    blend: Array | None = None


def frames_in_order(labels: tuple[str, ...] | list[str], positions: Array, wanted: tuple[str, ...] | list[str]
                    ) -> Array:
    """Marker frames ``positions (..., L, 3)`` labelled ``labels (L)`` reordered to ``wanted (M)``:
    ``(..., M, 3)``, NaN for a wanted marker the frames do not have (unseen)."""
    pos = np.asarray(positions, dtype=np.float64)
    column = {label: m for m, label in enumerate(labels)}
    padded = np.concatenate([pos, np.full((*pos.shape[:-2], 1, 3), np.nan)], axis=-2)
    return padded[..., [column.get(label, len(column)) for label in wanted], :]


def mirror_gaps(local: Array, pairs: Array | tuple[tuple[int, int], ...]) -> Array:
    """``(Q, 3)`` metres: each mirror pair's ``m_a - diag(-1, 1, 1) m_b`` for local positions ``local (M, 3)`` and
    marker index pairs ``(Q, 2)``; zero where the pair is exactly symmetric about its joint's midline."""
    a, b = np.asarray(pairs, dtype=np.int64).reshape(-1, 2).T
    return local[a] - local[b] @ kin.MIRROR


def skin_joints(spec: SkeletonSpec, joints: tuple[str, ...] | list[str]) -> list[list[str]]:
    """For markers on ``joints (M)``, the names ``(M, B)`` of the joints their skin blend weights are on
    (:func:`pipeline.core.kinematics.skin_influences`: the joint's parent, its children, its ``skin_follows``, then
    padding with the marker's own joint)."""
    model = kin.kinematic_model(spec)
    table = kin.skin_influences(model, np.array([spec.names.index(j) for j in joints], dtype=np.int64))
    return [[spec.names[j] for j in row] for row in table]


def with_mirrored_twins(local: LocalMarkers, spec: SkeletonSpec) -> LocalMarkers:
    """``local`` followed by the mirror twin of each marker on a joint that another joint mirrors.

    A scanning session paints markers on the scanned (left) side only; a motion-capture actor wears them on
    both. The twin of ``LUPA01`` on ``l_shoulder`` is ``RUPA01`` (:func:`pipeline.specs.skeleton.twin_label`) on
    the joint that mirrors ``l_shoulder``, at the mirrored local position ``diag(-1, 1, 1) m``: the skeleton's
    right side is the left's mirror image (mirrored bone translations, rotations ``M R M``), so a twin sits at
    the mirror image of its marker whenever the pose is mirrored. Markers without a left label, on unmirrored
    joints, or whose twin label is already taken get no twin.
    """
    from pipeline.specs.skeleton import MIRROR_DIAGONAL, twin_label

    twin_joint = {j.mirror: j.name for j in spec.joints if j.mirror}
    taken = set(local.labels)
    rows = [(m, twin_label(label)) for m, label in enumerate(local.labels)]
    rows = [(m, t) for m, t in rows if t is not None and t not in taken and local.joints[m] in twin_joint]
    if not rows:
        return local
    index = np.array([m for m, _ in rows], dtype=np.int64)
    positions = np.asarray(local.positions, dtype=np.float64)
    blend = None if local.blend is None else np.concatenate([local.blend, local.blend[index]])
    return LocalMarkers(local.labels + tuple(t for _, t in rows),
                        local.joints + tuple(twin_joint[local.joints[m]] for m, _ in rows),
                        np.concatenate([positions, positions[index] * np.array(MIRROR_DIAGONAL)]), blend)


@dataclass(frozen=True)
class Outlier:
    """A marker in a scan whose residual distance (metres) exceeds the outlier threshold."""

    scan: str
    label: str
    distance: float


@dataclass(frozen=True)
class SolveResult:
    """Everything eq. 3's solve determines, and how well it fits.

    ``joints (J)`` and ``scans (S)`` give the order of the arrays. ``kinematics``: bone
    translations ``(J, 3)`` and axes ``(J, 3)``; ``poses``: base translations ``(S, 3)``, joint
    rotations ``(S, J, 4)`` (canonical quaternions) and axis angles ``(S, J)`` radians;
    ``local_markers``: ``(M, 3)`` metres in joint frames; ``frames (S, J, 4, 4)``: each joint's
    world frame in each scan. ``residuals (S, M)``: distance (metres) from each observed marker to
    its model position, NaN where not seen; ``residual_scan (S,)`` and ``residual_marker (M,)``:
    their RMS over the seen markers; ``rms``: over everything. ``outliers``: marker/scan pairs
    beyond the threshold, largest first; ``underdetermined``: (scan, joint) pairs with too few
    markers seen (locked at zero with ``underdetermined="lock"``, solved with ``"allow"``); ``held``: (scan, joint)
    pairs whose rotation the markers did not need, held at the reference pose while the skeleton was solved
    (``solve(hold_tolerance=)``).
    ``robust_scale``: the robust loss's scale (metres) as used, None for least squares. ``iterations``: every
    solve together;
    ``seconds``: wall time; ``cost``: the objective's final value (half eq. 3's sum, robust loss
    applied, plus the mirror pairs' and the gauge and bone-prior terms; after the ``blended`` step, whose
    kinematics are held, least squares plus the blend prior's and smoothing's instead of the gauge's and the bone
    prior's);
    ``converged``: every solve met its tolerances (not its iteration or time limits).
    """

    method: str
    robust: str | None
    robust_scale: float | None
    joints: tuple[str, ...]
    scans: tuple[str, ...]
    kinematics: Kinematics
    poses: Poses
    local_markers: LocalMarkers
    frames: Array
    residuals: Array
    residual_scan: Array
    residual_marker: Array
    rms: float
    outliers: tuple[Outlier, ...]
    underdetermined: tuple[tuple[str, str], ...]
    iterations: int
    seconds: float
    cost: float
    converged: bool
    held: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class PoseFit:
    """:func:`solve_pose`'s answer for ``F`` frames: ``poses`` (length ``F``), ``residual (F,)`` RMS
    metres over the seen markers, ``locked`` (frame, joint) pairs held at their initial value because
    no marker on or below the joint was seen, ``iterations``."""

    poses: Poses
    residual: Array
    locked: tuple[tuple[int, str], ...]
    iterations: int


# ----------------------------------------------------------------------------------------------
# The problem and its objective.

@dataclass(frozen=True)
class _Problem:
    """One least-squares problem: which terms count and which DOFs move (all arrays fixed)."""

    model: KinematicModel
    marker_joint: NDArray[np.int64]  # (M,)
    observed: Array  # (S, M, 3), 0 where not seen
    active: NDArray[np.bool_]  # (S, M) terms of the objective
    pose_free: NDArray[np.bool_]  # (S, P)
    marker_free: NDArray[np.bool_]  # (M,)
    solve_globals: bool
    pose_scale: Array  # (P,) metres or radians per scaled unit
    global_scale: Array  # (K,)
    local_scale: float
    robust: str | None
    robust_scale: float
    prior_target: Array  # (R,) metres: the bone prior's residual is prior_rows @ glob - prior_target
    prior_rows: Array  # (R, K) per metre (at first the template's translations, each on its own, on target)
    scan_groups: tuple[NDArray[np.int64], ...]  # scans that see the same markers (a data set's)
    # (Q, 2) markers whose local positions mirror each other: residual sqrt(mirror_weight) (m_a - X m_b)
    mirror_pairs: NDArray[np.int64] = field(default_factory=NO_PAIRS.copy)
    mirror_weight: float = 0.0
    # (M, B) the skin blend weights that are solved (None: params.blend is held, and no blend columns);
    # each weight w adds the residual blend_prior * w (metres), a weak pull toward the rigid marker.
    blend_free: NDArray[np.bool_] | None = None
    blend_prior: float = 0.0
    # (R, 2) markers of one joint near each other on the skin, and (R,) metres per unit weight: each pair adds the
    # residual smooth * (w_a - w_b) per shared weight, so a weight the scans leave open follows its neighbours'.
    blend_pairs: NDArray[np.int64] = field(default_factory=NO_PAIRS.copy)
    blend_smooth: Array = field(default_factory=lambda: np.zeros(0))


def _loss(name: str | None, z: Array) -> tuple[Array, Array, Array]:
    """``rho(z)``, ``rho'(z)`` and ``rho''(z)`` of scipy's robust losses (``z`` the squared distance over the scale
    squared)."""
    if name is None:
        return z, np.ones_like(z), np.zeros_like(z)
    if name == "soft_l1":
        s = np.sqrt(1.0 + z)
        return 2.0 * (s - 1.0), 1.0 / s, -0.5 / (s * s * s)
    if name == "huber":
        big = z > 1.0
        root = np.sqrt(np.where(big, z, 1.0))
        return (np.where(big, 2.0 * root - 1.0, z), np.where(big, 1.0 / root, 1.0),
                np.where(big, -0.5 / (root * root * root), 0.0))
    if name == "cauchy":
        return np.log1p(z), 1.0 / (1.0 + z), -1.0 / (1.0 + z) ** 2
    return np.arctan(z), 1.0 / (1.0 + z * z), -2.0 * z / (1.0 + z * z) ** 2  # arctan


@dataclass(frozen=True)
class _Terms:
    """The objective at one point: value, weighted residuals and (optionally) the Jacobian."""

    cost: float
    residual: Array  # (S, M, 3) model minus observed, 0 for inactive terms
    weight: Array  # (S, M) rho'(z), 0 for inactive terms
    bend: Array  # (S, M) 2 z rho''(z) / rho'(z): the loss's own curvature along each residual (0: least squares)
    jacobian: kin.MarkerJacobian | None
    side: Array  # (G,) residuals besides the markers: the gauge, then the bone prior
    side_jacobian: Array  # (G, K)
    mirror: Array  # (Q, 3) the mirror pairs' residuals, sqrt(weight) (m_a - X m_b), metres
    blend: Array | None  # (M, B) the blend weights the terms were evaluated at
    smooth: Array  # (R, B) the blend pairs' residuals, smooth (w_a - w_b), metres


def _terms(problem: _Problem, params: Params, jacobian: bool) -> _Terms:
    if jacobian:
        jac = kin.marker_jacobian(problem.model, params, problem.marker_joint, with_global=problem.solve_globals)
        positions = jac.positions
    else:
        jac = None
        positions = kin.marker_positions(problem.model, params, problem.marker_joint)
    residual = np.where(problem.active[..., None], positions - problem.observed, 0.0)
    f2 = problem.robust_scale ** 2 if problem.robust else 1.0
    z = np.sum(residual * residual, axis=-1) / f2
    rho, weight_all, curve = _loss(problem.robust, z)
    weight = np.where(problem.active, weight_all, 0.0)
    bend = np.where(problem.active, 2.0 * z * curve / weight_all, 0.0)  # rho' > 0 for every loss
    if problem.solve_globals:
        gauge, gauge_jac = kin.gauge_residuals(problem.model, params.glob)
        side = np.concatenate([gauge, problem.prior_rows @ params.glob - problem.prior_target])
        side_jac = np.vstack([gauge_jac, problem.prior_rows])
    else:
        side, side_jac = np.zeros(0), np.zeros((0, problem.model.global_size))
    mirror = np.sqrt(problem.mirror_weight) * mirror_gaps(params.local, problem.mirror_pairs)
    cost = 0.5 * f2 * float(np.sum(np.where(problem.active, rho, 0.0))) + 0.5 * float(side @ side) \
        + 0.5 * float(np.sum(mirror * mirror))
    smooth = np.zeros((0, 0))
    if problem.blend_free is not None and params.blend is not None:
        cost += 0.5 * problem.blend_prior ** 2 * float(np.sum(params.blend * params.blend))
        a, b = problem.blend_pairs.T  # one joint's markers: the same columns are solved for both, the others 0
        smooth = problem.blend_smooth[:, None] * (params.blend[a] - params.blend[b])
        cost += 0.5 * float(np.sum(smooth * smooth))
    return _Terms(cost, residual, weight, bend, jac, side, side_jac, mirror, params.blend, smooth)


def _marker_width(problem: _Problem) -> int:
    """Unknowns per free marker: its local position, and its blend weights where the weights are solved."""
    return 3 if problem.blend_free is None else 3 + problem.blend_free.shape[1]


def _moved(problem: _Problem, params: Params, d_pose: Array, d_glob: Array, d_local: Array) -> Params:
    """``params`` plus a step given in scaled units (locked DOFs do not move); ``d_local (M, L)``: local positions,
    then blend weights (:func:`_marker_width`), which stay in [0, 1] and sum to at most 1 (the own joint's share)."""
    pose = params.pose + np.where(problem.pose_free, d_pose * problem.pose_scale, 0.0)
    glob = params.glob + (d_glob * problem.global_scale if problem.solve_globals else 0.0)
    local = params.local + np.where(problem.marker_free[:, None], d_local[:, :3] * problem.local_scale, 0.0)
    blend = params.blend
    if problem.blend_free is not None and blend is not None:
        free = problem.marker_free[:, None] & problem.blend_free
        blend = np.clip(blend + np.where(free, d_local[:, 3:] * problem.local_scale, 0.0), 0.0, 1.0)
        blend = blend / np.maximum(blend.sum(axis=1, keepdims=True), 1.0)
    return Params(pose, glob, local, params.chart, blend)


def _recentred(model: KinematicModel, params: Params) -> Params:
    """The same point with every rotation vector folded into its chart (vectors back to zero)."""
    chart = params.chart.copy()
    pose = params.pose.copy()
    for j in np.flatnonzero(model.rot_size == 3):
        o = model.rot_offset[j]
        chart[:, j] = chart[:, j] @ kin.so3_exp(pose[:, o:o + 3])
        pose[:, o:o + 3] = 0.0
    return Params(pose, params.glob, params.local, chart, params.blend)


def _gradient(problem: _Problem, terms: _Terms) -> tuple[Array, Array, Array]:
    """Gradient of the cost in scaled units: per-scan ``(S, P)``, global ``(K,)``, local ``(M, L)``
    (:func:`_marker_width`)."""
    jac = terms.jacobian
    assert jac is not None
    wr = terms.residual * terms.weight[..., None]
    g_pose = np.einsum("smip,smi->sp", jac.d_pose, wr) * problem.pose_scale
    g_pose = np.where(problem.pose_free, g_pose, 0.0)
    if problem.solve_globals:
        g_glob = (np.einsum("smik,smi->k", jac.d_global, wr) + terms.side_jacobian.T @ terms.side) \
            * problem.global_scale
    else:
        g_glob = np.zeros(problem.model.global_size)
    g_local = np.einsum("smij,smi->mj", jac.d_local, wr)
    a, b = problem.mirror_pairs.T
    root = np.sqrt(problem.mirror_weight)
    np.add.at(g_local, a, root * terms.mirror)
    np.add.at(g_local, b, -root * terms.mirror @ kin.MIRROR)
    if problem.blend_free is not None:
        g_blend = np.einsum("smib,smi->mb", jac.d_blend, wr) + problem.blend_prior ** 2 * terms.blend
        a, b = problem.blend_pairs.T
        np.add.at(g_blend, a, problem.blend_smooth[:, None] * terms.smooth)
        np.add.at(g_blend, b, -problem.blend_smooth[:, None] * terms.smooth)
        g_local = np.hstack([g_local, np.where(problem.blend_free, g_blend, 0.0)])
    g_local = np.where(problem.marker_free[:, None], g_local * problem.local_scale, 0.0)
    return g_pose, g_glob, g_local


# ----------------------------------------------------------------------------------------------
# Levenberg-Marquardt on the block-sparse normal equations.

@dataclass(frozen=True)
class _Normal:
    """Gauss-Newton normal equations in scaled units, split into per-scan and shared blocks.

    ``u (S, P, P)`` and ``g_pose (S, P)``: each scan's own block (locked DOFs: identity row, zero
    gradient); ``w (S, P, G)``: scan-to-shared coupling; ``v (G, G)`` and ``g_shared (G,)``: the
    shared unknowns, global kinematics first, then the free markers' local positions. ``groups``:
    (scans, shared columns their rows touch) per group of scans: a data set sees only its own
    markers, so the Schur complement is summed group by group over those columns only.
    """

    u: Array
    g_pose: Array
    w: Array
    v: Array
    g_shared: Array
    groups: tuple[tuple[NDArray[np.int64], NDArray[np.int64]], ...]


def _loss_metric(terms: _Terms, exact_loss: bool) -> tuple[Array, Array]:
    """``(A (S, M, 3, 3) or (S, M, 1, 1), r' (S, M, 3))``: each marker's Jacobian rows become ``A J`` and its residual
    ``r'``, so that ``J^T A^T r'`` is the cost's gradient and ``J^T A^T A J`` the Gauss-Newton curvature.

    Least squares and ``exact_loss`` False: ``A = sqrt(rho')``, ``r' = sqrt(rho') r`` (iteratively reweighted least
    squares: the loss's weights held for the step). ``exact_loss``: Triggs' correction, the loss's own curvature
    along the residual too, ``A^T A = rho' I + 2 rho'' r r^T / f^2``; that direction's eigenvalue ``rho' (1 + bend)``
    is held at :data:`CURVATURE_FLOOR` of ``rho'`` or more (it is negative past a redescending loss's inflection),
    so ``A = sqrt(rho') (I + (beta - 1) u u^T)`` with ``u`` the residual's direction and ``r' = sqrt(rho') r / beta``.
    """
    root = np.sqrt(terms.weight)
    if not exact_loss or not np.any(terms.bend):
        return root[..., None, None], terms.residual * root[..., None]
    beta = np.sqrt(np.maximum(1.0 + terms.bend, CURVATURE_FLOOR))
    length = np.linalg.norm(terms.residual, axis=-1, keepdims=True)
    unit = terms.residual / np.where(length > 0.0, length, 1.0)
    along = unit[..., :, None] * unit[..., None, :]  # (S, M, 3, 3) the projection onto each residual's direction
    metric = root[..., None, None] * (np.eye(3) + (beta - 1.0)[..., None, None] * along)
    return metric, terms.residual * (root / beta)[..., None]


def _normal_equations(problem: _Problem, terms: _Terms, exact_loss: bool = False) -> _Normal:
    """The normal equations at ``terms`` (``exact_loss``: with the robust loss's curvature, :func:`_loss_metric`)."""
    jac = terms.jacobian
    assert jac is not None
    s_count, m_count = terms.weight.shape
    metric, rw = _loss_metric(terms, exact_loss)

    def lift(rows: Array, markers: NDArray[np.int64] | slice = slice(None)) -> Array:
        # Jacobian rows (S, M', 3, N) of the markers ``markers`` into the loss's metric.
        m = metric[:, markers]
        return m @ rows if m.shape[-1] == 3 else rows * m

    jq = lift(jac.d_pose * problem.pose_scale)
    jq = np.where(problem.pose_free[:, None, None, :], jq, 0.0)  # (S, M, 3, P)
    p = problem.model.pose_size
    jq2 = jq.reshape(s_count, 3 * m_count, p)
    r2 = rw.reshape(s_count, 3 * m_count)
    u = np.swapaxes(jq2, 1, 2) @ jq2
    g_pose = (np.swapaxes(jq2, 1, 2) @ r2[..., None])[..., 0]
    # Locked DOFs have zero columns in jq: an identity row keeps their step at zero.
    u[:, np.arange(p), np.arange(p)] += ~problem.pose_free

    blocks_w, grads = [], []
    k_count = problem.model.global_size if problem.solve_globals else 0
    free_m = np.flatnonzero(problem.marker_free)
    if k_count:
        jk = lift(jac.d_global * problem.global_scale)
        jk2 = jk.reshape(s_count, 3 * m_count, k_count)
        blocks_w.append(np.swapaxes(jq2, 1, 2) @ jk2)
        gj = terms.side_jacobian * problem.global_scale
        jk_flat = jk2.reshape(-1, k_count)
        grads.append(jk_flat.T @ r2.ravel() + gj.T @ terms.side)
    width = _marker_width(problem)
    if free_m.size:
        jm = lift(jac.d_local[:, free_m] * problem.local_scale, free_m)  # (S, F, 3, 3)
        if width > 3:  # the blend weights' columns (zero where a weight is held)
            jb = jac.d_blend[:, free_m] * np.where(problem.blend_free[free_m], problem.local_scale, 0.0)[:, None]
            jm = np.concatenate([jm, lift(jb, free_m)], axis=3)  # (S, F, 3, 3 + B)
        blocks_w.append(np.einsum("smip,smij->spmj", jq[:, free_m], jm, optimize=True)
                        .reshape(s_count, p, width * free_m.size))
        g_m = np.einsum("smij,smi->mj", jm, rw[:, free_m])
        if width > 3:
            g_m[:, 3:] += problem.blend_prior ** 2 * problem.local_scale * terms.blend[free_m]
        grads.append(g_m.ravel())
    g_count = k_count + width * free_m.size
    v = np.zeros((g_count, g_count))
    if k_count:
        v[:k_count, :k_count] = jk_flat.T @ jk_flat + gj.T @ gj
        # Held globals (scale 0) have zero columns: an identity row keeps their step at zero.
        v[np.arange(k_count), np.arange(k_count)] += problem.global_scale == 0.0
    if free_m.size:
        mm = np.einsum("smij,smil->mjl", jm, jm)
        if width > 3:
            # The prior on each weight; a held weight's zero column gets an identity row (its step stays zero).
            held = ~problem.blend_free[free_m]
            diagonal = np.arange(3, width)
            mm[:, diagonal, diagonal] += np.where(held, 1.0, problem.blend_prior ** 2 * problem.local_scale ** 2)
        for i in range(free_m.size):
            a = k_count + width * i
            v[a:a + width, a:a + width] = mm[i]
        if k_count:
            km = np.einsum("smik,smij->kmj", jk[:, free_m], jm, optimize=True).reshape(k_count, width * free_m.size)
            v[:k_count, k_count:] = km
            v[k_count:, :k_count] = km.T
    w = np.concatenate(blocks_w, axis=2) if blocks_w else np.zeros((s_count, p, 0))
    g_shared = np.concatenate(grads) if grads else np.zeros(0)
    _add_mirror_terms(problem, terms, free_m, k_count, v, g_shared)
    _add_smooth_terms(problem, terms, free_m, k_count, v, g_shared)
    columns = ((scans, np.flatnonzero(np.any(w[scans] != 0.0, axis=(0, 1)))) for scans in problem.scan_groups)
    # A group whose rows touch no shared column (nothing global solved, its markers held) adds nothing.
    return _Normal(u, g_pose, w, v, g_shared, tuple((scans, cols) for scans, cols in columns if cols.size))


def _local_columns(problem: _Problem, free_m: NDArray[np.int64], k_count: int) -> NDArray[np.int64]:
    """``(M,)``: the first shared column of each free marker's local block (-1 for a marker that is not free)."""
    column = np.full(len(problem.marker_joint), -1)
    column[free_m] = k_count + _marker_width(problem) * np.arange(free_m.size)
    return column


def _add_mirror_terms(problem: _Problem, terms: _Terms, free_m: NDArray[np.int64], k_count: int, v: Array,
                      g_shared: Array) -> None:
    """Add the mirror pairs' rows to the shared normal equations ``v`` and ``g_shared`` (in place).

    Each pair's residual ``sqrt(weight) (m_a - X m_b)`` couples two markers' local blocks and nothing else; a
    marker that is not free contributes no column (its position is a constant of the row).
    """
    column = _local_columns(problem, free_m, k_count)
    weight = problem.mirror_weight * problem.local_scale ** 2
    root = np.sqrt(problem.mirror_weight) * problem.local_scale
    for (a, b), r in zip(problem.mirror_pairs, terms.mirror, strict=True):
        ca, cb = column[a], column[b]
        if ca >= 0:
            v[ca:ca + 3, ca:ca + 3] += weight * np.eye(3)
            g_shared[ca:ca + 3] += root * r
        if cb >= 0:
            v[cb:cb + 3, cb:cb + 3] += weight * np.eye(3)
            g_shared[cb:cb + 3] -= root * (kin.MIRROR @ r)
        if ca >= 0 and cb >= 0:
            v[ca:ca + 3, cb:cb + 3] -= weight * kin.MIRROR
            v[cb:cb + 3, ca:ca + 3] -= weight * kin.MIRROR


def _add_smooth_terms(problem: _Problem, terms: _Terms, free_m: NDArray[np.int64], k_count: int, v: Array,
                      g_shared: Array) -> None:
    """Add the blend pairs' rows (``_Problem.blend_pairs``) to the shared normal equations (in place): each couples
    the same weight column of two markers' local blocks; a weight held in this step is a constant of the row."""
    if problem.blend_free is None or not len(problem.blend_pairs):
        return
    column = _local_columns(problem, free_m, k_count)
    offsets = 3 + np.arange(problem.blend_free.shape[1])
    # (M, B): each weight's shared column, -1 where the marker or the weight is held
    weight_column = np.where(problem.blend_free & (column[:, None] >= 0), column[:, None] + offsets, -1)
    for (a, b), smooth, r in zip(problem.blend_pairs, problem.blend_smooth, terms.smooth, strict=True):
        root = smooth * problem.local_scale
        ca, cb = weight_column[a], weight_column[b]
        for mine, other, sign in ((ca, cb, 1.0), (cb, ca, -1.0)):
            on = mine >= 0
            v[mine[on], mine[on]] += root ** 2
            g_shared[mine[on]] += sign * root * r[on]
            both = on & (other >= 0)
            v[mine[both], other[both]] -= root ** 2


def _schur_reduced(normal: _Normal, v: Array, u_inv: Array) -> Array:
    """``v - W^T U^-1 W`` ``(G, G)``: the shared block with every scan's own unknowns eliminated, ``u_inv (S, P, P)``
    the inverted per-scan blocks (damped, or a pseudo-inverse), summed group by group over the columns each group's
    rows touch (:class:`_Normal`)."""
    reduced = v.copy()
    for scans, cols in normal.groups:
        w_g = normal.w[scans][:, :, cols]
        reduced[np.ix_(cols, cols)] -= w_g.reshape(-1, cols.size).T @ (u_inv[scans] @ w_g).reshape(-1, cols.size)
    return reduced


def _damped_step(normal: _Normal, lam: float) -> tuple[Array, Array, float, float] | None:
    """Solve ``(H + lam D) d = -g`` by eliminating the per-scan blocks; ``D`` is Marquardt's diag(H).

    Returns the per-scan step ``(S, P)``, the shared step ``(G,)``, the predicted decrease of the cost and the
    gradient along the step ``g . d``; None when the system is numerically singular (the caller raises ``lam``).
    """
    p = normal.u.shape[1]
    diag_u = np.maximum(normal.u[:, np.arange(p), np.arange(p)], 1e-12)
    ud = normal.u.copy()
    ud[:, np.arange(p), np.arange(p)] += lam * diag_u
    diag_v = np.maximum(np.diag(normal.v), 1e-12) if normal.v.size else np.zeros(0)
    vd = normal.v + np.diag(lam * diag_v)
    g_count = normal.v.shape[0]
    # H + lam D is positive definite for lam > 0. The blocks are inverted outright (21 x 21 at most)
    # and the reduced system solved by LU: OpenBLAS's threaded Cholesky is 10-20x slower than its LU
    # at these sizes on shared cores (measured: 46 vs 2 ms for 435 x 435).
    try:
        u_inv = np.linalg.inv(ud)
        a_g = (u_inv @ normal.g_pose[..., None])[..., 0]
        if g_count:
            reduced = _schur_reduced(normal, vd, u_inv)
            rhs = -(normal.g_shared - normal.w.reshape(-1, g_count).T @ a_g.ravel())
            d_shared = np.linalg.solve(reduced, rhs)
        else:
            d_shared = np.zeros(0)
    except np.linalg.LinAlgError:
        return None
    if not (np.all(np.isfinite(d_shared)) and np.all(np.isfinite(a_g))):
        return None
    d_pose = -a_g - (u_inv @ (normal.w @ d_shared)[..., None])[..., 0]
    g_dot = float(np.sum(normal.g_pose * d_pose) + normal.g_shared @ d_shared)
    damping = float(np.sum(diag_u * d_pose * d_pose) + diag_v @ (d_shared * d_shared))
    return d_pose, d_shared, 0.5 * (lam * damping - g_dot), g_dot


def _marker_curvature(problem: _Problem, params: Params) -> tuple[Array, float]:
    """The marker term's Gauss-Newton curvature reduced to the globals ``(K, K)`` (scaled units),
    and the residual's RMS per coordinate (metres).

    Every scan's pose and every free local marker is eliminated, so a direction the poses or the
    markers' local positions can absorb has no curvature: the markers do not decide it.
    """
    data = replace(problem, prior_rows=np.zeros((0, problem.model.global_size)), prior_target=np.zeros(0))
    terms = _terms(data, params, jacobian=True)
    normal = _normal_equations(data, terms)
    k_count = problem.model.global_size
    u_inv = np.linalg.pinv(normal.u, hermitian=True)
    reduced = _schur_reduced(normal, normal.v, u_inv)
    h = reduced[:k_count, :k_count] - reduced[:k_count, k_count:] @ np.linalg.pinv(
        reduced[k_count:, k_count:], hermitian=True) @ reduced[k_count:, :k_count]
    sigma = float(np.sqrt(np.sum(terms.residual ** 2) / max(3 * int(problem.active.sum()), 1)))
    return h, sigma


def _prior_directions(problem: _Problem, params: Params, translation: NDArray[np.bool_], limit: float
                      ) -> tuple[Array, NDArray[np.bool_], float]:
    """``(V (K, T), decided (T,), sigma)``: orthonormal combinations of the ``T`` bone translation DOFs (columns of
    ``V``, unit in metres), whether the markers pin each to within ``limit`` metres, and the markers' RMS misfit per
    coordinate (metres).

    The marker term's curvature (:func:`_marker_curvature`, poses and local markers eliminated) is reduced to
    the translations by eliminating the axes too (they have no prior), and split into its eigen-directions:
    direction ``v`` with curvature ``lambda`` per square metre has the standard error ``sigma / sqrt(lambda)``
    (``sigma`` the residual's RMS per coordinate). The directions are independent, so each is judged on its
    own: two bones that trade against each other (the clavicle's and the shoulder's lateral offsets, whose sum
    the arm's rotation fixes) are decided in their sum and undecided in their difference. Exact markers leave
    no spread wherever they decide at all; a session with one arm scan leaves most of the arm centimetres
    uncertain.
    """
    h, sigma = _marker_curvature(problem, params)
    scale = problem.global_scale
    h = h / np.outer(scale, scale)  # per metre (or per radian of an axis' coordinates)
    t, a = np.flatnonzero(translation), np.flatnonzero(~translation)
    h_t = h[np.ix_(t, t)]
    if len(a):
        h_t = h_t - h[np.ix_(t, a)] @ np.linalg.pinv(h[np.ix_(a, a)], hermitian=True) @ h[np.ix_(a, t)]
    curvature, vectors = np.linalg.eigh(0.5 * (h_t + h_t.T))
    with np.errstate(divide="ignore", invalid="ignore"):
        spread = np.where(curvature > 0.0, sigma / np.sqrt(np.where(curvature > 0.0, curvature, 1.0)), np.inf)
    basis = np.zeros((problem.model.global_size, len(t)))
    basis[t] = vectors
    return basis, spread <= limit, sigma


def _spread_rows(spec: SkeletonSpec, model: KinematicModel) -> tuple[Array, Array]:
    """``(D (R, K), spread (R,))``: unit rows over the globals, one per direction of a solved bone translation the
    template gives a ``translation_spread`` (metres): all three of a joint's, or for an axis joint the two across its
    default axis (along it the slide is the gauge's, :func:`pipeline.core.kinematics.gauge_residuals`)."""
    rows, spreads = [], []
    for j, joint in enumerate(spec.joints):
        o = model.trans_offset[j]
        if joint.translation_spread is None or joint.mirror is not None or o < 0:
            continue
        directions = np.eye(3) if joint.axis is None else null_space(np.asarray(joint.axis, dtype=np.float64)[None])
        for d in directions.T:
            row = np.zeros(model.global_size)
            row[o:o + 3] = d
            rows.append(row)
            spreads.append(joint.translation_spread)
    return np.array(rows).reshape(-1, model.global_size), np.array(spreads)


def _subject_scale(template: Array, solved: Array, decided: NDArray[np.bool_]) -> float:
    """The scale of the template's skeleton that best matches the solution along the decided directions (least
    squares over ``template (T,)`` and ``solved (T,)``, coordinates in :func:`_prior_directions`' basis, metres),
    within :data:`SUBJECT_SCALES`. A subject a third taller than the template has bones about a third longer, the
    ones the markers leave undecided too: the prior pulls those toward the template at the subject's size, not its
    own. 1 where the decided directions hold less than :data:`SCALE_SHARE` of the template's squared length: they
    do not say how large the subject is (a session of the reference scan alone decides one direction, across the
    bones, and read from it the skeleton came out 10^9 m long)."""
    t, s = template[decided], solved[decided]
    held = float(t @ t)
    if held < SCALE_SHARE * float(template @ template):
        return 1.0
    return float(np.clip(float(t @ s) / held, *SUBJECT_SCALES))


def _split_shared(problem: _Problem, d_shared: Array) -> tuple[Array, Array]:
    k_count = problem.model.global_size if problem.solve_globals else 0
    width = _marker_width(problem)
    d_local = np.zeros((len(problem.marker_joint), width))
    d_local[problem.marker_free] = d_shared[k_count:].reshape(-1, width)
    return (d_shared[:k_count] if k_count else np.zeros(problem.model.global_size)), d_local


def _at_bounds_held(problem: _Problem, terms: _Terms) -> _Problem:
    """``problem`` with the blend weights that sit at 0 or 1 and that the gradient pushes further out held for one
    step (an active set): a Gauss-Newton step taken through them and clipped back would be one its quadratic model
    did not predict, and Levenberg-Marquardt would shrink every other unknown's step for it."""
    if problem.blend_free is None or terms.blend is None:
        return problem
    gradient = _gradient(problem, terms)[2][:, 3:]
    w = terms.blend
    pushed = ((w <= 0.0) & (gradient > 0.0)) | ((w >= 1.0) & (gradient < 0.0))
    return replace(problem, blend_free=problem.blend_free & ~pushed)


def _longer_step(problem: _Problem, step_problem: _Problem, params: Params, step: tuple[Array, Array, Array],
                 cost: float, g_dot: float, trial: Params, trial_cost: float) -> tuple[Params, float]:
    """``(params, cost)``: the accepted ``trial`` (``params`` plus ``step``) and its cost, or a longer multiple of the
    step (at most :data:`LONG_STEP_LIMIT`) where the cost is lower still (``g_dot``: the gradient along the step;
    ``cost``: the cost at ``params``).

    A gain near 2 says the Gauss-Newton model overstates the curvature along the step by far, so the step fell short
    of the minimum along its line: in a flat valley of skin markers the residuals' own second derivatives, which the
    model leaves out, are negative. The cost along the line, fitted by the parabola through ``cost``, ``g_dot`` and
    ``trial_cost``, says how far to go.
    """
    curve = 2.0 * (trial_cost - cost - g_dot)
    if not curve > 0.0:
        return trial, trial_cost
    scale = min(-g_dot / curve, LONG_STEP_LIMIT)
    if scale <= 1.0:
        return trial, trial_cost
    d_pose, d_glob, d_local = step
    far = _moved(step_problem, params, scale * d_pose, scale * d_glob, scale * d_local)
    far_cost = _terms(problem, far, jacobian=False).cost
    return (far, far_cost) if far_cost < trial_cost else (trial, trial_cost)


def _levenberg_marquardt(problem: _Problem, params: Params, max_iterations: int, deadline: float,
                         ftol: float = 1e-10, xtol: float = 1e-12) -> tuple[Params, int, bool]:
    """Minimise the problem's cost from ``params``; returns (params, iterations, converged).

    Stops when an accepted step lowers the cost by less than ``ftol`` times its value, or moves no
    scaled DOF by more than ``xtol``, or the cost is zero to rounding (converged); or at
    ``max_iterations`` or ``deadline`` (``time.perf_counter()`` seconds; not converged).
    """
    model = problem.model
    terms = _terms(problem, params, jacobian=True)
    lam, nu = 1e-3, 2.0
    for iteration in range(1, max_iterations + 1):
        step_problem = _at_bounds_held(problem, terms)
        normal = _normal_equations(step_problem, terms, exact_loss=True)
        while True:
            step = _damped_step(normal, lam)
            if step is None:
                lam, nu = lam * nu, nu * 2.0
                continue
            d_pose, d_shared, predicted, g_dot = step
            if predicted <= 1e-300 or terms.cost <= 1e-30:
                return params, iteration, True
            d_glob, d_local = _split_shared(step_problem, d_shared)
            trial = _moved(step_problem, params, d_pose, d_glob, d_local)
            trial_cost = _terms(problem, trial, jacobian=False).cost
            gain = (terms.cost - trial_cost) / predicted
            if gain > 0.0:
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
                nu = 2.0
                if gain > LONG_STEP_GAIN:
                    trial, trial_cost = _longer_step(problem, step_problem, params, (d_pose, d_glob, d_local),
                                                     terms.cost, g_dot, trial, trial_cost)
                break
            lam, nu = lam * nu, nu * 2.0
            if lam > 1e20:  # no descent left at rounding level
                return params, iteration, True
        decrease = terms.cost - trial_cost
        params = _recentred(model, trial)
        terms = _terms(problem, params, jacobian=True)
        biggest = max(np.abs(d_pose).max(initial=0.0), np.abs(d_shared).max(initial=0.0))
        if decrease <= ftol * terms.cost or biggest <= xtol:
            return params, iteration, True
        if time.perf_counter() > deadline:
            return params, iteration, False
    return params, max_iterations, False


def _held_still(problem: _Problem, params: Params, tolerance: float) -> tuple[_Problem, Params, NDArray[np.bool_]]:
    """The problem with each scan's rotations that its markers do not need held at the reference pose (zero).

    With the kinematics and local markers held, every scan's pose is refitted in least squares; then the joints are
    tried parents first, in all scans at once (the scans are independent): a joint's rotation in a scan is held
    where holding it, the rest of the scan's pose refitted, adds less than ``tolerance`` metres RMS over the seen
    markers it carries (on it or below it; at least one), on top of the holds already made. Returns the problem
    with the held DOFs locked, the refitted parameters, and the holds ``(S, J)`` bool.
    """
    model = problem.model
    ik = replace(problem, solve_globals=False, marker_free=np.zeros_like(problem.marker_free), robust=None)
    params, _, _ = _levenberg_marquardt(ik, params, 200, np.inf)

    def scan_squares(p: Params) -> Array:
        return np.sum(_terms(ik, p, jacobian=False).residual ** 2, axis=(1, 2))

    current = scan_squares(params)
    holds = np.zeros((len(current), model.joint_count), dtype=bool)
    for j in np.flatnonzero(model.rot_size[1:] > 0) + 1:  # the base's rotation places the scan: never held
        o, size = model.rot_offset[j], model.rot_size[j]
        free = ik.pose_free[:, o]
        if not free.any():
            continue
        pose_free = ik.pose_free.copy()
        pose_free[:, o:o + size] = False
        pose, chart = params.pose.copy(), params.chart.copy()
        pose[:, o:o + size] = 0.0
        chart[:, j] = np.eye(3)
        # A trial cut short only overstates what the hold adds: a scan whose fit is still moving after
        # HOLD_ITERATIONS needed the rotation (measured: a 130-degree elbow held took 153 iterations to settle).
        trial, _, _ = _levenberg_marquardt(replace(ik, pose_free=pose_free), replace(params, pose=pose, chart=chart),
                                           HOLD_ITERATIONS, np.inf)
        trial_squares = scan_squares(trial)
        carried = ik.active[:, model.below[j, problem.marker_joint]].sum(axis=1)
        # No marker it carries seen: no evidence either way, and nothing to hold it by (``underdetermined``).
        hold = free & (carried > 0) & (np.maximum(trial_squares - current, 0.0) <= tolerance ** 2 * carried)
        holds[hold, j] = True
        params = replace(params, pose=np.where(hold[:, None], trial.pose, params.pose),
                         chart=np.where(hold[:, None, None, None], trial.chart, params.chart))
        ik = replace(ik, pose_free=np.where(hold[:, None], pose_free, ik.pose_free))
        current = np.where(hold, trial_squares, current)
    return replace(problem, pose_free=ik.pose_free), params, holds


# ----------------------------------------------------------------------------------------------
# L-BFGS-B (the paper's minimiser).

def _lbfgsb(problem: _Problem, params: Params, max_iterations: int, deadline: float,
            numeric: bool) -> tuple[Params, int, bool]:
    """Minimise with scipy's L-BFGS-B over the free DOFs in scaled units; the analytic gradient unless
    ``numeric``. The objective is divided by its starting value so L-BFGS-B's tolerances, which
    are relative to max(|f|, 1), mean the same for any data."""
    free_pose = problem.pose_free
    free_local = np.broadcast_to(problem.marker_free[:, None], (len(problem.marker_joint), _marker_width(problem)))
    if problem.blend_free is not None:
        free_local = free_local.copy()
        free_local[:, 3:] &= problem.blend_free
    k_count = problem.model.global_size if problem.solve_globals else 0
    sizes = (int(free_pose.sum()), k_count, int(free_local.sum()))

    def unpack(y: Array) -> Params:
        d_pose = np.zeros_like(params.pose)
        d_pose[free_pose] = y[:sizes[0]]
        d_glob = np.zeros(problem.model.global_size)
        d_glob[:k_count] = y[sizes[0]:sizes[0] + k_count]
        d_local = np.zeros(free_local.shape)
        d_local[free_local] = y[sizes[0] + k_count:]
        return _moved(problem, params, d_pose, d_glob, d_local)

    scale = max(_terms(problem, params, jacobian=False).cost, 1e-300)

    def value_and_gradient(y: Array) -> tuple[float, Array]:
        terms = _terms(problem, unpack(y), jacobian=True)
        g_pose, g_glob, g_local = _gradient(problem, terms)
        grad = np.concatenate([g_pose[free_pose], g_glob[:k_count], g_local[free_local]])
        return terms.cost / scale, grad / scale

    def value(y: Array) -> float:
        return _terms(problem, unpack(y), jacobian=False).cost / scale

    def stop_at_deadline(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        if time.perf_counter() > deadline:
            raise StopIteration

    y0 = np.zeros(sum(sizes))
    options = {"maxiter": max_iterations, "maxfun": 50 * max_iterations, "ftol": 1e-15, "gtol": 1e-12,
               "maxcor": 30}
    if numeric:
        out = scipy.optimize.minimize(value, y0, jac="2-point", method="L-BFGS-B", options=options,
                                      callback=stop_at_deadline)
    else:
        out = scipy.optimize.minimize(value_and_gradient, y0, jac=True, method="L-BFGS-B", options=options,
                                      callback=stop_at_deadline)
    converged = bool(out.success) or "ABNORMAL" in str(out.message)  # line search stuck at rounding level
    return _recentred(problem.model, unpack(out.x)), int(out.nit), converged


def _minimise(method: str, problem: _Problem, params: Params, max_iterations: int, deadline: float,
              ftol: float) -> tuple[Params, int, bool]:
    if method == "lm":
        return _levenberg_marquardt(problem, params, max_iterations, deadline, ftol=ftol)
    return _lbfgsb(problem, params, max_iterations, deadline, numeric=method == "lbfgsb-fd")


# ----------------------------------------------------------------------------------------------
# Initial guesses: closed-form rigid fits, joint by joint.

def _kabsch(v: Array, u: Array) -> Array:
    """The rotation ``R (3, 3)`` minimising ``sum |R v_i - u_i|^2`` for ``v, u (N, 3)`` (about the origin)."""
    left, _, right_t = np.linalg.svd(v.T @ u)
    d = np.sign(np.linalg.det(right_t.T @ left.T)) or 1.0
    return right_t.T @ np.diag([1.0, 1.0, d]) @ left.T


def _group_roots(model: KinematicModel, free_joint: NDArray[np.bool_]) -> NDArray[np.int64]:
    """For each joint, the nearest joint at or above it whose rotation is free (the root counts)."""
    roots = np.zeros(model.joint_count, dtype=np.int64)
    for j in range(model.joint_count):
        roots[j] = j if j == 0 or free_joint[j] else roots[model.parents[j]]
    return roots


def _initial_pose(model: KinematicModel, glob: Array, local: Array, marker_joint: NDArray[np.int64],
                  observed: Array, seen: NDArray[np.bool_], pose_free: NDArray[np.bool_],
                  pose: Array, chart: Array) -> tuple[Array, Array]:
    """A pose for one scan by rigid fits from the base down, each joint to the markers it carries.

    ``observed (M, 3)`` with ``seen (M,)``; ``pose_free (P,)``; ``pose (P,)`` and ``chart (J, 3, 3)``
    the values to start from (kept for locked DOFs). Each free joint's rotation is fitted to the
    markers of its rigid group (the joints it carries through locked ones), or to every marker below
    it when the group has too few: Kabsch for the base and ball joints, the closed-form best angle
    for axis joints. Returns the new ``pose (P,)`` (rotation vectors zero) and ``chart (J, 3, 3)``.
    """
    pose, chart = pose.copy(), chart.copy()
    free_joint = np.array([model.rot_size[j] > 0 and bool(pose_free[model.rot_offset[j]])
                           for j in range(model.joint_count)])
    roots = _group_roots(model, free_joint)
    axes = kin.joint_axes(model, glob)[0]

    def frames_now() -> tuple[Array, Array, Array]:
        p = Params(pose[None], glob, local, chart[None])
        rot, origin = kin.joint_frames(model, p)
        return rot[0], origin[0], origin[0, marker_joint] + np.einsum("mij,mj->mi", rot[0, marker_joint], local)

    for j in range(model.joint_count):
        if not free_joint[j] and j != 0:
            continue
        rot, origin, where = frames_now()
        mine = seen & (roots[marker_joint] == j)
        need = 1 if model.rot_size[j] == 1 else 3
        if mine.sum() < need:
            mine = seen & model.below[j, marker_joint]
        if not mine.any():
            continue
        o = model.rot_offset[j]
        if j == 0:
            if free_joint[0] and mine.sum() >= 3:
                # Kabsch with translation: the base's rotation and origin together.
                centre_model, centre_obs = where[mine].mean(axis=0), observed[mine].mean(axis=0)
                delta = _kabsch(where[mine] - centre_model, observed[mine] - centre_obs)
                chart[0] = delta @ rot[0]
                pose[o:o + 3] = 0.0
                pose[kin.BASE_TRANSLATION] = centre_obs + delta @ (pose[kin.BASE_TRANSLATION] - centre_model)
            else:
                pose[kin.BASE_TRANSLATION] += (observed[mine] - where[mine]).mean(axis=0)
            continue
        parent_rot = rot[model.parents[j]]
        v = (where[mine] - origin[j]) @ rot[j]  # markers in the joint's frame: R_j^T (c - p_j)
        u = (observed[mine] - origin[j]) @ parent_rot  # observations in the parent's frame
        if model.rot_size[j] == 3:
            # v is in the frame after the current rotation L_j; fit the whole rotation afresh.
            current = parent_rot.T @ rot[j]
            chart[j] = _kabsch(v, u) if mine.sum() >= 2 else current
            pose[o:o + 3] = 0.0
        else:
            # The angle maximising sum u . R(a, theta) v, in closed form.
            a = axes[j]
            num = np.sum(np.cross(v, u) @ a)
            den = np.sum(np.einsum("ij,ij->i", v, u) - (v @ a) * (u @ a))
            if abs(num) + abs(den) > 0.0:
                pose[o] = np.arctan2(num, den)
    return pose, chart


# ----------------------------------------------------------------------------------------------
# solve: eq. 3 over all scans.

def _validated(spec: SkeletonSpec, obs: MarkerObservations) -> tuple[Array, NDArray[np.bool_]]:
    positions = np.asarray(obs.positions, dtype=np.float64)
    s_count, m_count = len(obs.scans), len(obs.labels)
    if positions.shape != (s_count, m_count, 3):
        raise InputError("observations.positions", f"expected shape ({s_count}, {m_count}, 3) for {s_count} scans "
                                                   f"and {m_count} markers, got {positions.shape}")
    if len(obs.datasets) != s_count or len(obs.joints) != m_count:
        raise InputError("observations", "need one data set per scan and one joint per marker")
    if s_count == 0 or m_count == 0:
        raise InputError("observations", "no scans or no markers")
    if not (isinstance(obs.reference, int | np.integer) and 0 <= obs.reference < s_count):
        raise InputError("observations.reference", f"no reference scan: index {obs.reference!r} is not one of the "
                                                   f"{s_count} scans (§3.3 needs a scan whose rotations are zero)")
    for labels, what in ((obs.scans, "scan"), (obs.labels, "marker")):
        if len(set(labels)) != len(labels):
            dup = next(x for x in labels if labels.count(x) > 1)
            raise InputError(f"{what} '{dup}'", f"the {what} is listed twice")
    names = spec.names
    for label, joint in zip(obs.labels, obs.joints, strict=True):
        if joint not in names:
            raise InputError(f"marker '{label}'", f"rides on unknown joint '{joint}' (joints: {', '.join(names)})")
    for scan, dataset in zip(obs.scans, obs.datasets, strict=True):
        if dataset not in spec.datasets:
            raise InputError(f"scan '{scan}'", f"data set '{dataset}' has no [locks] entry in {spec.source} "
                                               f"(declared: {', '.join(spec.datasets)})")
    seen = np.all(np.isfinite(positions), axis=-1)
    partly = np.any(np.isfinite(positions), axis=-1) & ~seen
    if partly.any():
        s, m = np.argwhere(partly)[0]
        raise InputError(f"scan '{obs.scans[s]}', marker '{obs.labels[m]}'", "position is partly NaN")
    if never := [obs.labels[m] for m in np.flatnonzero(~seen.any(axis=0))]:
        raise InputError(f"marker '{never[0]}'", f"is never seen in any scan ({len(never)} such markers: "
                                                 f"{', '.join(never[:8])})")
    return np.where(seen[..., None], positions, 0.0), seen


def _mirror_pairs(spec: SkeletonSpec, obs: MarkerObservations) -> NDArray[np.int64]:
    """``obs.mirror_pairs`` as a ``(Q, 2)`` array, checked: two different markers on one midline joint (a joint
    that is not one of a mirrored left/right pair), each in at most one pair."""
    pairs = np.array(obs.mirror_pairs, dtype=np.int64).reshape(-1, 2)
    sided = {j.name for j in spec.joints if j.mirror} | {j.mirror for j in spec.joints if j.mirror}
    used: set[int] = set()
    for a, b in pairs:
        label_a, label_b = obs.labels[a], obs.labels[b]
        if a == b or a in used or b in used:
            raise InputError(f"marker '{label_a}'", f"mirror pair with '{label_b}': a marker is in one pair at most, "
                                                    "and not its own mirror")
        if obs.joints[a] != obs.joints[b] or obs.joints[a] in sided:
            raise InputError(f"marker '{label_a}'", f"mirror pair with '{label_b}': both must ride on one midline "
                                                    f"joint (got '{obs.joints[a]}' and '{obs.joints[b]}')")
        used |= {int(a), int(b)}
    return pairs


def _pose_locks(model: KinematicModel, spec: SkeletonSpec, obs: MarkerObservations) -> NDArray[np.bool_]:
    """Free pose DOFs ``(S, P)``: data-set locks, and the reference scan's rotations (base included)."""
    free = np.ones((len(obs.scans), model.pose_size), dtype=bool)
    for s, dataset in enumerate(obs.datasets):
        locked = spec.locked(dataset)
        for j in np.flatnonzero(model.rot_size > 0):
            if model.names[j] in locked or s == obs.reference:
                o = model.rot_offset[j]
                free[s, o:o + model.rot_size[j]] = False
    return free


def _scaling(model: KinematicModel, s_count: int) -> tuple[Array, Array, float]:
    """§3.3's DOF scaling: range, then the transforms moved (times the scans, for globals)."""
    moved = model.below.sum(axis=1).astype(np.float64)  # transforms at and below each joint
    pose_scale = np.empty(model.pose_size)
    for i, j in enumerate(model.pose_joint):
        unit = METRE_RANGE if i < 3 else RADIAN_RANGE
        pose_scale[i] = unit / moved[j]
    global_scale = np.empty(model.global_size)
    for i, (group, label) in enumerate(zip(model.global_joints, model.global_labels, strict=True)):
        unit = METRE_RANGE if ".translation." in label else RADIAN_RANGE
        global_scale[i] = unit / (sum(moved[j] for j in group) * s_count)
    return pose_scale, global_scale, METRE_RANGE / s_count


def _underdetermined(model: KinematicModel, obs: MarkerObservations, seen: NDArray[np.bool_],
                     free: NDArray[np.bool_], marker_joint: NDArray[np.int64],
                     min_markers: int) -> dict[int, list[int]]:
    """joint -> scans where it is free but fewer than ``min_markers`` markers on or below it are seen."""
    out: dict[int, list[int]] = {}
    counts = seen.astype(np.int64) @ model.below[:, marker_joint].T.astype(np.int64)  # (S, J)
    for j in range(model.joint_count):
        if model.rot_size[j] == 0:
            continue
        o = model.rot_offset[j]
        scans = [s for s in range(len(obs.scans))
                 if counts[s, j] < min_markers and (free[s, o] or j == 0)]
        if scans:
            out[j] = scans
    return out


def _skin_neighbours(model: KinematicModel, params: Params, marker_joint: NDArray[np.int64], smoothing: float,
                     radius: float) -> tuple[NDArray[np.int64], Array]:
    """Pairs ``(R, 2)`` of markers on one joint within ``2 radius`` (metres) of each other at rest, and each pair's
    residual weight ``(R,)``, metres per unit weight: ``smoothing exp(-(d / radius)^2)``."""
    rest = kin.rest_origins(model, params.glob)[marker_joint] + params.local
    a, b = np.triu_indices(len(marker_joint), k=1)
    d = np.linalg.norm(rest[a] - rest[b], axis=1)
    near = (marker_joint[a] == marker_joint[b]) & (d < 2.0 * radius)
    pairs = np.stack([a[near], b[near]], axis=1).astype(np.int64)
    return pairs, smoothing * np.exp(-(d[near] / radius) ** 2)


def _skin_free(model: KinematicModel, marker_joint: NDArray[np.int64]) -> NDArray[np.bool_]:
    """``(M, B)``: the skin blend weights a solve can decide (:func:`pipeline.core.kinematics.skin_influences`):
    not a padding column, and not between two joints that turn together in every scan (a parent whose child
    never rotates, or a child that never rotates), where a weight would change nothing."""
    influence = kin.skin_influences(model, marker_joint)
    own = marker_joint[:, None]
    child = np.where(model.parents[influence] == own, influence, own)  # the lower joint of each pair
    return (influence != own) & (model.rot_size[child] > 0)


def solve(spec: SkeletonSpec, observations: MarkerObservations, method: str = "lm", robust: str | None = None,
          *, robust_scale: float | None = None, outlier_threshold: float = 0.02, min_markers: int = 3,
          underdetermined: str = "error", bone_prior: float = 1.0, prior_rounds: int = 8,
          prior_decay: float = 0.25, prior_tolerance: float = 1e-4, mirror_weight: float = MIRROR_WEIGHT,
          blended: bool = False, blend_smoothing: float = BLEND_SMOOTHING, blend_radius: float = BLEND_RADIUS,
          hold_tolerance: float | None = None, max_iterations: int | None = None, max_seconds: float | None = None
          ) -> SolveResult:
    """Solve eq. 3 for kinematics, poses and local marker positions over all scans (§3.3).

    ``method``: ``"lm"`` (block-sparse Levenberg-Marquardt), ``"lbfgsb"`` (L-BFGS-B, analytic
    gradient, the paper's) or ``"lbfgsb-fd"`` (finite-difference gradient, for benchmarks).
    ``robust``: None (least squares) or one of scipy's losses ``"soft_l1"``, ``"huber"``,
    ``"cauchy"``, ``"arctan"`` applied to each marker's distance with ``robust_scale`` metres
    (distances well below it count as squares; None: the least-squares fit's RMS marker distance).
    The loss refines a least-squares solve (both its steps, m locked then free) before the prior's rounds:
    started far from the answer, a robust loss would discount the very markers that have to pull a limb
    into place (measured: a small female's hand markers, and her forearm 69 mm long).
    ``outlier_threshold`` (metres): marker/scan pairs whose final distance exceeds it are reported.
    ``min_markers``: a joint whose rotation is free in a scan needs that many seen markers on it or below
    it; ``underdetermined="error"`` raises an
    InputError naming the joint and the scans; ``"lock"`` locks it at zero in those scans (§3.3's
    remedy, right when the subject held that joint neutral); ``"allow"`` solves it anyway (the
    damping keeps what the markers cannot see near its initial rigid fit). Both list the pairs in
    ``SolveResult.underdetermined``. ``bone_prior`` (metres of residual per metre): adds
    ``bone_prior * (t - t_template)`` for every solved bone translation component, a weak pull
    toward the template that only decides where the markers cannot (0 is eq. 3 exactly). With
    skin markers some joint centres sit in flat valleys of eq. 3: on the virtual paper session the
    clavicle's centre drifts 0.4 m for 0.6 % of the cost without it. Then ``prior_rounds`` times
    the prior along the combinations of bone translations the markers decide (:func:`_prior_directions`)
    is re-centred on the solution and its weight multiplied by ``prior_decay`` (never below
    :data:`PRIOR_FLOOR` times ``bone_prior``), and the solve resumed, until no bone
    translation moves more than ``prior_tolerance`` metres in a round: the template's lengths
    steer the first solve out of a far start, the markers decide the answer (0 rounds: the
    template's pull stays, 8 to 17 mm on the upper arm of the virtual subject); along the others the prior is
    re-centred on the template scaled to the subject (the scale the decided combinations give). In those rounds each
    template ``translation_spread`` ``s`` (:func:`_spread_rows`) adds ``sigma / s`` times the translation's miss from
    the template (``sigma`` the markers' RMS misfit per coordinate), never loosened: a standard error of ``s``.
    ``mirror_weight``: each of ``observations.mirror_pairs`` adds ``sqrt(mirror_weight) (m_a - diag(-1, 1, 1) m_b)`` to
    the objective (as many observations' worth), which puts the midline where the paint is symmetric (0: the pairs are
    ignored; docs/design.md). ``blended``: after all that, with the kinematics held, solve each marker's skin weights on
    its influences (:func:`pipeline.core.kinematics.skin_influences`; ``LocalMarkers.blend``) with the poses and local
    positions, under the weak pull :data:`BLEND_PRIOR` toward rigid and ``blend_smoothing`` (metres per unit weight,
    fading over ``blend_radius`` metres) toward the weights of the same joint's markers nearby, in least squares (the
    robust loss kept lagging skin off the joint centres; with the skeleton held, the weights are what should explain
    it): the skeleton is the rigid model's, the markers follow the skin better for IK (False: eq. 3's rigid markers
    throughout). ``hold_tolerance`` (metres, None: off): once the skeleton is solved, each scan's rotations that its
    markers do not need are held at the reference pose (:func:`_held_still`: holding one adds less than this RMS over
    the markers it carries) and the skeleton solved again; then, the skeleton held, the poses are refitted with every
    rotation free (in the blended step, or on their own). The held pairs are listed in ``SolveResult.held``. A rotation
    the markers cannot tell from the skin's lag is otherwise where the rigid model puts that lag, and the joint centres
    follow it (measured: a still clavicle turned 12 degrees about its length, the shoulder 2.6 mm lateral;
    docs/solve-accuracy.md, session 10). ``max_iterations`` per solve (default 200 for LM, 20000 for L-BFGS-B) and
    ``max_seconds`` (both solves together) bound the work; hitting either leaves ``converged`` false.

    InputErrors: no reference scan, a marker never seen, a marker on an unknown joint, a scan
    whose data set has no locks, an underdetermined joint (see above), a mirror pair that is not two markers on
    one midline joint.
    """
    start = time.perf_counter()
    if method not in METHODS:
        raise InputError("solve.method", f"unknown method '{method}' (known: {', '.join(METHODS)})")
    if robust is not None and robust not in ROBUST_LOSSES:
        raise InputError("solve.robust", f"unknown robust loss '{robust}' (known: {', '.join(ROBUST_LOSSES)})")
    if underdetermined not in UNDERDETERMINED:
        raise InputError("solve.underdetermined", f"expected one of {', '.join(UNDERDETERMINED)}")
    if (robust_scale is not None and not robust_scale > 0) or not outlier_threshold > 0:
        raise InputError("solve", "robust_scale and outlier_threshold must be positive metres")
    if not mirror_weight >= 0:
        raise InputError("solve.mirror_weight", f"must be zero or positive (got {mirror_weight})")
    if hold_tolerance is not None and not hold_tolerance > 0:
        raise InputError("solve.hold_tolerance", f"must be positive metres, or None (got {hold_tolerance})")
    observed, seen = _validated(spec, observations)
    obs = observations
    s_count, m_count = seen.shape
    names = spec.names
    marker_joint = np.array([names.index(j) for j in obs.joints], dtype=np.int64)
    deadline = start + (max_seconds if max_seconds is not None else np.inf)
    iterations_cap = max_iterations or (200 if method == "lm" else 20000)

    # Which rotations are solved at all: free in some scan. The model gets DOFs only for those.
    full = kin.kinematic_model(spec)
    free_full = _pose_locks(full, spec, obs)
    flagged: list[tuple[str, str]] = []
    for j, scans in _underdetermined(full, obs, seen, free_full, marker_joint, min_markers).items():
        joint = names[j]
        if underdetermined == "error" or j == 0:
            dataset = obs.datasets[scans[0]]
            scans = [s for s in scans if obs.datasets[s] == dataset]
            shown = ", ".join(f"{obs.scans[s]} ({int(seen[s][full.below[j, marker_joint]].sum())} seen)"
                              for s in scans[:6])
            more = f" and {len(scans) - 6} more" if len(scans) > 6 else ""
            raise InputError(f"joint '{joint}'", f"is free in data set '{dataset}' but fewer than {min_markers} "
                                                 f"markers on it or below it are seen in scans {shown}{more}")
        if underdetermined == "lock":
            o = full.rot_offset[j]
            free_full[scans, o:o + full.rot_size[j]] = False
        flagged += [(obs.scans[s], joint) for s in scans]
    rotating = frozenset(names[j] for j in range(full.joint_count)
                         if j > 0 and full.rot_size[j] and free_full[:, full.rot_offset[j]].any())
    model = kin.kinematic_model(spec, rotating=rotating, observed=frozenset(obs.joints))
    pose_free = _pose_locks(model, spec, obs)
    for j in np.flatnonzero(model.rot_size > 0):  # carry the underdetermined locks over to the new layout
        if j > 0:
            o, of = model.rot_offset[j], full.rot_offset[j]
            pose_free[:, o:o + model.rot_size[j]] &= free_full[:, of:of + 1]
    pose_scale, global_scale, local_scale = _scaling(model, s_count)

    # Step 2: the reference scan with the default skeleton, placed at its markers' centroid.
    glob = kin.global_vector(model, kin.Kinematics(model.default_translations, model.default_axes))
    ref = obs.reference
    pose = np.zeros((s_count, model.pose_size))
    chart = np.broadcast_to(np.eye(3), (s_count, model.joint_count, 3, 3)).copy()
    zero = Params(np.zeros((1, model.pose_size)), glob, np.zeros((m_count, 3)), chart[:1])
    rot0, origin0 = kin.joint_frames(model, zero)
    in_ref = seen[ref]
    pose[ref, kin.BASE_TRANSLATION] = (observed[ref, in_ref] - origin0[0, marker_joint[in_ref]]).mean(axis=0)
    local = np.zeros((m_count, 3))
    local[in_ref] = np.einsum("mji,mj->mi", rot0[0, marker_joint[in_ref]],
                              observed[ref, in_ref] - pose[ref, kin.BASE_TRANSLATION]
                              - origin0[0, marker_joint[in_ref]])
    for s in range(s_count):
        if s != ref:
            pose[s], chart[s] = _initial_pose(model, glob, local, marker_joint, observed[s], seen[s] & in_ref,
                                              pose_free[s], pose[ref], chart[ref])
    params = Params(pose, glob, local, chart)

    # Step 3: m locked, then m free.
    is_translation = np.array([".translation." in label for label in model.global_labels], dtype=bool)
    template_rows = np.diag(np.where(is_translation, bone_prior, 0.0))[is_translation]
    problem = _Problem(model, marker_joint, observed, seen & in_ref[None], pose_free, np.zeros(m_count, dtype=bool),
                       True, pose_scale, np.where(is_translation, global_scale, 0.0), local_scale,
                       None, 1.0, template_rows @ glob, template_rows,
                       tuple(np.flatnonzero(np.array(obs.datasets) == d) for d in dict.fromkeys(obs.datasets)),
                       _mirror_pairs(spec, obs), mirror_weight)
    # The first solve only has to bring the poses near the valley; its slow tail (a flat valley
    # while m is held) is cut at a relative decrease of 1e-8 per iteration.
    params, it1, ok1 = _minimise(method, problem, params, iterations_cap, deadline, ftol=1e-8)
    if not in_ref.all():
        rot, origin = kin.joint_frames(model, params)
        local = params.local.copy()
        for m in np.flatnonzero(~in_ref):
            where = seen[:, m]
            rel = observed[where, m] - origin[where, marker_joint[m]]
            local[m] = np.einsum("sji,sj->si", rot[where, marker_joint[m]], rel).mean(axis=0)
        params = replace(params, local=local)
    problem = replace(problem, active=seen, marker_free=np.ones(m_count, dtype=bool), global_scale=global_scale)
    params, it2, ok2 = _minimise(method, problem, params, iterations_cap, deadline, ftol=1e-10)
    if robust is not None:
        if robust_scale is None:
            distance = np.linalg.norm(_terms(problem, params, jacobian=False).residual[seen], axis=-1)
            robust_scale = max(float(np.sqrt(np.mean(distance ** 2))), 1e-6)
        problem = replace(problem, robust=robust, robust_scale=robust_scale)
        params, it3, ok3 = _minimise(method, problem, params, iterations_cap, deadline, ftol=1e-10)
        it2, ok2 = it2 + it3, ok2 and ok3
    # Loosen the prior only along the combinations of bone translations the markers decide (re-judged each
    # round: as the loosened bones settle the misfit drops and more may qualify); along the others it stays
    # at the template scaled to the subject, at full weight.
    decided_before = -1
    across, spreads = _spread_rows(spec, model)
    for k in range(prior_rounds if bone_prior > 0.0 and is_translation.any() else 0):
        before = params.glob.copy()
        basis, decided, sigma = _prior_directions(problem, params, is_translation, PRIOR_SPREAD)
        if not decided.any():
            break
        weight = np.where(decided, bone_prior * max(prior_decay ** (k + 1), PRIOR_FLOOR), bone_prior)
        # Each direction's centre: the solution's coordinate where the markers decide, elsewhere the template's
        # scaled to the subject (the scale the decided combinations give).
        solved, template = basis.T @ before, basis.T @ glob
        target = np.where(decided, solved, _subject_scale(template, solved, decided) * template)
        # The template's spreads are a prior of their own, at the weight that makes a standard error of ``spread``
        # count as much as the markers' misfit: never loosened, centred on the template itself.
        spread_weight = sigma / spreads
        problem = replace(problem, prior_rows=np.vstack([weight[:, None] * basis.T, spread_weight[:, None] * across]),
                          prior_target=np.concatenate([weight * target, spread_weight * (across @ glob)]))
        params, it3, ok3 = _minimise(method, problem, params, iterations_cap, deadline, ftol=1e-10)
        it2, ok2 = it2 + it3, ok2 and ok3
        moved = np.max(np.abs(np.where(is_translation, params.glob - before, 0.0)), initial=0.0)
        if moved < prior_tolerance and int(decided.sum()) == decided_before:
            break
        decided_before = int(decided.sum())

    # Step 4b (an extension, ``hold_tolerance``): the rotations the markers do not need, held, and the skeleton
    # solved again without the freedom they gave the rigid markers' lagging skin. The holds are for the skeleton's
    # sake: with it held, the poses are refitted with every rotation free (in the blended step, or below), where a
    # small turn can move the markers but no longer the joint centres (measured on the muscular morph: residual
    # 2.05 mm with the holds kept, 1.98 released; held-out IK 2.25 and 2.14 mm).
    holds = np.zeros((s_count, model.joint_count), dtype=bool)
    if hold_tolerance is not None:
        free_rotations = problem.pose_free
        problem, params, holds = _held_still(problem, params, hold_tolerance)
        params, it3, ok3 = _minimise(method, problem, params, iterations_cap, deadline, ftol=1e-10)
        problem = replace(problem, pose_free=free_rotations)
        if not blended:
            params, it4, ok4 = _minimise(method, replace(problem, solve_globals=False), params, iterations_cap,
                                         deadline, ftol=1e-10)
            it3, ok3 = it3 + it4, ok3 and ok4
        it2, ok2 = it2 + it3, ok2 and ok3
    # Step 5 (an extension, ``blended``): with the skeleton held, each marker's shares of its joint's parent and
    # children, with the poses and local positions. Solved with the bone translations free, the weights trade against
    # the joint centres (measured with a parent weight alone: the shoulder centre 10-13 mm medial, the bones' spread
    # past the prior's gate).
    if blended:
        blend_free = _skin_free(model, marker_joint)
        params = replace(params, blend=np.zeros(blend_free.shape))
        pairs, smooth = _skin_neighbours(model, params, marker_joint, blend_smoothing, blend_radius)
        problem = replace(problem, solve_globals=False, blend_free=blend_free, blend_prior=BLEND_PRIOR,
                          blend_pairs=pairs, blend_smooth=smooth)
        # Least squares: the robust loss kept lagging skin from pulling the joint centres, and the skeleton is held
        # now; the weights are what should explain that skin, so it counts in full (measured, seed 1's quick
        # session: arm scans 4.5 -> 1.8 mm, two forearm markers near the elbow had stayed 40-48 mm off).
        problem = replace(problem, robust=None)
        params, it3, ok3 = _minimise(method, problem, params, iterations_cap, deadline, ftol=WEIGHT_FTOL)
        it2, ok2 = it2 + it3, ok2 and ok3
    # Report.
    final = _terms(problem, params, jacobian=False)
    distance = np.where(seen, np.linalg.norm(final.residual, axis=-1), np.nan)
    kinematics = kin.kinematics_of(model, params.glob)
    poses = kin.poses_of(model, params)
    with np.errstate(invalid="ignore"):
        per_scan = np.sqrt(np.nanmean(distance ** 2, axis=1))
        per_marker = np.sqrt(np.nanmean(distance ** 2, axis=0))
    pairs = np.argwhere(np.nan_to_num(distance, nan=0.0) > outlier_threshold)
    outliers = sorted((Outlier(obs.scans[s], obs.labels[m], float(distance[s, m])) for s, m in pairs),
                      key=lambda o: -o.distance)
    return SolveResult(
        method=method, robust=robust, robust_scale=robust_scale if robust is not None else None, joints=names,
        scans=tuple(obs.scans), kinematics=kinematics, poses=poses,
        local_markers=LocalMarkers(tuple(obs.labels), tuple(obs.joints), params.local.copy(),
                                   None if params.blend is None else params.blend.copy()),
        frames=kin.frames(model.parents, kinematics, poses), residuals=distance, residual_scan=per_scan,
        residual_marker=per_marker, rms=float(np.sqrt(np.nanmean(distance ** 2))), outliers=tuple(outliers),
        underdetermined=tuple(flagged), iterations=it1 + it2, seconds=time.perf_counter() - start, cost=final.cost,
        converged=ok1 and ok2, held=tuple((obs.scans[s], model.names[j]) for s, j in np.argwhere(holds)),
    )


# ----------------------------------------------------------------------------------------------
# IK with fixed kinematics.

def solve_pose(spec: SkeletonSpec, kinematics: Kinematics, local_markers: LocalMarkers, frame_positions: Array,
               dataset: str | None = None, initial: Poses | None = None, *, max_iterations: int = 50) -> PoseFit:
    """Poses for new marker frames with the kinematics and local markers held fixed (held-out poses, mocap).

    ``frame_positions (M, 3)`` or ``(F, M, 3)`` metres in ``local_markers`` order, NaN where not
    seen. ``dataset``: apply that data set's locks (None: none; the ``"all"`` locks say which side was scanned,
    and motion capture sees both, :func:`with_mirrored_twins`). ``initial``:
    poses to start from (length 1, broadcast, or F), e.g. the previous frame's; without it each
    frame starts from a joint-by-joint rigid fit. A joint with no marker seen on or below it
    keeps its initial rotation (zero without ``initial``) and is listed in ``PoseFit.locked`` (unless no marker
    of ``local_markers`` rides on or below it at all).
    Frames are independent; they are solved together (one block each) with Levenberg-Marquardt.
    """
    frames_in = np.asarray(frame_positions, dtype=np.float64)
    single = frames_in.ndim == 2
    frames_in = frames_in[None] if single else frames_in
    m_count = len(local_markers.labels)
    if frames_in.ndim != 3 or frames_in.shape[1:] != (m_count, 3):
        raise InputError("frame_positions", f"expected shape (M, 3) or (F, M, 3) with M = {m_count}, "
                                            f"got {np.shape(frame_positions)}")
    names = spec.names
    for label, joint in zip(local_markers.labels, local_markers.joints, strict=True):
        if joint not in names:
            raise InputError(f"marker '{label}'", f"rides on unknown joint '{joint}'")
    locks = spec.locked(dataset) if dataset is not None else frozenset()
    seen = np.all(np.isfinite(frames_in), axis=-1)
    observed = np.where(seen[..., None], frames_in, 0.0)
    f_count = frames_in.shape[0]
    marker_joint = np.array([names.index(j) for j in local_markers.joints], dtype=np.int64)

    rotating = frozenset(j.name for j in spec.joints if j.kind in ("quaternion", "axis") and j.name not in locks)
    model = kin.kinematic_model(spec, rotating=rotating, fixed=kinematics)
    local = np.asarray(local_markers.positions, dtype=np.float64)
    blend = None if local_markers.blend is None else np.asarray(local_markers.blend, dtype=np.float64)
    if blend is not None and blend.shape != kin.skin_influences(model, marker_joint).shape:
        raise InputError("local_markers.blend", f"expected skin weights of shape "
                                                f"{kin.skin_influences(model, marker_joint).shape} (markers, "
                                                f"influences of this skeleton), got {blend.shape}")
    if initial is None:
        start = Params(np.zeros((f_count, model.pose_size)), np.zeros(0), local,
                       np.broadcast_to(np.eye(3), (f_count, model.joint_count, 3, 3)).copy())
    else:
        if len(initial) not in (1, f_count):
            raise InputError("initial", f"expected 1 or {f_count} poses, got {len(initial)}")
        take = np.zeros(f_count, dtype=np.int64) if len(initial) == 1 else np.arange(f_count)
        start = kin.params_of(model, kinematics, Poses(initial.base_translation[take], initial.rotations[take],
                                                       initial.angles[take]), local)
    counts = seen.astype(np.int64) @ model.below[:, marker_joint].T.astype(np.int64)  # (F, J)
    rigged = model.below[:, marker_joint].any(axis=1)  # (J,)
    pose_free = np.ones((f_count, model.pose_size), dtype=bool)
    locked_pairs = []
    for j in np.flatnonzero(model.rot_size > 0):
        blind = counts[:, j] == 0
        o = model.rot_offset[j]
        pose_free[blind, o:o + model.rot_size[j]] = False
        if j == 0:
            pose_free[blind, kin.BASE_TRANSLATION] = False
        if rigged[j]:  # a joint no marker of the rig rides on or below is not driven at all: nothing to report
            locked_pairs += [(int(f), names[j]) for f in np.flatnonzero(blind)]
    pose, chart = start.pose.copy(), start.chart.copy()
    if initial is None:
        for f in range(f_count):
            pose[f], chart[f] = _initial_pose(model, np.zeros(0), local, marker_joint, observed[f], seen[f],
                                              pose_free[f], pose[f], chart[f])
    pose_scale, _, _ = _scaling(model, f_count)
    problem = _Problem(model, marker_joint, observed, seen, pose_free, np.zeros(m_count, dtype=bool), False,
                       pose_scale, np.zeros(0), 1.0, None, 1.0, np.zeros(0), np.zeros(0), (np.arange(f_count),))
    params, iterations, _ = _levenberg_marquardt(problem, Params(pose, np.zeros(0), local, chart, blend),
                                                 max_iterations, np.inf)
    residual = np.linalg.norm(_terms(problem, params, jacobian=False).residual, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.sum(residual ** 2, axis=1) / seen.sum(axis=1))
    return PoseFit(kin.poses_of(model, params), rms, tuple(locked_pairs), iterations)

