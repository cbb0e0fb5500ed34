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
   template's, since with the reference scan's ``m`` and rough initial poses an axis would turn to stand
   in for another;
4. a weak bone prior toward the template's bone translations, re-centred on the solution round by round along
   what the markers decide (:mod:`pipeline.core.solveprior`), so the template decides only where the markers
   cannot (docs/solve-accuracy.md);
5. DOFs are scaled (the second trick): metres by 1 m and radians by pi, so all range over about
   [-1, 1], then by the number of transforms each moves (per-scan DOFs) or that number times the
   number of scans (global DOFs).

Markers painted in mirror pairs on the midline joints (``MarkerObservations.mirror_pairs``) add a residual
that holds each pair's local positions near mirror images (``SolveOptions.mirror_weight``).

Skin-blended markers (``SolveOptions.blended``, beyond the paper): once the skeleton is solved with rigid markers,
each marker's skin weights on its joint's parent, children and ``skin_follows`` (dual-quaternion blending,
:mod:`pipeline.core.kinematics`) are solved with the skeleton held, so IK follows skin that lags its bone;
:func:`solve_pose` uses the weights of the ``LocalMarkers`` it is given.

Single-axis joints may slide along their own axes without moving any marker (a gauge of eq. 3):
one extra residual per such joint (:func:`pipeline.core.kinematics.gauge_residuals`) picks the
point of the axis nearest to what it hangs from (the parent's origin, or the parent's axis line);
it vanishes at every minimum.

This module holds the entry points and their types; :func:`solve` is a recipe of the steps in
:mod:`pipeline.core.solvesteps`, over the problem of :mod:`pipeline.core.solveproblem` and the minimisers of
:mod:`pipeline.core.solveminimisers`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pipeline.core import kinematics as kin
from pipeline.core.kinematics import Kinematics, Params, Poses
from pipeline.core.solveminimisers import levenberg_marquardt
from pipeline.core.solveproblem import Array, Problem, dof_scales, terms_at
from pipeline.core.solvesteps import (
    Budget,
    Fit,
    Layout,
    Observed,
    first_problem,
    held_fit,
    initial_params,
    initial_pose,
    markers_free_fit,
    markers_held_fit,
    observed_markers,
    prior_rounds_fit,
    robust_fit,
    skin_weights_fit,
    solved_layout,
)
from pipeline.errors import InputError

if TYPE_CHECKING:
    from pipeline.specs.skeleton import SkeletonSpec

METHODS = ("lm", "lbfgsb", "lbfgsb-fd")
ROBUST_LOSSES = ("soft_l1", "huber", "cauchy", "arctan")
UNDERDETERMINED = ("error", "lock", "allow")
MIRROR_WEIGHT = 10.0
"""The weight of each mirror pair's residual (``SolveOptions.mirror_weight``), as many marker observations' worth."""
BLEND_SMOOTHING = 0.1
"""Metres of residual per unit difference between the blend weights of two markers of one joint at the same place
(``SolveOptions.blend_smoothing``; it fades with their distance over :data:`BLEND_RADIUS`): skin weights vary
smoothly over the skin, so a marker the scans never saw turn (a forearm marker hidden in every twisted scan) takes
its neighbours' weights instead of the pull toward rigid."""
BLEND_RADIUS = 0.05
"""Metres: the distance over which neighbouring markers' blend weights are held alike (:data:`BLEND_SMOOTHING`)."""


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
class SolveOptions:
    """How :func:`solve` solves eq. 3 (every field checked on construction; an InputError names the option).

    ``method``: ``"lm"`` (block-sparse Levenberg-Marquardt), ``"lbfgsb"`` (L-BFGS-B, analytic gradient, the paper's)
    or ``"lbfgsb-fd"`` (finite-difference gradient, for benchmarks).

    ``robust``: None (least squares) or one of scipy's losses ``"soft_l1"``, ``"huber"``, ``"cauchy"``,
    ``"arctan"`` applied to each marker's distance with ``robust_scale`` metres (distances well below it count as
    squares; None: the least-squares fit's RMS marker distance). The loss refines a least-squares solve (both its
    steps, m locked then free) before the prior's rounds, since from a far start it would discount the very markers
    that have to pull a limb into place.

    ``outlier_threshold`` (metres): marker/scan pairs whose final distance exceeds it are reported.

    ``min_markers``: a joint whose rotation is free in a scan needs that many seen markers on it or below it;
    ``underdetermined="error"`` raises an InputError naming the joint and the scans; ``"lock"`` locks it at zero in
    those scans (§3.3's remedy, right when the subject held that joint neutral); ``"allow"`` solves it anyway (the
    damping keeps what the markers cannot see near its initial rigid fit). Both list the pairs in
    ``SolveResult.underdetermined``.

    ``bone_prior`` (metres of residual per metre): adds ``bone_prior * (t - t_template)`` for every solved bone
    translation component, a weak pull toward the template that decides only where the markers cannot (0 is eq. 3
    exactly), since with skin markers some joint centres sit in flat valleys of eq. 3. Then ``prior_rounds`` times the
    prior along the combinations of bone translations the markers decide
    (:func:`pipeline.core.solveprior.prior_directions`) is re-centred on the solution and its weight multiplied by
    ``prior_decay`` (never below :data:`pipeline.core.solveprior.PRIOR_FLOOR` times ``bone_prior``), and the solve
    resumed, until no bone translation moves more than ``prior_tolerance`` metres in a round: the template's lengths
    steer the first solve out of a far start, the markers decide the answer (0 rounds: the template's pull stays);
    along the others the prior is re-centred on the template scaled to the subject. In those rounds each template
    ``translation_spread`` ``s`` (:func:`pipeline.core.solveprior.spread_rows`) adds ``sigma / s`` times the
    translation's miss from the template (``sigma`` the markers' RMS misfit per coordinate), never loosened: a
    standard error of ``s``. docs/solve-accuracy.md.

    ``mirror_weight``: each of ``MarkerObservations.mirror_pairs`` adds ``sqrt(mirror_weight) (m_a - diag(-1, 1, 1)
    m_b)`` to the objective (as many observations' worth), which puts the midline where the paint is symmetric (0:
    the pairs are ignored; docs/design.md).

    ``blended``: after all that, with the kinematics held, solve each marker's skin weights on its influences
    (:func:`pipeline.core.kinematics.skin_influences`; ``LocalMarkers.blend``) with the poses and local positions,
    under the weak pull :data:`pipeline.core.solvesteps.BLEND_PRIOR` toward rigid and ``blend_smoothing`` (metres
    per unit weight, fading over ``blend_radius`` metres) toward the weights of the same joint's markers nearby, in
    least squares: the skeleton is the rigid model's, the markers follow the skin better for IK (False: eq. 3's rigid
    markers throughout).

    ``hold_tolerance`` (metres, None: off): once the skeleton is solved, each scan's rotations that its markers do not
    need are held at the reference pose (holding one adds less than this RMS over the markers it carries) and the
    skeleton solved again; then, the skeleton held, the poses are refitted with every rotation free (in the blended
    step, or on their own). The held pairs are listed in ``SolveResult.held``. A rotation the markers cannot tell
    from the skin's lag is otherwise where the rigid model puts that lag, and the joint centres follow it
    (docs/solve-accuracy.md).

    ``max_iterations`` per minimisation (None: 200 for LM, 20000 for L-BFGS-B) and ``max_seconds`` (all of them
    together; None: no limit) bound the work; hitting either leaves ``SolveResult.converged`` false.
    """

    method: str = "lm"
    robust: str | None = None
    robust_scale: float | None = None
    outlier_threshold: float = 0.02
    min_markers: int = 3
    underdetermined: str = "error"
    bone_prior: float = 1.0
    prior_rounds: int = 8
    prior_decay: float = 0.25
    prior_tolerance: float = 1e-4
    mirror_weight: float = MIRROR_WEIGHT
    blended: bool = False
    blend_smoothing: float = BLEND_SMOOTHING
    blend_radius: float = BLEND_RADIUS
    hold_tolerance: float | None = None
    max_iterations: int | None = None
    max_seconds: float | None = None

    def __post_init__(self) -> None:
        for name, what, value, known in (("method", "method", self.method, METHODS),
                                         ("robust", "robust loss", self.robust, (None, *ROBUST_LOSSES)),
                                         ("underdetermined", "choice", self.underdetermined, UNDERDETERMINED)):
            if value not in known:
                raise InputError(f"solve.{name}", f"unknown {what} {value!r} (known: "
                                                  f"{', '.join(str(k) for k in known)})")
        positive = (("robust_scale", "metres", self.robust_scale, True),
                    ("outlier_threshold", "metres", self.outlier_threshold, False),
                    ("blend_radius", "metres", self.blend_radius, False),
                    ("hold_tolerance", "metres", self.hold_tolerance, True),
                    ("max_seconds", "seconds", self.max_seconds, True))
        for name, unit, value, optional in positive:
            if not ((optional and value is None) or (value is not None and value > 0)):
                raise InputError(f"solve.{name}", f"must be positive {unit}{', or None' if optional else ''} "
                                                  f"(got {value!r})")
        for name, value in (("bone_prior", self.bone_prior), ("prior_tolerance", self.prior_tolerance),
                            ("mirror_weight", self.mirror_weight), ("blend_smoothing", self.blend_smoothing),
                            ("prior_rounds", self.prior_rounds)):
            if not value >= 0:
                raise InputError(f"solve.{name}", f"must be zero or positive (got {value!r})")
        if not 0 < self.prior_decay <= 1:
            raise InputError("solve.prior_decay", f"must be in (0, 1]: each round loosens the prior (got "
                                                  f"{self.prior_decay!r})")
        if not self.min_markers >= 1:
            raise InputError("solve.min_markers", f"must be at least 1 (got {self.min_markers!r})")
        if self.max_iterations is not None and not self.max_iterations >= 1:
            raise InputError("solve.max_iterations", f"must be at least 1, or None (got {self.max_iterations!r})")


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
    (``SolveOptions.hold_tolerance``).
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
# solve: eq. 3 over all scans.

def solve(spec: SkeletonSpec, observations: MarkerObservations, options: SolveOptions | None = None) -> SolveResult:
    """Solve eq. 3 for kinematics, poses and local marker positions over all scans (§3.3), as ``options`` says
    (None: :class:`SolveOptions`' defaults).

    InputErrors: no reference scan, a marker never seen, a marker on an unknown joint, a scan
    whose data set has no locks, an underdetermined joint (``SolveOptions.underdetermined``), a mirror pair that is
    not two markers on one midline joint.
    """
    start = time.perf_counter()
    options = SolveOptions() if options is None else options
    budget = Budget.of(options, start)
    observed = observed_markers(spec, observations)
    layout = solved_layout(spec, observed, options)
    params = initial_params(observed, layout)
    fit = markers_held_fit(first_problem(observed, layout, options), params, budget)
    fit = markers_free_fit(fit, observed, layout, budget)
    fit = robust_fit(fit, observed, options, budget)
    fit = prior_rounds_fit(fit, spec, layout, options, budget)
    fit = held_fit(fit, options, budget)
    fit = skin_weights_fit(fit, observed, options, budget)
    return _result(spec, observed, layout, fit, options, start)


def _result(spec: SkeletonSpec, observed: Observed, layout: Layout, fit: Fit, options: SolveOptions,
            start: float) -> SolveResult:
    """The :class:`SolveResult` of the last ``fit``: its cost and residuals under the problem it ended with."""
    obs, seen = observed.observations, observed.seen
    model, params = fit.problem.model, fit.params
    final = terms_at(fit.problem, params, jacobian=False)
    distance = np.where(seen, np.linalg.norm(final.residual, axis=-1), np.nan)
    kinematics = kin.kinematics_of(model, params.glob)
    poses = kin.poses_of(model, params)
    with np.errstate(invalid="ignore"):
        per_scan = np.sqrt(np.nanmean(distance ** 2, axis=1))
        per_marker = np.sqrt(np.nanmean(distance ** 2, axis=0))
    pairs = np.argwhere(np.nan_to_num(distance, nan=0.0) > options.outlier_threshold)
    outliers = sorted((Outlier(obs.scans[s], obs.labels[m], float(distance[s, m])) for s, m in pairs),
                      key=lambda o: -o.distance)
    held = () if fit.held is None else tuple((obs.scans[s], model.names[j]) for s, j in np.argwhere(fit.held))
    return SolveResult(
        method=options.method, robust=options.robust,
        robust_scale=fit.problem.robust_scale if options.robust is not None else None, joints=spec.names,
        scans=tuple(obs.scans), kinematics=kinematics, poses=poses,
        local_markers=LocalMarkers(tuple(obs.labels), tuple(obs.joints), params.local.copy(),
                                   None if params.blend is None else params.blend.copy()),
        frames=kin.frames(model.parents, kinematics, poses), residuals=distance, residual_scan=per_scan,
        residual_marker=per_marker, rms=float(np.sqrt(np.nanmean(distance ** 2))), outliers=tuple(outliers),
        underdetermined=layout.underdetermined, iterations=fit.iterations, seconds=time.perf_counter() - start,
        cost=final.cost, converged=fit.converged, held=held,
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
            pose[f], chart[f] = initial_pose(model, np.zeros(0), local, marker_joint, observed[f], seen[f],
                                             pose_free[f], pose[f], chart[f])
    pose_scale, _, _ = dof_scales(model, f_count)
    problem = Problem(model=model, marker_joint=marker_joint, observed=observed, active=seen, pose_free=pose_free,
                      marker_free=np.zeros(m_count, dtype=bool), solve_globals=False, pose_scale=pose_scale,
                      local_scale=1.0, scan_groups=(np.arange(f_count),))
    params, iterations, _ = levenberg_marquardt(problem, Params(pose, np.zeros(0), local, chart, blend),
                                                max_iterations, np.inf)
    residual = np.linalg.norm(terms_at(problem, params, jacobian=False).residual, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.sum(residual ** 2, axis=1) / seen.sum(axis=1))
    return PoseFit(kin.poses_of(model, params), rms, tuple(locked_pairs), iterations)
