"""The steps of eq. 3's solve (:func:`pipeline.core.posesolve.solve`), each a function named for what it returns.

In order: the observations checked (:func:`observed_markers`); the DOFs solved (:func:`solved_layout`); a start from
closed-form rigid fits (:func:`initial_params`) and the first problem (:func:`first_problem`); the fit with the local
markers held, then free (the paper's first convergence trick: :func:`markers_held_fit`, :func:`markers_free_fit`);
the robust loss's refinement (:func:`robust_fit`); the bone prior's rounds (:func:`prior_rounds_fit`); the rotations
the markers do not need held (:func:`held_fit`); and the skin weights (:func:`skin_weights_fit`). Each fit step takes
and returns a :class:`Fit`. The reasoning of each is docs/design.md's, its accuracy docs/solve-accuracy.md's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from pipeline.core import kinematics as kin
from pipeline.core.kinematics import KinematicModel, Params
from pipeline.core.solveminimisers import levenberg_marquardt, minimise
from pipeline.core.solveprior import PRIOR_FLOOR, recentred_prior, spread_rows
from pipeline.core.solveproblem import Array, Problem, dof_scales, terms_at
from pipeline.errors import InputError

if TYPE_CHECKING:
    from pipeline.core.posesolve import MarkerObservations, SolveOptions
    from pipeline.specs.skeleton import SkeletonSpec

BLEND_PRIOR = 0.01
"""Metres of residual per unit of a marker's blend weight (:func:`skin_weights_fit`): a weak pull toward the rigid
marker, so a weight the scans do not decide (a joint that never turns) stays at zero."""
WEIGHT_FTOL = 1e-6
"""The weight step's stopping tolerance (:func:`skin_weights_fit`): relative decrease per iteration. Weights meeting
their bounds converge linearly, and a tighter tolerance buys little residual for many more iterations
(docs/design.md)."""
HOLD_ITERATIONS = 20
"""LM iterations for each trial hold of a rotation (:func:`_held_still`): a rotation the markers do not need is held
from a fit that was near it already, and settles well within them."""


@dataclass(frozen=True)
class Observed:
    """The observations as the solve reads them: ``positions (S, M, 3)`` metres, 0 where not seen; ``seen (S, M)``;
    ``marker_joint (M,)`` each marker's joint in the skeleton's order; ``mirror_pairs (Q, 2)`` checked."""

    observations: MarkerObservations
    positions: Array
    seen: NDArray[np.bool_]
    marker_joint: NDArray[np.int64]
    mirror_pairs: NDArray[np.int64]


@dataclass(frozen=True)
class Layout:
    """The DOFs the solve has: ``model`` (rotation DOFs only for joints free in some scan), ``pose_free (S, P)``,
    §3.3's DOF scales (:func:`pipeline.core.solveproblem.dof_scales`), ``translation (K,)`` which globals are bone
    translations, ``template (K,)`` the template's globals, and the (scan, joint) pairs with too few markers seen
    (``underdetermined``)."""

    model: KinematicModel
    pose_free: NDArray[np.bool_]
    pose_scale: Array
    global_scale: Array
    local_scale: float
    translation: NDArray[np.bool_]
    template: Array
    underdetermined: tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class Budget:
    """What the minimisations of one solve may spend: ``method`` (``SolveOptions.method``), ``iterations`` each,
    and a ``deadline`` (``time.perf_counter()`` seconds) for all of them together."""

    method: str
    iterations: int
    deadline: float

    @classmethod
    def of(cls, options: SolveOptions, start: float) -> Budget:
        """The budget of ``options`` for a solve that started at ``start`` (``time.perf_counter()`` seconds)."""
        return cls(options.method, options.max_iterations or (200 if options.method == "lm" else 20000),
                   start + (options.max_seconds if options.max_seconds is not None else np.inf))


@dataclass(frozen=True)
class Fit:
    """Where a solve stands after a step: the problem last posed, the parameters at its minimum, the iterations of
    every minimisation so far, whether each met its tolerances (not its iteration or time limits), and the rotations
    held (``held (S, J)``, None while none are)."""

    problem: Problem
    params: Params
    iterations: int = 0
    converged: bool = True
    held: NDArray[np.bool_] | None = None

    def minimised(self, problem: Problem, params: Params, budget: Budget, ftol: float) -> Fit:
        """This fit's work and ``problem`` minimised from ``params`` (``ftol``: LM's relative decrease to stop at)."""
        params, iterations, converged = minimise(budget.method, problem, params, budget.iterations,
                                                 budget.deadline, ftol=ftol)
        return replace(self, problem=problem, params=params, iterations=self.iterations + iterations,
                       converged=self.converged and converged)


# ----------------------------------------------------------------------------------------------
# The observations and the DOFs.

def observed_markers(spec: SkeletonSpec, obs: MarkerObservations) -> Observed:
    """``obs`` checked against ``spec`` and read for the solve.

    InputErrors: arrays of the wrong shape, no reference scan, a scan or marker listed twice, a marker on an unknown
    joint, a scan whose data set has no locks, a position partly NaN, a marker never seen, a mirror pair that is not
    two markers on one midline joint.
    """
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
    return Observed(observations=obs, positions=np.where(seen[..., None], positions, 0.0), seen=seen,
                    marker_joint=np.array([names.index(j) for j in obs.joints], dtype=np.int64),
                    mirror_pairs=_mirror_pairs(spec, obs))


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


def solved_layout(spec: SkeletonSpec, observed: Observed, options: SolveOptions) -> Layout:
    """The DOFs of the solve: rotations only for the joints free in some scan, each scan's data-set locks and the
    reference scan's rotations locked, and the underdetermined joints as ``options.underdetermined`` says (raised,
    locked or allowed; the base is always raised: nothing else places a scan)."""
    obs, seen, marker_joint = observed.observations, observed.seen, observed.marker_joint
    names = spec.names
    full = kin.kinematic_model(spec)
    free_full = _pose_locks(full, spec, obs)
    flagged: list[tuple[str, str]] = []
    for j, scans in _underdetermined(full, obs, seen, free_full, marker_joint, options.min_markers).items():
        joint = names[j]
        if options.underdetermined == "error" or j == 0:
            dataset = obs.datasets[scans[0]]
            scans = [s for s in scans if obs.datasets[s] == dataset]
            shown = ", ".join(f"{obs.scans[s]} ({int(seen[s][full.below[j, marker_joint]].sum())} seen)"
                              for s in scans[:6])
            more = f" and {len(scans) - 6} more" if len(scans) > 6 else ""
            raise InputError(f"joint '{joint}'", f"is free in data set '{dataset}' but fewer than "
                                                 f"{options.min_markers} markers on it or below it are seen in scans "
                                                 f"{shown}{more}")
        if options.underdetermined == "lock":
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
    pose_scale, global_scale, local_scale = dof_scales(model, seen.shape[0])
    return Layout(model=model, pose_free=pose_free, pose_scale=pose_scale, global_scale=global_scale,
                  local_scale=local_scale,
                  translation=np.array([".translation." in label for label in model.global_labels], dtype=bool),
                  template=kin.global_vector(model, kin.Kinematics(model.default_translations, model.default_axes)),
                  underdetermined=tuple(flagged))


# ----------------------------------------------------------------------------------------------
# The start: closed-form rigid fits, joint by joint.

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


def initial_pose(model: KinematicModel, glob: Array, local: Array, marker_joint: NDArray[np.int64],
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


def initial_params(observed: Observed, layout: Layout) -> Params:
    """The solve's start (§3.3): the template's skeleton placed at the reference scan's marker centroid gives the
    local markers seen there; each other scan's pose is a joint-by-joint rigid fit to those markers (a closed form,
    so no local minimum is met from a far start)."""
    model, glob = layout.model, layout.template
    observed_at, seen, marker_joint = observed.positions, observed.seen, observed.marker_joint
    s_count, m_count = seen.shape
    ref = observed.observations.reference
    pose = np.zeros((s_count, model.pose_size))
    chart = np.broadcast_to(np.eye(3), (s_count, model.joint_count, 3, 3)).copy()
    zero = Params(np.zeros((1, model.pose_size)), glob, np.zeros((m_count, 3)), chart[:1])
    rot0, origin0 = kin.joint_frames(model, zero)
    in_ref = seen[ref]
    pose[ref, kin.BASE_TRANSLATION] = (observed_at[ref, in_ref] - origin0[0, marker_joint[in_ref]]).mean(axis=0)
    local = np.zeros((m_count, 3))
    local[in_ref] = np.einsum("mji,mj->mi", rot0[0, marker_joint[in_ref]],
                              observed_at[ref, in_ref] - pose[ref, kin.BASE_TRANSLATION]
                              - origin0[0, marker_joint[in_ref]])
    for s in range(s_count):
        if s != ref:
            pose[s], chart[s] = initial_pose(model, glob, local, marker_joint, observed_at[s], seen[s] & in_ref,
                                             layout.pose_free[s], pose[ref], chart[ref])
    return Params(pose, glob, local, chart)


def first_problem(observed: Observed, layout: Layout, options: SolveOptions) -> Problem:
    """The first problem: the reference scan's markers only, their local positions held, the axes held at the
    template's and the bone prior at the template's translations. With the reference scan's markers and rough
    initial poses a free axis would turn to stand in for another (the wrist hinge taking the forearm's twist)."""
    obs, seen = observed.observations, observed.seen
    translation = layout.translation
    template_rows = np.diag(np.where(translation, options.bone_prior, 0.0))[translation]
    return Problem(model=layout.model, marker_joint=observed.marker_joint, observed=observed.positions,
                   active=seen & seen[obs.reference][None], pose_free=layout.pose_free,
                   marker_free=np.zeros(seen.shape[1], dtype=bool), solve_globals=True, pose_scale=layout.pose_scale,
                   global_scale=np.where(translation, layout.global_scale, 0.0), local_scale=layout.local_scale,
                   prior_target=template_rows @ layout.template, prior_rows=template_rows,
                   scan_groups=tuple(np.flatnonzero(np.array(obs.datasets) == d) for d in dict.fromkeys(obs.datasets)),
                   mirror_pairs=observed.mirror_pairs, mirror_weight=options.mirror_weight)


# ----------------------------------------------------------------------------------------------
# The fits, one problem after another.

def markers_held_fit(problem: Problem, params: Params, budget: Budget) -> Fit:
    """``problem`` (the local markers held) minimised from ``params``. It only has to bring the poses near the
    valley, so its slow tail (a flat valley while the markers are held) is cut at a relative decrease of 1e-8."""
    return Fit(problem, params).minimised(problem, params, budget, ftol=1e-8)


def markers_free_fit(fit: Fit, observed: Observed, layout: Layout, budget: Budget) -> Fit:
    """The fit with every marker's local position free and every observation counted, the axes free too; a marker
    the reference scan did not see starts where the first fit's poses put it on average."""
    seen, marker_joint = observed.seen, observed.marker_joint
    in_ref = seen[observed.observations.reference]
    params = fit.params
    if not in_ref.all():
        rot, origin = kin.joint_frames(fit.problem.model, params)
        local = params.local.copy()
        for m in np.flatnonzero(~in_ref):
            where = seen[:, m]
            rel = observed.positions[where, m] - origin[where, marker_joint[m]]
            local[m] = np.einsum("sji,sj->si", rot[where, marker_joint[m]], rel).mean(axis=0)
        params = replace(params, local=local)
    problem = replace(fit.problem, active=seen, marker_free=np.ones(seen.shape[1], dtype=bool),
                      global_scale=layout.global_scale)
    return fit.minimised(problem, params, budget, ftol=1e-10)


def robust_fit(fit: Fit, observed: Observed, options: SolveOptions, budget: Budget) -> Fit:
    """The fit refined under ``options.robust`` (unchanged without one), at ``options.robust_scale`` or else the
    least-squares fit's RMS marker distance. It refines rather than starts: from far off, a robust loss would
    discount the very markers that have to pull a limb into place."""
    if options.robust is None:
        return fit
    scale = options.robust_scale
    if scale is None:
        distance = np.linalg.norm(terms_at(fit.problem, fit.params, jacobian=False).residual[observed.seen], axis=-1)
        scale = max(float(np.sqrt(np.mean(distance ** 2))), 1e-6)
    return fit.minimised(replace(fit.problem, robust=options.robust, robust_scale=scale), fit.params, budget,
                         ftol=1e-10)


def prior_rounds_fit(fit: Fit, spec: SkeletonSpec, layout: Layout, options: SolveOptions, budget: Budget) -> Fit:
    """The fit after up to ``options.prior_rounds`` rounds of the bone prior re-centred on it and loosened along
    what the markers decide (:func:`pipeline.core.solveprior.recentred_prior`), until no bone translation moves
    ``options.prior_tolerance`` metres in a round and no more directions are decided.

    The decided directions are re-judged each round: as the loosened bones settle the misfit drops and more may
    qualify. Along the others the prior stays at the template scaled to the subject, full weight.
    """
    translation = layout.translation
    across, spreads = spread_rows(spec, layout.model)
    decided_before = -1
    for k in range(options.prior_rounds if options.bone_prior > 0.0 and translation.any() else 0):
        before = fit.params.glob.copy()
        loosened = options.bone_prior * max(options.prior_decay ** (k + 1), PRIOR_FLOOR)
        problem, decided = recentred_prior(fit.problem, fit.params, layout.template, translation, loosened,
                                           options.bone_prior, across, spreads)
        if not decided.any():
            break
        fit = fit.minimised(problem, fit.params, budget, ftol=1e-10)
        moved = np.max(np.abs(np.where(translation, fit.params.glob - before, 0.0)), initial=0.0)
        if moved < options.prior_tolerance and int(decided.sum()) == decided_before:
            break
        decided_before = int(decided.sum())
    return fit


# ----------------------------------------------------------------------------------------------
# Beyond the paper: rotations held, and skin weights.

def _held_still(problem: Problem, params: Params, tolerance: float) -> tuple[Problem, Params, NDArray[np.bool_]]:
    """The problem with each scan's rotations that its markers do not need held at the reference pose (zero).

    With the kinematics and local markers held, every scan's pose is refitted in least squares; then the joints are
    tried parents first, in all scans at once (the scans are independent): a joint's rotation in a scan is held
    where holding it, the rest of the scan's pose refitted, adds less than ``tolerance`` metres RMS over the seen
    markers it carries (on it or below it; at least one), on top of the holds already made. Returns the problem
    with the held DOFs locked, the refitted parameters, and the holds ``(S, J)`` bool.
    """
    model = problem.model
    ik = replace(problem, solve_globals=False, marker_free=np.zeros_like(problem.marker_free), robust=None)
    params, _, _ = levenberg_marquardt(ik, params, 200, np.inf)

    def scan_squares(p: Params) -> Array:
        return np.sum(terms_at(ik, p, jacobian=False).residual ** 2, axis=(1, 2))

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
        # HOLD_ITERATIONS needed the rotation.
        trial, _, _ = levenberg_marquardt(replace(ik, pose_free=pose_free), replace(params, pose=pose, chart=chart),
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


def held_fit(fit: Fit, options: SolveOptions, budget: Budget) -> Fit:
    """With ``options.hold_tolerance`` (else unchanged): each scan's rotations that its markers do not need held at
    the reference pose (:func:`_held_still`) and the skeleton solved again without the freedom they gave the rigid
    markers' lagging skin; then, the skeleton held, the poses refitted with every rotation free (by the skin weights'
    step when ``options.blended``), where a small turn can move the markers but no longer the joint centres.

    The returned fit's problem is the skeleton's, every rotation free: its cost is the one the result reports.
    """
    if options.hold_tolerance is None:
        return fit
    free_rotations = fit.problem.pose_free
    problem, params, held = _held_still(fit.problem, fit.params, options.hold_tolerance)
    fit = replace(fit.minimised(problem, params, budget, ftol=1e-10), held=held)
    problem = replace(problem, pose_free=free_rotations)
    if not options.blended:
        fit = fit.minimised(replace(problem, solve_globals=False), fit.params, budget, ftol=1e-10)
    return replace(fit, problem=problem)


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


def skin_weights_fit(fit: Fit, observed: Observed, options: SolveOptions, budget: Budget) -> Fit:
    """With ``options.blended`` (else unchanged): the skeleton held, each marker's skin weights on its influences
    (:func:`pipeline.core.kinematics.skin_influences`) solved with the poses and local positions, under the pull
    :data:`BLEND_PRIOR` toward rigid and ``options.blend_smoothing`` toward the weights of the same joint's markers
    nearby. The skeleton is held because free bone translations would trade against the weights.

    In least squares: the robust loss kept lagging skin from pulling the joint centres, and with the skeleton held
    the weights are what should explain that skin, so it counts in full.
    """
    if not options.blended:
        return fit
    model, marker_joint = fit.problem.model, observed.marker_joint
    blend_free = _skin_free(model, marker_joint)
    params = replace(fit.params, blend=np.zeros(blend_free.shape))
    pairs, smooth = _skin_neighbours(model, params, marker_joint, options.blend_smoothing, options.blend_radius)
    problem = replace(fit.problem, solve_globals=False, blend_free=blend_free, blend_prior=BLEND_PRIOR,
                      blend_pairs=pairs, blend_smooth=smooth, robust=None)
    return fit.minimised(problem, params, budget, ftol=WEIGHT_FTOL)
